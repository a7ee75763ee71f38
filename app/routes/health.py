"""``GET /health``: liveness, for anyone."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, Field

from app.deps import Live

router = APIRouter(tags=["health"])


class HealthOut(BaseModel):
    status: str = Field(description='"ok" while the live loop runs, else "degraded"')
    live_loop: bool = Field(description="the worker process is running")
    time_s: float | None = Field(default=None, description="simulated time of the latest state, s")


@router.get("/health", response_model=HealthOut)
async def health(worker: Live) -> HealthOut:
    state = worker.state or {}
    alive = worker.alive
    return HealthOut(
        status="ok" if alive else "degraded", live_loop=alive, time_s=state.get("time_s")
    )
