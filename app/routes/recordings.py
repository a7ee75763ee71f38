"""``GET /recordings`` and ``GET /recordings/{id}.csv?decimate=N`` (service, admin)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from app import recordings
from app.deps import Db, ServiceOrAdmin
from app.errors import ApiError
from app.routes.models import errors

router = APIRouter(prefix="/recordings", tags=["recordings"])


class RecordingOut(BaseModel):
    id: str
    user: str | None = Field(description="who held the lease")
    started_utc: str
    ended_utc: str | None = Field(description="null while recording")
    start_time_s: float | None = Field(description="simulated time at the start, s")
    rows: int = Field(description="samples at the servo rate")
    duration_s: float | None = Field(description="simulated duration, s")
    csv: str = Field(description="where to download it")


class RecordingsOut(BaseModel):
    items: list[RecordingOut]
    columns: list[str] = Field(description="the CSV's columns, in order")


@router.get("", response_model=RecordingsOut, responses=errors(401, 403))
async def list_recordings(
    user: ServiceOrAdmin, db: Db, limit: Annotated[int, Query(ge=1, le=1000)] = 100
) -> RecordingsOut:
    items = await run_in_threadpool(recordings.list_recordings, db, limit)
    return RecordingsOut(items=[RecordingOut(**r) for r in items], columns=list(recordings.COLUMNS))


@router.get(
    "/{rec_id}.csv",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/csv": {}}}, **errors(401, 403, 404)},
)
async def get_csv(
    rec_id: str,
    user: ServiceOrAdmin,
    db: Db,
    decimate: Annotated[int, Query(ge=1, le=100000, description="keep every N-th sample")] = 1,
) -> StreamingResponse:
    """``t_s``, then ``m.j.{reference, position_motor, position_load, torque_command_Nm,
    torque_motor_Nm}`` for m in left, right and j in zeta, theta, phi, then
    ``field_x_T, field_y_T, field_z_T`` (SI)."""
    path = await run_in_threadpool(recordings.get_path, db, rec_id)
    if path is None:
        raise ApiError(404, "not_found", f"no recording {rec_id!r}")
    if not await run_in_threadpool(path.is_dir):
        # listed, but its files were removed from the disk: not an empty recording
        # (worker review 2026-12-21: served as a CSV of its header alone)
        raise ApiError(
            404, "not_found", f"recording {rec_id!r}: its files are no longer on the disk"
        )
    return StreamingResponse(
        recordings.iter_csv(path, decimate),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{rec_id}.csv"'},
    )
