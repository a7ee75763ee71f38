"""Request and response pieces shared by the routers; every number is SI."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field

Manipulator = Literal["left", "right"]
JointName = Literal["zeta", "theta", "phi"]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Coord = Annotated[float, Field(allow_inf_nan=False, ge=-1e3, le=1e3)]


def _nonzero(v: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.sqrt(sum(x * x for x in v))
    if not n > 1e-9:
        raise ValueError("the direction must not be the zero vector")
    return v


#: a JSON array is a tuple (FastAPI validates the parsed body in Python, where the strict
#: mode of the request models takes no list for a tuple)
Listed = BeforeValidator(lambda v: tuple(v) if isinstance(v, list) else v)
Vector3 = Annotated[tuple[Coord, Coord, Coord], Listed]
Direction = Annotated[Vector3, AfterValidator(_nonzero)]


class Strict(BaseModel):
    """A request body: no key it does not name, and no value of another type coerced
    into its own (``{"takeover": 0}`` was taken for false, ``"1.5"`` for a number; the
    fuzzing's negative cases, issue 8).  An integer is still a number."""

    model_config = ConfigDict(extra="forbid", strict=True)


class Detail(BaseModel):
    code: str = Field(description="stable error code, e.g. lease_required, stop_latched")
    message: str = Field(description="what went wrong, for a person")
    nearest_feasible_direction: list[float] | None = Field(
        default=None,
        description="unreachable field targets: a unit direction that plans from the present "
        "pose: the nearest reachable at the requested magnitude, or, when the goal is "
        "reachable but its turn dead-ends, the furthest along the same arc",
    )
    reachable_magnitude_T: float | None = Field(
        default=None,
        description="unreachable field targets: the largest configured field magnitude below "
        "the request whose turn to the same direction plans from the present pose, T",
    )


class ErrorOut(BaseModel):
    detail: Detail


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for the listed error statuses."""
    words = {
        401: "not authenticated",
        403: "role not allowed (or CSRF token missing)",
        409: "lease conflict",
        422: "invalid or unreachable input",
        423: "STOP latched",
        429: "busy",
        503: "live loop unavailable",
    }
    return {c: {"model": ErrorOut, "description": words.get(c, "error")} for c in codes}
