"""``POST /jog``: the service engineer moves one joint (service role, lease)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field, model_validator

from app.deps import (
    Audit,
    Commands,
    LeaseHolder,
    Live,
    Service,
    arrival_s,
    call_worker,
    from_login,
)
from app.routes.models import JointName, Manipulator, Strict, errors

router = APIRouter(tags=["jog"])

Small = Annotated[float, Field(allow_inf_nan=False, ge=-10, le=10)]


class JogIn(Strict):
    manipulator: Manipulator
    joint: JointName
    velocity: Small | None = Field(
        default=None,
        description="m/s (zeta) or rad/s; lasts 200 ms unless repeated; at most the "
        "joint's jog_velocity_max",
    )
    delta: Small | None = Field(
        default=None,
        description="relative move, m (zeta) or rad; the result within the soft limits",
    )

    @model_validator(mode="after")
    def _one(self) -> JogIn:
        if (self.velocity is None) == (self.delta is None):
            raise ValueError("give exactly one of velocity and delta")
        return self


class JogOut(BaseModel):
    accepted: bool
    time_s: float = Field(description="simulated time of acceptance, s")


@router.post("/jog", response_model=JogOut, responses=errors(401, 403, 409, 422, 423, 503))
async def jog(
    request: Request,
    body: JogIn,
    user: Service,
    holder: LeaseHolder,
    worker: Live,
    au: Audit,
    cmd: Commands,
) -> Any:
    """Optional ``Idempotency-Key`` and ``X-Command-Seq`` as for ``/field/target``.  A jog
    that reaches the live loop more than ``safety.jog_max_age_s`` (1 s) after it reached
    the server (a slow audit disk) is refused 503 ``late``, not executed late."""
    p = body.model_dump()
    heard = arrival_s(request)

    async def run() -> dict[str, Any]:
        await au.begin({**p, **cmd.payload()})
        payload = {**from_login(user), **p, **cmd.payload()}
        res = await call_worker(worker, "jog", payload, heard_s=heard)
        await au.ok({**p, **cmd.payload()}, "jog accepted")
        return JogOut.model_validate(res).model_dump()

    return await cmd.once(p, run)
