"""Full-rate recordings of the live loop, one per lease session.

A session starts when someone takes the lease and ends when the lease is gone and the
machine stands still (so a stop after a lost heartbeat is in it).  The worker appends
the twin's full-rate chunks to ``recordings/<id>/data.f64``: rows of float64 in the
column order of :data:`COLUMNS` (CONTRACT.md), raw and append-only, so a killed process
leaves at most a torn last row, which the reader drops.  The index is the
``recordings`` table.  Missing signals are written as NaN.

A recording (about 2 GB an hour) never takes the disk's last ``reserve_bytes``: the
audit trail is written there, and a command that cannot be audited is refused, so a
full disk would leave the console unable to move the machine.  Below the reserve the
recording pauses, with an alarm in words; it goes on once there is room again
(hysteresis: the reserve and 10 %), saying what is missing.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import logging
import math
import os
import secrets
import shutil
import threading
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Executor
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from app.db import Database

log = logging.getLogger(__name__)

JOINTS = ("zeta", "theta", "phi")
MANIPULATORS = ("left", "right")
SIGNALS = ("reference", "position_motor", "position_load", "torque_command_Nm", "torque_motor_Nm")
COLUMNS: tuple[str, ...] = (
    ("t_s",)
    + tuple(f"{m}.{j}.{s}" for m in MANIPULATORS for j in JOINTS for s in SIGNALS)
    + ("field_x_T", "field_y_T", "field_z_T")
)
DATA_FILE = "data.f64"
ID_CHARS = set("abcdefghijklmnopqrstuvwxyz0123456789-TZ")


def valid_id(rec_id: str) -> bool:
    return 0 < len(rec_id) <= 64 and set(rec_id) <= ID_CHARS


#: the disk space a recording leaves free, bytes (assumed: the audit trail writes a few
#: hundred bytes a command, so 1 GiB is years of it, and the database's own journal)
RESERVE_BYTES = 1 << 30
#: how often the free space is looked at while recording, s (wall time)
FREE_SPACE_PERIOD_S = 1.0


def human_size(n: float) -> str:
    for unit, k in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= k:
            return f"{n / k:.3g} {unit}"
    return f"{n:.0f} bytes"


class Recorder:
    """Worker side: one open session at a time.

    ``errors`` (optional) receives what the loop should raise as alarms: the pause of a
    recording that reached the disk reserve, and its going on."""

    def __init__(
        self,
        db: Database,
        root: Path,
        reserve_bytes: int = RESERVE_BYTES,
        errors: deque[str] | None = None,
    ) -> None:
        self.db = db
        self.root = Path(root)
        self.current_id: str | None = None
        self._file: io.FileIO | None = None
        #: bytes of whole rows in the open file: a failed write is cut back to it
        self._size = 0
        self.reserve_bytes = int(reserve_bytes)
        self.errors: deque[str] = deque(maxlen=20) if errors is None else errors
        self._free_checked = -math.inf  # monotonic time of the last look
        #: (simulated time the pause began, rows not written) while paused
        self._paused: tuple[float, int] | None = None
        #: rows not written for want of disk space, over this recorder's life
        self.withheld_rows = 0

    def free_bytes(self) -> int:
        st = os.statvfs(self.root if self.root.exists() else self.root.parent)
        return int(st.f_bavail) * int(st.f_frsize)

    def _room(self, t0: float) -> bool:
        """Whether a chunk starting at simulated ``t0`` may be written (the reserve)."""
        now = time.monotonic()
        if now - self._free_checked < FREE_SPACE_PERIOD_S:
            return self._paused is None
        self._free_checked = now
        try:
            free = self.free_bytes()
        except OSError:
            return self._paused is None  # cannot tell: as before
        if self._paused is None and free < self.reserve_bytes:
            self._paused = (t0, 0)
            self.errors.append(
                f"the disk has less than {human_size(self.reserve_bytes)} free: the session "
                "recording pauses "
                f"at t = {t0:.3f} s (that room is kept for the audit trail); free space "
                "to let it go on"
            )
            log.warning("recording paused: %d bytes free, reserve %d", free, self.reserve_bytes)
        elif self._paused is not None and free >= 1.1 * self.reserve_bytes:
            since, rows = self._paused
            self._paused = None
            self.errors.append(
                f"the session recording goes on at t = {t0:.3f} s; its signals from "
                f"t = {since:.3f} s ({t0 - since:.3f} s, {rows} rows) are missing "
                "(the disk was full to its reserve)"
            )
        return self._paused is None

    @property
    def active(self) -> bool:
        return self._file is not None

    @staticmethod
    def new_id() -> str:
        """A session's id: its UTC start and 6 random hex digits."""
        return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + "-" + secrets.token_hex(3)

    def start(self, user: str, time_s: float, rec_id: str | None = None) -> str:
        self.stop()
        rec_id = rec_id or self.new_id()
        path = self.root / rec_id
        path.mkdir(parents=True, exist_ok=True)
        (path / "columns.json").write_text(json.dumps(COLUMNS))
        # the row first: data that no row lists could never be found or downloaded
        self.db.execute(
            "INSERT INTO recordings (id, user, start_time_s, columns, path) VALUES (?, ?, ?, ?, ?)",
            (rec_id, user, time_s, json.dumps(COLUMNS), str(path)),
        )
        try:
            self._file = io.FileIO(path / DATA_FILE, "ab")
        except OSError:
            self.db.execute("DELETE FROM recordings WHERE id = ?", (rec_id,))
            raise
        row = 8 * len(COLUMNS)
        self._size = os.fstat(self._file.fileno()).st_size // row * row
        self.current_id = rec_id
        return rec_id

    def close_stale(self) -> int:
        """Sessions a killed live loop left open (no end): ended now, so the list does not
        say "still recording" of them for ever; returns how many."""
        if self._file is not None:
            return 0
        cur = self.db.execute(
            "UPDATE recordings SET ended_utc = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') "
            "WHERE ended_utc IS NULL"
        )
        return int(getattr(cur, "rowcount", 0) or 0)

    def append(self, chunk: dict[str, Any]) -> int:
        """Write one chunk of the twin's ``recording_chunk()``; returns the rows written."""
        if self._file is None or not chunk:
            return 0
        t = np.asarray(chunk.get("t_s", ()), dtype=np.float64)
        n = t.shape[0]
        if n == 0:
            return 0
        if not self._room(float(t[0])):
            assert self._paused is not None  # what _room's False means
            since, rows = self._paused
            self._paused = (since, rows + n)
            self.withheld_rows += n
            return 0
        block = np.full((n, len(COLUMNS)), np.nan)
        for i, c in enumerate(COLUMNS):
            v = chunk.get(c)
            if v is not None:
                a = np.asarray(v, dtype=np.float64).reshape(-1)
                if a.shape[0] == n:
                    block[:, i] = a
        self._write_rows(memoryview(block.tobytes()))
        return n

    def _write_rows(self, data: memoryview) -> None:
        """All of ``data`` or none of it: a short write (a full disk writes part of a
        chunk, then refuses) is cut back to the last whole row, so rows written once
        the disk has room again start on a row boundary (else every later row would be
        shifted, its t_s another column's value, with no error anywhere)."""
        assert self._file is not None
        done = 0
        try:
            while done < len(data):
                k = self._file.write(data[done:])
                if not k:
                    raise OSError(errno.ENOSPC, "short write to the recording")
                done += k
        except OSError:
            with contextlib.suppress(OSError):
                os.ftruncate(self._file.fileno(), self._size)
            raise
        self._size += len(data)

    def stop(self) -> None:
        if self._file is None:
            return
        if self._paused is not None:
            since, rows = self._paused
            self.errors.append(
                f"the session recording ended with its signals from t = {since:.3f} s "
                f"missing ({rows} rows): the disk was full to its reserve"
            )
            self._paused = None
        self._free_checked = -math.inf  # the next session looks at once
        self._file.close()
        self._file = None
        self.db.execute(
            "UPDATE recordings SET ended_utc = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?",
            (self.current_id,),
        )
        self.current_id = None


#: the most rows of a session recording waiting for a slow disk (60 s at 2 kHz, about
#: 33 MB): beyond it chunks are dropped, with an alarm, rather than the live loop's
#: process growing until it is killed (docs/reliability.md)
MAX_BACKLOG_ROWS = 120_000


class QueuedRecorder:
    """A :class:`Recorder` whose writes run on ``executor`` (one thread, so in order): a
    slow disk holds up that thread, never the live loop (an unbuffered write of a
    chunk can wait on the kernel's writeback for longer than the 100 ms lag fault).

    ``start``, ``append`` and ``stop`` are all queued: the session's id is made here,
    its directory, file and row there, so the loop waits for nothing (not even a backlog
    of slow writes).  What fails on the thread is logged and kept in ``errors`` (words)
    for the loop to raise as alarms; a session whose start failed records nothing.

    The backlog is bounded (``max_backlog_rows``): a disk that stays stuck does not grow
    the process without end.  Past the bound a chunk is dropped, the first drop says so
    in ``errors`` with its simulated time, and once the backlog is down to half the
    recording goes on and says how much is missing (the gap shows in ``t_s``)."""

    def __init__(
        self,
        rec: Recorder,
        executor: Executor,
        errors: deque[str],
        max_backlog_rows: int = MAX_BACKLOG_ROWS,
    ) -> None:
        self._rec = rec
        self._ex = executor
        self.errors = errors
        self.current_id: str | None = None
        self.max_backlog_rows = max_backlog_rows
        self._pending = 0  # rows queued and not yet written (read here, lowered there)
        self._lock = threading.Lock()
        self._dropped = 0  # rows dropped in the current gap
        self._gap_from_s: float | None = None
        #: rows dropped over this recorder's life (telemetry for tests and the log)
        self.dropped_rows = 0

    @property
    def active(self) -> bool:
        return self.current_id is not None

    @property
    def backlog_rows(self) -> int:
        with self._lock:
            return self._pending

    def start(self, user: str, time_s: float) -> str:
        self.stop()
        rec_id = Recorder.new_id()
        self._ex.submit(self._guarded, self._rec.start, user, time_s, rec_id)
        self.current_id = rec_id
        return rec_id

    def append(self, chunk: dict[str, Any]) -> int:
        """Queue a chunk; returns its rows (0 when not recording or dropped)."""
        n = len(chunk.get("t_s", ())) if chunk else 0
        if not (self.active and n):
            return 0
        with self._lock:
            pending = self._pending
            room = pending == 0 or pending + n <= self.max_backlog_rows
            if self._gap_from_s is not None:  # goes on once down to half (hysteresis)
                room = pending == 0 or (room and pending <= self.max_backlog_rows // 2)
            if room:
                self._pending += n
            full = not room
        if full:
            self._drop(chunk, n)
            return 0
        if self._gap_from_s is not None:
            t = float(chunk["t_s"][0])
            self.errors.append(
                f"the session recording goes on at t = {t:.3f} s; its signals from "
                f"t = {self._gap_from_s:.3f} s ({t - self._gap_from_s:.3f} s, "
                f"{self._dropped} rows) are missing"
            )
            self._gap_from_s, self._dropped = None, 0
        self._ex.submit(self._write, chunk, n)
        return n

    def _drop(self, chunk: dict[str, Any], n: int) -> None:
        if self._gap_from_s is None:
            self._gap_from_s = float(chunk["t_s"][0])
            self.errors.append(
                f"the disk is too slow for the session recording: its signals from "
                f"t = {self._gap_from_s:.3f} s are not recorded until it catches up"
            )
            log.warning("recording backlog full (%d rows): dropping", self.max_backlog_rows)
        self._dropped += n
        self.dropped_rows += n

    def _write(self, chunk: dict[str, Any], n: int) -> None:
        try:
            self._guarded(self._rec.append, chunk)
        finally:
            with self._lock:
                self._pending -= n

    def stop(self) -> None:
        if self.active:
            if self._gap_from_s is not None:
                self.errors.append(
                    f"the session recording ended with its signals from "
                    f"t = {self._gap_from_s:.3f} s missing ({self._dropped} rows): the disk "
                    "had not caught up in time"
                )
            self.current_id = None
            self._gap_from_s, self._dropped = None, 0
            self._ex.submit(self._guarded, self._rec.stop)

    def _guarded(self, fn: Any, *args: Any) -> None:
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - storage must not stop the loop
            log.exception("recording write failed")
            self.errors.append(f"the session recording could not be written: {exc}")


# ---- web side ------------------------------------------------------------------------
def _rows(path: Path) -> int:
    f = path / DATA_FILE
    return f.stat().st_size // (8 * len(COLUMNS)) if f.exists() else 0


def last_time_s(path: Path) -> float | None:
    """Simulated time of a recording's last complete row (None: no row yet).  The worker
    writes unbuffered, so a reader sees each chunk once it is written."""
    rows = _rows(path)
    if rows == 0:
        return None
    width = 8 * len(COLUMNS)
    with open(path / DATA_FILE, "rb") as f:
        f.seek((rows - 1) * width)
        row = np.frombuffer(f.read(width), dtype=np.float64)
    return float(row[0]) if row.size == len(COLUMNS) else None


def _read_rows(f: BinaryIO, start: int, count: int) -> np.ndarray:
    """Rows ``start`` .. ``start + count`` (fewer if the file ends sooner), read, not
    mapped: the recorder cuts a short write back to its last whole row, and a mapped
    page past a file's new end is SIGBUS, the whole server gone."""
    f.seek(start * 8 * len(COLUMNS))
    data = np.fromfile(f, dtype=np.float64, count=count * len(COLUMNS))  # no second copy
    n = data.size // len(COLUMNS)
    return data[: n * len(COLUMNS)].reshape(n, len(COLUMNS))


def read_recording(path: Path):  # -> servo.identification.Recording
    """A recording's rows at full precision (the float64 the loop wrote), for the
    estimators: the same columns as its CSV."""
    from servo.identification import recording_from_columns  # noqa: PLC0415

    with open(path / DATA_FILE, "rb") as f:
        data = _read_rows(f, 0, _rows(path))
    return recording_from_columns(COLUMNS, data, str(path))


def _duration(path: Path, rows: int) -> float | None:
    if rows == 0:
        return None
    with open(path / DATA_FILE, "rb") as f:
        first, last = _read_rows(f, 0, 1), _read_rows(f, rows - 1, 1)
    if first.shape[0] == 0 or last.shape[0] == 0:
        return None
    return float(last[0, 0] - first[0, 0])


def list_recordings(db: Database, limit: int = 100, before: str | None = None) -> list[dict]:
    sql, args = "SELECT * FROM recordings", list[Any]()
    if before:
        sql += " WHERE id < ?"
        args.append(before)
    sql += " ORDER BY id DESC LIMIT ?"
    args.append(limit)
    out = []
    for r in db.query(sql, args):
        rows = _rows(Path(r["path"]))
        duration = _duration(Path(r["path"]), rows)
        out.append(
            {
                "id": r["id"],
                "user": r["user"],
                "started_utc": r["started_utc"],
                "ended_utc": r["ended_utc"],
                "start_time_s": r["start_time_s"],
                "rows": rows,
                "duration_s": duration,
                "csv": f"/api/v1/recordings/{r['id']}.csv",
            }
        )
    return out


def get_path(db: Database, rec_id: str) -> Path | None:
    if not valid_id(rec_id):
        return None
    rows = db.query("SELECT path FROM recordings WHERE id = ?", (rec_id,))
    return Path(rows[0]["path"]) if rows else None


class RecordingOpen(Exception):
    """The recording is still being written (no end yet): it cannot be deleted."""


#: a deleted recording's directory while its files are removed (a leftover, after a
#: crash mid-removal, is swept by the next deletion; no row lists it)
TRASH_SUFFIX = ".deleting"
#: s: a leftover is swept once its rename is this old
TRASH_MIN_AGE_S = 600.0


def delete_recording(db: Database, root: Path, rec_id: str) -> dict[str, Any] | None:
    """Delete an ended recording, its row and its files; None if there is no such one.

    Raises :class:`RecordingOpen` for a recording without an end (the live loop writes
    it, or a killed loop left it open and the next start has not yet ended it).  The
    directory is first renamed out of the way (atomic), then the row is deleted; if
    that fails the directory is put back, so a row never lists files half removed.
    Only a directory inside ``root`` is ever removed, whatever the row says."""
    if not valid_id(rec_id):
        return None
    rows = db.query("SELECT path, ended_utc FROM recordings WHERE id = ?", (rec_id,))
    if not rows:
        return None
    if rows[0]["ended_utc"] is None:
        raise RecordingOpen(rec_id)
    root = Path(root).resolve()
    path = Path(rows[0]["path"])
    inside = path.resolve().parent == root and path.name == rec_id
    n_rows = _rows(path) if inside and path.is_dir() else 0
    size = 0
    trash: Path | None = None
    if inside and path.is_dir():
        size = sum(f.stat().st_size for f in path.iterdir() if f.is_file())
        trash = path.with_name(f".{rec_id}{TRASH_SUFFIX}")
        os.replace(path, trash)
    try:
        cur = db.execute("DELETE FROM recordings WHERE id = ? AND ended_utc IS NOT NULL", (rec_id,))
    except Exception:
        if trash is not None:
            os.replace(trash, path)
        raise
    gone = not cur.rowcount  # deleted meanwhile by another request: its files go too
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)
    # a crash's leftovers, old enough not to be another deletion's on its way (whose
    # files it may still put back: review 2026-12-21)
    now = time.time()
    for left in root.glob(f".*{TRASH_SUFFIX}"):
        with contextlib.suppress(OSError):
            if now - left.stat().st_ctime > TRASH_MIN_AGE_S:
                shutil.rmtree(left, ignore_errors=True)
    if gone:
        return None
    return {"id": rec_id, "rows": n_rows, "bytes": size, "files_removed": trash is not None}


_CSV_FMT = ["%.15g"] + ["%.10g"] * (len(COLUMNS) - 1)


def iter_csv(path: Path, decimate: int = 1, block_rows: int = 20000) -> Iterator[bytes]:
    """The CSV of a recording, every ``decimate``-th row, in blocks (streamed)."""
    yield (",".join(COLUMNS) + "\n").encode()
    n = _rows(path)
    if n == 0:
        return
    step = block_rows - block_rows % decimate or decimate
    with open(path / DATA_FILE, "rb") as f:
        for start in range(0, n, step):
            rows = _read_rows(f, start, min(step, n - start))
            if rows.shape[0] == 0:
                return  # cut back meanwhile: the rows that stand are served
            yield _csv_block(rows[::decimate])


def _csv_block(block: np.ndarray) -> bytes:
    buf = io.StringIO()
    # t_s to the microsecond also after weeks of uptime (%.10g is 1 ms at 1e6 s)
    np.savetxt(buf, block, fmt=_CSV_FMT, delimiter=",")
    return buf.getvalue().encode()
