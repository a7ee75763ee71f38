"""``/control/acquire|release|heartbeat``: the single operator-in-control lease.

The lease lives in the worker's supervisor (in simulated time): a holder that sends no
heartbeat for ``safety.heartbeat_timeout_s`` loses it, and a moving machine stops.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from pydantic import BaseModel, Field

from app.deps import Audit, Live, Operator, call_worker
from app.routes.models import Strict, errors

router = APIRouter(prefix="/control", tags=["control"])


class AcquireIn(Strict):
    takeover: bool = Field(
        default=False, description="take the lease from its holder (admin, or the holder's role)"
    )


class LeaseOut(BaseModel):
    lease: dict[str, Any] | None = Field(
        description="holder, role, acquired_s and last_heartbeat_s (simulated s), "
        "heartbeat_age_s, timeout_s; null when free"
    )
    took_over_from: str | None = Field(
        default=None, description="the previous holder on a takeover"
    )


@router.post("/acquire", response_model=LeaseOut, responses=errors(401, 403, 409))
async def acquire(user: Operator, worker: Live, au: Audit, body: AcquireIn | None = None) -> Any:
    takeover = bool(body and body.takeover)
    params = {"takeover": takeover}
    res = await call_worker(
        worker, "acquire", {"user": user.name, "role": user.role, "takeover": takeover}
    )
    prev = res.get("took_over_from")
    words = f"{user.name} took over control from {prev}" if prev else f"{user.name} in control"
    await au.ok({**params, "previous_holder": prev}, words)
    return res


@router.post("/release", response_model=LeaseOut, responses=errors(401, 403, 409))
async def release(user: Operator, worker: Live, au: Audit) -> Any:
    res = await call_worker(worker, "release", {"user": user.name})
    await au.ok({}, f"{user.name} released control")
    return res


@router.post("/heartbeat", response_model=LeaseOut, responses=errors(401, 403, 409))
async def heartbeat(user: Operator, worker: Live) -> Any:
    """Keeps the lease.  Accepted heartbeats are not audited (a keep-alive, not a
    command, several a second); refused ones are."""
    return await call_worker(worker, "heartbeat", {"user": user.name})
