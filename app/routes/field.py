"""``/field/plan`` and ``/field/target``: a field direction (and magnitude) at a point."""

from __future__ import annotations

import math
from typing import Annotated, Any

from fastapi import APIRouter
from pydantic import Field

from app.deps import Audit, Cfg, Clinician, Commands, LeaseHolder, Live, call_worker, from_login
from app.errors import ApiError
from app.routes.models import Direction, Strict, Vector3, errors

router = APIRouter(prefix="/field", tags=["field"])

#: as twin.ik.MAX_FIELD_T (not imported: the web process does not load the IK)
MAX_FIELD_T = 0.2


class FieldIn(Strict):
    direction: Direction = Field(
        description="field direction in the world frame, any non-zero length (normalized)"
    )
    magnitude_T: Annotated[float, Field(gt=0, le=MAX_FIELD_T, allow_inf_nan=False)] | None = Field(
        default=None, description="field magnitude at the point, T (default: the config's, 0.08 T)"
    )
    point_m: Vector3 | None = Field(
        default=None,
        description="where the field is wanted, world frame, m (default: the target); "
        "within the navigation sphere",
    )


def _payload(body: FieldIn, cfg: Any) -> dict[str, Any]:
    n = math.sqrt(sum(x * x for x in body.direction))
    direction = [x / n for x in body.direction]
    if body.point_m is not None:
        c = cfg.target.point_m
        r = math.dist(body.point_m, c)
        if r > cfg.target.navigation_radius_m:
            raise ApiError(
                422,
                "limit",
                f"point_m is {r:.3f} m from the target; the navigation sphere has radius "
                f"{cfg.target.navigation_radius_m} m",
            )
    return {
        "direction": direction,
        "magnitude_T": body.magnitude_T,
        "point_m": list(body.point_m) if body.point_m is not None else None,
    }


@router.post("/plan", responses=errors(401, 403, 422, 429, 503))
async def plan(body: FieldIn, user: Clinician, worker: Live, cfg: Cfg) -> dict[str, Any]:
    """The plan (goal joints of both manipulators, duration, field path); moves nothing."""
    return await call_worker(worker, "plan", _payload(body, cfg))


@router.post("/target", responses=errors(401, 403, 409, 422, 423, 503))
async def target(
    body: FieldIn,
    user: Clinician,
    holder: LeaseHolder,
    worker: Live,
    cfg: Cfg,
    au: Audit,
    cmd: Commands,
) -> Any:
    """Plans and starts the move (needs the lease); answers with the plan.

    Optional headers (docs/reliability.md): ``Idempotency-Key`` (a duplicate is answered
    with the first answer, not executed again) and ``X-Command-Seq`` (an older command
    arriving after a newer one is refused 409 ``stale_command``)."""
    p = _payload(body, cfg)

    async def run() -> dict[str, Any]:
        await au.begin({**p, **cmd.payload()})
        res = await call_worker(worker, "target", {**from_login(user), **p, **cmd.payload()})
        await au.ok({**p, **cmd.payload()}, {"started": True, "duration_s": res.get("duration_s")})
        return res

    return await cmd.once(p, run)
