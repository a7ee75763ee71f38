"""``/field/plan`` and ``/field/target``: a field direction (and magnitude) at a point."""

from __future__ import annotations

import math
from typing import Annotated, Any

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field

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


Joints = dict[str, dict[str, float]]


class PlanOut(BaseModel):
    """A field plan as the live loop makes it (documented, not filtered: its keys are the
    loop's; contract review 2026-12-21: the schema was empty)."""

    model_config = ConfigDict(extra="allow")

    direction: list[float] = Field(description="the goal direction, unit, world frame")
    magnitude_T: float | None = Field(description="the goal |B|, T")
    point_m: list[float] = Field(description="where, world frame, m")
    goal: Joints = Field(description='goal joints, {"left": {"zeta": m, "theta": rad, '
                         '"phi": rad}, "right": {...}}')  # fmt: skip
    duration_s: float = Field(description="the ETA: the joining stop (if moving) and the turn, s")
    field_T: list[float] | None = Field(default=None, description="the field the goal makes, T")
    direction_error_rad: float | None = Field(default=None, description="the goal's, rad")
    arc: bool | None = Field(default=None, description="the field turns along the great circle")
    times_s: list[float] | None = Field(default=None, description="PVT point times, s")
    joints: list[list[float]] | None = Field(
        default=None,
        description="PVT point positions: six joints each, left zeta, theta, phi, then "
        "right's (m, rad)",
    )
    velocities: list[list[float]] | None = Field(
        default=None, description="PVT point velocities, as joints (m/s, rad/s)"
    )
    field_path_T: list[list[float]] | None = Field(
        default=None, description="the planned field at each PVT point, T"
    )
    start_joints: Joints | None = Field(default=None, description="where the plan begins")
    stop_first_s: float | None = Field(
        default=None, description="the joining stop of a motion under way, s (0 at rest)"
    )
    planned_at_s: float | None = Field(
        default=None, description="the simulated time the plan joins the reference, s"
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


@router.post("/plan", responses={200: {"model": PlanOut}, **errors(401, 403, 422, 429, 503)})
async def plan(body: FieldIn, user: Clinician, worker: Live, cfg: Cfg) -> dict[str, Any]:
    """The plan (goal joints of both manipulators, duration, field path); moves nothing."""
    return await call_worker(worker, "plan", _payload(body, cfg))


@router.post("/target", responses={200: {"model": PlanOut}, **errors(401, 403, 409, 422, 423, 503)})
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
