"""``POST /ik``: the body and answer of ``mns ik`` (any role); moves nothing."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Body
from pydantic import BaseModel, ConfigDict, Field, model_validator
from starlette.concurrency import run_in_threadpool

from app.deps import AppSettings, CurrentUser
from app.errors import ApiError
from app.routes.field import MAX_FIELD_T
from app.routes.jobs import run_tool, tool_available
from app.routes.models import Direction, Finite, Strict, Vector3, errors

router = APIRouter(tags=["ik"])

IK_TIMEOUT_S = 120.0
#: IK child processes at once (each a Python with magpylib, ~1 s of a core cold); more
#: is 429 busy, so a burst of requests cannot take the cores and the thread pool the
#: login checks' long reads share
MAX_IK_RUNS = 2
_running = {"ik": 0}
Joints = dict[str, dict[str, Finite]]


class IKIn(Strict):
    direction: Direction | None = Field(
        default=None, description="one field direction, world frame"
    )
    directions: Annotated[list[Direction], Field(min_length=1, max_length=500)] | None = Field(
        default=None, description="several directions; the answer is {results: [...]}"
    )
    magnitude_T: Annotated[float, Field(gt=0, le=MAX_FIELD_T, allow_inf_nan=False)] | None = Field(
        default=None, description="field magnitude, T (default: the config's)"
    )
    point_m: Vector3 | None = Field(
        default=None, description="where, world frame, m (default: target)"
    )
    current: Joints | None = Field(
        default=None,
        description='joints to stay near, {"left": {"zeta": m, "theta": rad, "phi": rad}, '
        '"right": {...}} (default: home)',
    )

    @model_validator(mode="after")
    def _one(self) -> IKIn:
        if (self.direction is None) == (self.directions is None):
            raise ValueError("give exactly one of direction and directions")
        if self.current is not None:
            for m, js in self.current.items():
                if m not in ("left", "right") or not set(js) <= {"zeta", "theta", "phi"}:
                    raise ValueError("current: manipulators left/right, joints zeta/theta/phi")
        return self


class IKOne(BaseModel):
    """One target's answer, as ``mns ik --json`` prints it (documented, not filtered)."""

    model_config = ConfigDict(extra="allow")

    success: bool = Field(description="reached within the limits and tolerances")
    reason: str = Field(description='"ok", or why not')
    direction: list[float] | None = Field(default=None, description="the target, unit")
    point_m: list[float] | None = Field(default=None, description="where, world frame, m")
    magnitude_target_T: float | None = Field(default=None, description="the |B| asked, T")
    joints: Joints | None = Field(
        default=None, description='{"left": {"zeta": m, "theta": rad, "phi": rad}, "right": ...}'
    )
    magnets: list[dict[str, Any]] | None = Field(
        default=None, description="both magnets as magpylib cuboids (position, rotation, ...)"
    )
    field_T: list[float] | None = Field(default=None, description="the field achieved, T")
    direction_error_rad: float | None = Field(default=None, description="achieved vs asked")
    nearest_feasible_direction: list[float] | None = Field(
        default=None, description="when not reached: the nearest direction that is"
    )
    solve_time_s: float | None = None


class IKMany(BaseModel):
    """The answer to ``directions``: one IKOne each, in order."""

    model_config = ConfigDict(extra="allow")

    results: list[IKOne]


@router.post(
    "/ik",
    responses={
        200: {"model": IKOne | IKMany, "description": "the answer of mns ik"},
        **errors(401, 422, 429, 503),
    },
)
async def ik(body: Annotated[IKIn, Body()], user: CurrentUser, settings: AppSettings) -> Any:
    if not tool_available("ik"):
        raise ApiError(503, "unavailable", "the IK tool (mns ik) is not installed")
    if _running["ik"] >= MAX_IK_RUNS:
        raise ApiError(429, "busy", f"{MAX_IK_RUNS} IK solves are running; try again shortly")
    _running["ik"] += 1  # the event loop's thread only: no lock needed
    try:
        return await _solve(body, settings.config_path())
    finally:
        _running["ik"] -= 1


async def _solve(body: IKIn, config: Path) -> Any:
    files: list[str] = []
    # the server's own suite (mns serve --config, MNS_CONFIG): the one /field/plan and the
    # live loop move, not mns ik's default (review 2026-12-21: it solved on configs/suite.toml)
    argv = ["ik", "--config", str(config)]
    try:
        if body.direction is not None:
            argv += ["--direction", *map(repr, body.direction)]
        else:
            files.append(_tmp_json([list(d) for d in body.directions or []]))
            argv += ["--directions", files[-1]]
        if body.magnitude_T is not None:
            argv += ["--magnitude-T", repr(body.magnitude_T)]
        if body.point_m is not None:
            argv += ["--point", *map(repr, body.point_m)]
        if body.current is not None:
            files.append(_tmp_json(body.current))
            argv += ["--current", files[-1]]
        res = await run_in_threadpool(run_tool, argv, IK_TIMEOUT_S)
    finally:
        for f in files:
            os.unlink(f)
    if res.returncode == 2:
        raise ApiError(422, "invalid", res.error or "invalid input")
    if res.returncode not in (0, 1) or res.result is None:
        # the solver's process timed out or crashed: the server's trouble, not the input's
        raise ApiError(503, "unavailable", f"the inverse solver did not answer: {res.error}")
    return res.result  # exit 1: a target not reached, said in its success and reason


def _tmp_json(obj: Any) -> str:
    fd, path = tempfile.mkstemp(prefix="mns-ik-", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f)
    return path
