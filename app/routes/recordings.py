"""``GET /recordings`` and ``GET /recordings/{id}.csv?decimate=N`` (service, admin);
``DELETE /recordings/{id}`` (admin: about 2 GB an hour, and a recording pauses at the
disk's reserve, so the room is made by deleting the ones no longer needed)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import sys
import weakref
from collections.abc import AsyncIterator
from pathlib import Path as FsPath
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from app import recordings
from app.deps import Admin, AppSettings, Audit, Db, ServiceOrAdmin
from app.errors import ApiError
from app.routes.models import errors

router = APIRouter(prefix="/recordings", tags=["recordings"])
log = logging.getLogger("mns.recordings")

#: CSV downloads formatted at once, each by a child process (app/csv_export.py) on one of
#: the machine's two cores; more are refused 429 ``busy``
CSV_DOWNLOADS_MAX = 2
ROOT = FsPath(__file__).resolve().parents[2]


def _kill(proc: asyncio.subprocess.Process) -> None:
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()


async def _stream(proc: asyncio.subprocess.Process, rec_id: str) -> AsyncIterator[bytes]:
    """The child's CSV as it comes; a download that ends early ends the child."""
    assert proc.stdout is not None
    try:
        while chunk := await proc.stdout.read(1 << 16):
            yield chunk
        if (rc := await proc.wait()) != 0:
            log.error("the CSV of recording %s ended early: its exporter exited %d", rec_id, rc)
    finally:
        _kill(proc)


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
    responses={200: {"content": {"text/csv": {}}}, **errors(401, 403, 404, 429)},
)
async def get_csv(
    rec_id: str,
    user: ServiceOrAdmin,
    db: Db,
    request: Request,
    decimate: Annotated[int, Query(ge=1, le=100000, description="keep every N-th sample")] = 1,
) -> StreamingResponse:
    """``t_s``, then ``m.j.{reference, position_motor, position_load, torque_command_Nm,
    torque_motor_Nm}`` for m in left, right and j in zeta, theta, phi, then
    ``field_x_T, field_y_T, field_z_T`` (SI).  At most two downloads at once (429
    ``busy``), each formatted by a child process, not by the server's (whose GIL a
    STOP needs)."""
    path = await run_in_threadpool(recordings.get_path, db, rec_id)
    if path is None:
        raise ApiError(404, "not_found", f"no recording {rec_id!r}")
    if not await run_in_threadpool(path.is_dir):
        # listed, but its files were removed from the disk: not an empty recording
        # (worker review 2026-12-21: served as a CSV of its header alone)
        raise ApiError(
            404, "not_found", f"recording {rec_id!r}: its files are no longer on the disk"
        )
    children: set[asyncio.subprocess.Process] = getattr(request.app.state, "csv_children", set())
    children = {p for p in children if p.returncode is None}
    if len(children) >= CSV_DOWNLOADS_MAX:
        raise ApiError(
            429,
            "busy",
            f"{CSV_DOWNLOADS_MAX} recordings are being downloaded; try again when one has ended",
        )
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "app.csv_export", str(path), str(decimate),
        stdout=asyncio.subprocess.PIPE, cwd=ROOT, env=os.environ.copy(),
    )  # fmt: skip
    children.add(proc)
    request.app.state.csv_children = children
    body = _stream(proc, rec_id)
    weakref.finalize(body, _kill, proc)  # a response never sent: its child ends too
    return StreamingResponse(
        body,
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{rec_id}.csv"'},
    )


class DeletedOut(BaseModel):
    id: str
    rows: int = Field(description="samples it held")
    bytes: int = Field(description="disk space given back, bytes")
    files_removed: bool = Field(description="false if its files were already gone")


@router.delete("/{rec_id}", response_model=DeletedOut, responses=errors(401, 403, 404, 409))
async def delete_recording(
    rec_id: Annotated[str, Path(max_length=64)],
    user: Admin,
    db: Db,
    settings: AppSettings,
    au: Audit,
) -> DeletedOut:
    """Delete an ended recording, its files and its row, audited.  One still being
    written (no ``ended_utc``) is refused with 409 ``conflict``."""
    await au.begin({"id": rec_id})
    try:
        out = await run_in_threadpool(
            recordings.delete_recording, db, settings.recordings_dir, rec_id
        )
    except recordings.RecordingOpen as exc:
        raise ApiError(
            409,
            "conflict",
            f"recording {rec_id!r} is still being written: it ends when the lease "
            "session ends and the machine stands still",
        ) from exc
    if out is None:
        raise ApiError(404, "not_found", f"no recording {rec_id!r}")
    await au.ok(out, f"recording deleted ({recordings.human_size(out['bytes'])})")
    return DeletedOut(**out)
