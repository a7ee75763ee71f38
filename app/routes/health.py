"""``GET /health``: liveness, for anyone."""

from __future__ import annotations

import time

from fastapi import APIRouter
from pydantic import BaseModel, Field

from app.deps import Live

router = APIRouter(tags=["health"])


#: a live loop silent longer than this (it sends its state at 50 Hz) is not "ok": it may be
#: hung, before the watchdog ends it (worker review 2026-12-21: "ok" while it hung)
SILENT_S = 1.0


class HealthOut(BaseModel):
    status: str = Field(description='"ok" while the live loop runs and answers, else "degraded"')
    live_loop: bool = Field(description="the worker process is running")
    time_s: float | None = Field(default=None, description="simulated time of the latest state, s")
    live_loop_silent_s: float | None = Field(
        default=None, description="wall s since the live loop last sent anything"
    )
    server_unix_s: float | None = Field(
        default=None,
        description="the server's clock as it answers (the clock of the states' "
        "published_unix_s): a page bounds its clock offset by it (a round trip)",
    )


@router.get("/health", response_model=HealthOut)
async def health(worker: Live) -> HealthOut:
    state = worker.state or {}
    alive = worker.alive
    silent = worker.silent_s
    return HealthOut(
        status="ok" if alive and silent <= SILENT_S else "degraded",
        live_loop=alive,
        time_s=state.get("time_s"),
        live_loop_silent_s=round(silent, 3),
        server_unix_s=time.time(),
    )
