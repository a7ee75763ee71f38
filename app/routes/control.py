"""``/control/acquire|release|heartbeat``: the single operator-in-control lease.

The lease lives in the worker's supervisor (in simulated time): a holder that sends no
heartbeat for ``safety.heartbeat_timeout_s`` loses it, and a moving machine stops.
"""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from app.deps import (
    Audit,
    Live,
    Operator,
    ServiceOrAdmin,
    arrival_s,
    call_worker,
    from_login,
)
from app.errors import ApiError
from app.routes.models import Strict, errors
from app.routes.state import drop_all, mute_heartbeats
from app.worker import FAULT_INJECTION_ENV, MAX_STALL_S, fault_injection_enabled

router = APIRouter(prefix="/control", tags=["control"])


class AcquireIn(Strict):
    takeover: bool = Field(
        default=False, description="take the lease from its holder (admin, or the holder's role)"
    )


class LeaseOut(BaseModel):
    lease: dict[str, Any] | None = Field(
        description="holder, role, acquired_s and last_heartbeat_s (simulated s), "
        "heartbeat_age_s, heartbeat_gap_max_s (the longest time between two of its "
        "heartbeats), timeout_s, login_tag (a hash standing for the holding login: the "
        "shared 3D scene steers for that login only); null when free"
    )
    took_over_from: str | None = Field(
        default=None, description="the previous holder on a takeover"
    )


@router.post("/acquire", response_model=LeaseOut, responses=errors(401, 403, 409))
async def acquire(user: Operator, worker: Live, au: Audit, body: AcquireIn | None = None) -> Any:
    takeover = bool(body and body.takeover)
    params = {"takeover": takeover}
    await au.begin(params)
    res = await call_worker(
        worker,
        "acquire",
        {**from_login(user), "role": user.role, "takeover": takeover},
    )
    prev = res.get("took_over_from")
    whom = f"another login of {prev}" if prev == user.name else prev
    words = f"{user.name} took over control from {whom}" if prev else f"{user.name} in control"
    await au.ok({**params, "previous_holder": prev}, words)
    return res


@router.post("/release", response_model=LeaseOut, responses=errors(401, 403, 409))
async def release(user: Operator, worker: Live, au: Audit) -> Any:
    await au.begin({})
    res = await call_worker(worker, "release", from_login(user))
    await au.ok({}, f"{user.name} released control")
    return res


@router.post("/heartbeat", response_model=LeaseOut, responses=errors(401, 403, 409))
async def heartbeat(request: Request, user: Operator, worker: Live) -> Any:
    """Keeps the lease, stamped with when the request came (not after its login was
    checked).  Accepted heartbeats are not audited (a keep-alive, not a command, several
    a second); refused ones are."""
    return await call_worker(worker, "heartbeat", from_login(user), heard_s=arrival_s(request))


#: the drive faults of the twin-level catalogue (twin.faults.CASES; not imported here:
#: the web process does not load the twin)
DRIVE_FAULTS = (
    "encoder_freeze",
    "encoder_jump",
    "encoder_nan",
    "amplifier_saturation",
    "amplifier_fault",
    "clear",  # every drive fault taken away again
)


class FaultIn(Strict):
    fault: Literal[
        "stall",
        "audit_write_failure",
        "slow_disk",
        "slow_reads",
        "drop_telemetry",
        "mute_socket_heartbeats",
        "drive",
    ] = Field(
        description="stall: the live loop does not run for `seconds`; audit_write_failure: "
        "writes to the audit table fail (web process and worker) while `on`; slow_disk: "
        "database writes (web process and worker) hang for `seconds`; slow_reads: the web "
        "process's database reads hang for `seconds`; drop_telemetry: the server closes "
        "every open telemetry socket (1012) at once; mute_socket_heartbeats: the telemetry "
        "sockets stay open but answer no heartbeat and no STOP for `seconds`; drive: the "
        "twin's drives get the fault `drive` (an encoder that freezes, jumps or gives a "
        "non-finite value, an amplifier that saturates or drops its torque)"
    )
    drive: Literal[DRIVE_FAULTS] | None = Field(  # type: ignore[valid-type]
        default=None, description="with fault drive: which (twin.faults.CASES)"
    )
    seconds: float = Field(default=0.0, ge=0.0, le=MAX_STALL_S, allow_inf_nan=False)
    on: bool = True


@router.post("/fault-injection", include_in_schema=False)
async def fault_injection(
    body: FaultIn, request: Request, user: ServiceOrAdmin, worker: Live, au: Audit
) -> Any:
    """Test servers only: refused (403 ``fault_injection_disabled``) unless the server
    was started with ``MNS_FAULT_INJECTION=1``.  Audited like any command; not in the
    OpenAPI document (docs/reliability.md describes it)."""
    if not fault_injection_enabled():
        raise ApiError(
            403,
            "fault_injection_disabled",
            f"fault injection needs the server started with {FAULT_INJECTION_ENV}=1",
        )
    params = body.model_dump()
    db = request.app.state.db
    if body.fault == "audit_write_failure" and not body.on:
        db.fail_audit_writes = False
        res = await call_worker(worker, "inject", params)
        await au.ok(params, "fault injection: audit writes work again")
        return res
    await au.begin(params)
    if body.fault == "audit_write_failure":
        await au.ok(params, "fault injection: audit writes fail from now on")
        res = await call_worker(worker, "inject", params)
        db.fail_audit_writes = True
        return res
    if body.fault == "slow_disk":
        if not 0.0 < body.seconds:
            raise ApiError(422, "invalid", "slow_disk needs seconds > 0")
        await au.ok(params, f"fault injection: database writes hang for {body.seconds:.3f} s")
        res = await call_worker(worker, "inject", params)
        await run_in_threadpool(db.hold_writes, body.seconds)
        return res
    if body.fault == "slow_reads":
        if not 0.0 < body.seconds:
            raise ApiError(422, "invalid", "slow_reads needs seconds > 0")
        await au.ok(params, f"fault injection: database reads hang for {body.seconds:.3f} s")
        db.hold_reads(body.seconds)  # the worker does not read: only the web process
        return {"injected": "slow_reads", "seconds": body.seconds}
    if body.fault == "mute_socket_heartbeats":
        if not 0.0 < body.seconds:
            raise ApiError(422, "invalid", "mute_socket_heartbeats needs seconds > 0")
        mute_heartbeats(body.seconds)
        await au.ok(params, f"fault injection: socket heartbeats unanswered {body.seconds:.3f} s")
        return {"injected": "mute_socket_heartbeats", "seconds": body.seconds}
    if body.fault == "drive":
        if body.drive is None:
            raise ApiError(422, "invalid", f"drive needs drive: one of {', '.join(DRIVE_FAULTS)}")
        await au.begin(params)
        res = await call_worker(worker, "inject", params)
        await au.ok(params, f"fault injection: drive fault {body.drive}")
        return res
    if body.fault == "drop_telemetry":
        n = await drop_all(request.app)
        await au.ok({**params, "sockets": n}, f"fault injection: {n} telemetry sockets dropped")
        return {"injected": "drop_telemetry", "sockets": n}
    res = await call_worker(worker, "inject", params)
    await au.ok(params, f"fault injection: loop stall of {body.seconds:.3f} s")
    return res
