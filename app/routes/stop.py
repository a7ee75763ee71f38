"""``POST /stop`` (anyone, always) and ``POST /reset`` (the lease holder).

STOP is a controlled stop (IEC 60204-1 category 2) that latches; nothing here limits
how often it may be sent, and a login that expired less than ``stop_grace_s`` ago
still stops the machine.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from pydantic import BaseModel, Field

from app.deps import Audit, LeaseHolder, Live, StopUser, call_worker
from app.routes.models import errors

router = APIRouter(tags=["stop"])


class StopOut(BaseModel):
    latched: bool
    time_s: float = Field(description="simulated time of the stop command, s")
    planned_stopping_time_s: float = Field(description="planned time to standstill, s")
    mode: str


class ResetOut(BaseModel):
    latched: bool
    mode: str
    reset: bool = Field(description="false when nothing was latched")


@router.post("/stop", response_model=StopOut, responses=errors(401, 503))
async def stop(user: StopUser, worker: Live, au: Audit) -> Any:
    res = await call_worker(worker, "stop", {"user": user.name, "role": user.role})
    await au.ok({}, f"STOP latched; planned stopping time {res['planned_stopping_time_s']:.3f} s")
    return res


@router.post("/reset", response_model=ResetOut, responses=errors(401, 409, 423))
async def reset(user: LeaseHolder, worker: Live, au: Audit) -> Any:
    """Clears a latched STOP or fault once the machine stands still and the cause is gone."""
    res = await call_worker(worker, "reset", {"user": user.name})
    await au.ok({}, "reset" if res["reset"] else "nothing latched")
    return res
