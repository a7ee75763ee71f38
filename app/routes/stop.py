"""``POST /stop`` (anyone, always) and ``POST /reset`` (the lease holder).

STOP is a controlled stop (IEC 60204-1 category 2) that latches; nothing here limits
how often it may be sent, and a login that expired less than ``stop_grace_s`` ago
still stops the machine.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Any

from fastapi import APIRouter
from pydantic import BaseModel, Field

from app.audit import within
from app.deps import Audit, LeaseHolder, Live, StopUser, call_worker, from_login
from app.errors import ApiError
from app.routes.models import errors

router = APIRouter(tags=["stop"])

#: how long a STOP's answer waits for its audit row, s: the stop is executed before; a
#: disk slower than this answers ``"audited": false`` (``X-Audit-Pending``) and the row
#: is written when the disk answers
STOP_AUDIT_WAIT_S = 0.5
_ALARMS: set[asyncio.Future] = set()
log = logging.getLogger("mns.stop")


class StopOut(BaseModel):
    audited: bool = Field(
        default=True,
        description="false if the audit trail could not be written: the stop was executed "
        "all the same, an alarm says so and the row is written when the trail works again; "
        "or if it was not written within 0.5 s (a slow disk; X-Audit-Pending: true): it is "
        "written when the disk answers",
    )
    latched: bool
    time_s: float = Field(description="simulated time of the stop command, s")
    planned_stopping_time_s: float = Field(description="planned time to standstill, s")
    mode: str
    carried_over: bool = Field(
        default=False,
        description="true: no live loop could take it (restarting after a crash or a hang): "
        "none runs, the next comes up latched, and this STOP is handed to it when it is up",
    )


class ResetOut(BaseModel):
    latched: bool
    mode: str
    reset: bool = Field(description="false when nothing was latched")


@router.post("/stop", response_model=StopOut, responses=errors(401, 503))
async def stop(user: StopUser, worker: Live, au: Audit) -> Any:
    """Executed first, audited after: a STOP is never refused because the audit trail
    cannot be written (docs/reliability.md); ``audited`` says whether it was."""
    res = await call_worker(worker, "stop", {"user": user.name, "role": user.role})
    writing = asyncio.ensure_future(au.ok({}, stop_words(res), required=False, defer=True))

    def late(f: asyncio.Future) -> None:  # the row, once the disk answered
        if not f.cancelled() and f.exception() is None and f.result() is None:
            raise_unaudited_alarm(worker, user.name)

    # the answer waits for the row a while, not for a disk that hangs
    done, row = await within(writing, STOP_AUDIT_WAIT_S, late)
    if not done:
        log.warning(
            "STOP by %s at t = %.3f s executed; its audit row waits for the disk",
            user.name,
            res["time_s"],
        )
        au.response.headers["X-Audit-Pending"] = "true"
        return {**res, "audited": False}
    if row is None:
        au.response.headers["X-Audit-Failed"] = "true"
        await _unaudited_alarm(worker, user.name)
    return {**res, "audited": row is not None}


def stop_words(res: dict[str, Any]) -> str:
    """An executed STOP's audit result."""
    if res.get("carried_over"):
        return (
            "STOP taken while the live loop was restarting (none ran; the next comes up "
            "latched): handed to it when it is up"
        )
    return f"STOP latched; planned stopping time {res['planned_stopping_time_s']:.3f} s"


def raise_unaudited_alarm(worker: Live, name: str) -> None:
    """The alarm of a STOP executed but not on record, raised on a task of its own."""
    alarm = asyncio.ensure_future(_unaudited_alarm(worker, name))
    _ALARMS.add(alarm)
    alarm.add_done_callback(_ALARMS.discard)


async def _unaudited_alarm(worker: Live, name: str) -> None:
    with contextlib.suppress(ApiError):
        await call_worker(
            worker,
            "alarm",
            {
                "text": f"audit trail unavailable: STOP by {name} executed but not "
                "yet recorded (kept, to be recorded late)"
            },
        )


@router.post("/reset", response_model=ResetOut, responses=errors(401, 409, 423, 503))
async def reset(user: LeaseHolder, worker: Live, au: Audit) -> Any:
    """Clears a latched STOP or fault once the machine stands still and the cause is gone."""
    await au.begin({})
    res = await call_worker(worker, "reset", from_login(user))
    await au.ok({}, "reset" if res["reset"] else "nothing latched")
    return res
