"""Saved field vectors for the console: ``GET /vectors`` (any role),
``PUT /vectors/{name}`` and ``DELETE /vectors/{name}`` (clinician)."""

from __future__ import annotations

import json
import math
from typing import Annotated

from fastapi import APIRouter, Path
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from app.deps import Audit, Clinician, CurrentUser, Db
from app.errors import ApiError
from app.routes.models import Direction, Strict, errors

router = APIRouter(prefix="/vectors", tags=["vectors"])

Name = Annotated[str, Path(pattern=r"^[A-Za-z0-9 _.-]{1,64}$")]


class VectorIn(Strict):
    direction: Direction = Field(description="field direction, world frame (normalized)")
    magnitude_T: Annotated[float, Field(gt=0, le=0.2, allow_inf_nan=False)] | None = Field(
        default=None, description="T"
    )


class VectorOut(BaseModel):
    name: str
    direction: list[float] = Field(description="unit vector, world frame")
    magnitude_T: float | None = Field(description="T")
    created_by: str | None


@router.get("", response_model=list[VectorOut], responses=errors(401))
async def list_vectors(user: CurrentUser, db: Db) -> list[VectorOut]:
    rows = await run_in_threadpool(
        db.query, "SELECT name, direction, magnitude_T, created_by FROM vectors ORDER BY name"
    )
    return [VectorOut(**{**r, "direction": json.loads(r["direction"])}) for r in rows]


@router.put("/{name}", response_model=VectorOut, responses=errors(401, 403, 422))
async def put_vector(name: Name, body: VectorIn, user: Clinician, db: Db, au: Audit) -> VectorOut:
    n = math.sqrt(sum(x * x for x in body.direction))
    d = [x / n for x in body.direction]
    await au.begin({"name": name, "direction": d, "magnitude_T": body.magnitude_T})
    await db.run(  # a write waits for the disk: not on the event loop
        db.execute,
        "INSERT OR REPLACE INTO vectors (name, direction, magnitude_T, created_by) "
        "VALUES (?, ?, ?, ?)",
        (name, json.dumps(d), body.magnitude_T, user.name),
    )
    await au.ok({"name": name, "direction": d, "magnitude_T": body.magnitude_T}, "saved")
    return VectorOut(name=name, direction=d, magnitude_T=body.magnitude_T, created_by=user.name)


@router.delete("/{name}", status_code=204, responses=errors(401, 403, 404))
async def delete_vector(name: Name, user: Clinician, db: Db, au: Audit) -> None:
    await au.begin({"name": name})
    cur = await db.run(db.execute, "DELETE FROM vectors WHERE name = ?", (name,))
    if cur.rowcount == 0:
        raise ApiError(404, "not_found", f"no vector {name!r}")
    await au.ok({"name": name}, "deleted", status=204)
