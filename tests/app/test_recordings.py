"""Recordings: one per lease session, full rate, CSV in the CONTRACT's columns."""

from __future__ import annotations

import csv
import io
import threading

import pytest
from conftest import Api

from app.recordings import Recorder

COLUMNS = (
    ["t_s"]
    + [
        f"{m}.{j}.{s}"
        for m in ("left", "right")
        for j in ("zeta", "theta", "phi")
        for s in (
            "reference",
            "position_motor",
            "position_load",
            "torque_command_Nm",
            "torque_motor_Nm",
        )
    ]
    + ["field_x_T", "field_y_T", "field_z_T"]
)


class _GatedDisk(Recorder):
    """A Recorder whose appends wait until ``gate`` is set (10 s at most): a disk that
    hangs."""

    def __init__(self, db, root) -> None:  # type: ignore[no-untyped-def]
        super().__init__(db, root)
        self.gate = threading.Event()

    def append(self, chunk):  # type: ignore[no-untyped-def]
        self.gate.wait(10.0)
        return super().append(chunk)


def _one_session(api: Api) -> dict:
    api.post("cli", "/control/acquire", {})
    api.post("cli", "/field/target", {"direction": [1.0, 0.0, 1.0]})
    api.wait(lambda s: s["mode"] == "ready", heartbeat="cli")
    api.post("cli", "/control/release")
    api.wait(lambda s: s["recording"] is None)
    r = api.get("svc", "/recordings")
    assert r.status_code == 200
    assert r.json()["columns"] == COLUMNS
    return r.json()["items"][0]


def test_a_session_is_recorded_and_served_as_csv(api: Api) -> None:
    rec = _one_session(api)
    assert rec["user"] == "cli" and rec["ended_utc"] is not None and rec["rows"] > 100
    full = api.get("svc", f"/recordings/{rec['id']}.csv")
    assert full.status_code == 200 and full.headers["content-type"].startswith("text/csv")
    rows = list(csv.reader(io.StringIO(full.text)))
    assert rows[0] == COLUMNS
    assert len(rows) - 1 == rec["rows"]
    t = [float(x[0]) for x in rows[1:]]
    period = 0.0005  # configs/suite.toml [servo] period_s: full rate
    assert all(abs((b - a) - period) < 1e-9 for a, b in zip(t, t[1:], strict=False))
    dec = api.get("svc", f"/recordings/{rec['id']}.csv", params={"decimate": 10})
    drows = list(csv.reader(io.StringIO(dec.text)))
    assert drows[0] == COLUMNS and len(drows) - 1 == -(-rec["rows"] // 10)
    assert drows[1:3] == [rows[1], rows[11]]
    assert api.get("svc", "/recordings/../../etc/passwd.csv").status_code == 404
    assert api.get("svc", "/recordings/nope.csv").status_code == 404
    assert api.get("svc", f"/recordings/{rec['id']}.csv", params={"decimate": 0}).status_code == 422
    # its files removed from the disk: a 404 that says so, not a CSV of the header alone
    import shutil

    shutil.rmtree(api.app.state.settings.recordings_dir / rec["id"])
    gone = api.get("svc", f"/recordings/{rec['id']}.csv")
    assert gone.status_code == 404 and "no longer on the disk" in gone.text, gone.text


def test_last_time_is_the_last_complete_row_written(tmp_path) -> None:
    import numpy as np

    from app import recordings
    from app.db import Database

    db = Database(tmp_path / "mns.sqlite3")
    rec = recordings.Recorder(db, tmp_path / "recordings")
    rec_id = rec.start("svc", 0.0)
    path = recordings.get_path(db, rec_id)
    assert path is not None and recordings.last_time_s(path) is None
    rec.append({"t_s": np.array([0.0005, 0.001, 0.0015])})
    assert recordings.last_time_s(path) == 0.0015  # unbuffered: on disk at once
    with open(path / recordings.DATA_FILE, "ab") as f:  # a row half written
        f.write(np.zeros(3).tobytes())
    assert recordings.last_time_s(path) == 0.0015
    rec.stop()


def test_the_loop_queues_its_recording_and_a_slow_disk_holds_up_only_the_writer(
    tmp_path,
) -> None:
    """The worker's recorder (QueuedRecorder): start, append and stop return at once
    however long the disk takes; the rows land in order, the last chunk before the stop
    included; a write that fails comes back in words."""
    import collections
    import time
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from app.db import Database
    from app.recordings import QueuedRecorder, Recorder, last_time_s

    db = Database(tmp_path / "mns.db")
    errors: collections.deque[str] = collections.deque()
    with ThreadPoolExecutor(max_workers=1) as writer:
        disk = _GatedDisk(db, tmp_path / "rec")
        rec = QueuedRecorder(disk, writer, errors)
        t0 = time.monotonic()
        rec.start("svc", -1.0)  # a session ended before the next began, behind a slow disk
        rec.append({"t_s": np.array([-0.5])})
        rec_id = rec.start("svc", 0.0)
        for k in range(3):
            t = 0.25 * k + 0.0005 * np.arange(1, 501)
            assert rec.append({"t_s": t}) == 500
        rec.stop()
        assert not rec.active and time.monotonic() - t0 < 0.5  # nothing waited for the disk
        disk.gate.set()
    path = tmp_path / "rec" / rec_id
    assert last_time_s(path) == 0.75  # every chunk, in order, before the file was closed
    with ThreadPoolExecutor(max_workers=1) as writer:
        rec = QueuedRecorder(Recorder(db, tmp_path / "rec"), writer, errors)
        rec.start("svc", 1.0)
        writer.submit(lambda: None).result()  # the queued start has run
        rec._rec._file.close()  # the disk goes away under it
        rec.append({"t_s": np.array([1.0005])})
    assert errors and "the session recording could not be written" in errors[0]
    db.close()


def test_a_stuck_disk_bounds_the_recording_backlog_and_says_what_is_missing(tmp_path) -> None:
    """A disk that stays stuck: the queue stops at its bound (chunks dropped, an alarm
    with the simulated time), and once the disk has caught up to half of it the
    recording goes on, saying which span is missing; the file shows the gap in t_s."""
    import collections
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from app.db import Database
    from app.recordings import COLUMNS, DATA_FILE, QueuedRecorder

    db = Database(tmp_path / "mns.db")
    errors: collections.deque[str] = collections.deque()
    chunk_rows, bound = 40, 400  # a 20 ms chunk at 2 kHz; room for 10 chunks
    writer = ThreadPoolExecutor(max_workers=1)
    try:
        disk = _GatedDisk(db, tmp_path / "rec")
        rec = QueuedRecorder(disk, writer, errors, bound)
        rec_id = rec.start("svc", 0.0)

        def chunk(k: int) -> dict:
            return {"t_s": 0.0005 * (k * chunk_rows + np.arange(1, chunk_rows + 1))}

        queued = [rec.append(chunk(k)) for k in range(30)]
        assert rec.backlog_rows <= bound
        assert sum(queued) == bound  # the one in the writer's hands counts till written
        assert rec.dropped_rows >= 30 * chunk_rows - bound - chunk_rows
        assert len(errors) == 1 and "too slow for the session recording" in errors[0]
        first_dropped = queued.index(0)
        assert f"t = {chunk(first_dropped)['t_s'][0]:.3f} s" in errors[0]
        disk.gate.set()  # the disk comes back
        writer.submit(lambda: None).result()
        assert rec.backlog_rows == 0
        assert rec.append(chunk(30)) == chunk_rows  # goes on
        assert len(errors) == 2, errors
        assert f"goes on at t = {chunk(30)['t_s'][0]:.3f} s" in errors[1]
        assert "missing" in errors[1]
        rec.stop()
    finally:
        disk.gate.set()  # a failed check must not leave the writer waiting 10 s a chunk
        writer.shutdown(wait=True)
    data = np.fromfile(tmp_path / "rec" / rec_id / DATA_FILE).reshape(-1, len(COLUMNS))
    t = data[:, 0]
    assert np.all(np.diff(t) > 0)  # in order
    assert t.shape[0] == sum(queued) + chunk_rows
    gaps = np.flatnonzero(np.diff(t) > 0.001)
    assert len(gaps) == 1 and t[gaps[0] + 1] == chunk(30)["t_s"][0]
    db.close()


class _FullDisk:
    """A file whose disk fills after ``room`` more bytes: a short write, then ENOSPC,
    until ``room`` is given again (space freed)."""

    def __init__(self, f, room: int) -> None:  # type: ignore[no-untyped-def]
        self.f, self.room = f, room

    def write(self, data) -> int:  # type: ignore[no-untyped-def]
        import errno

        if self.room <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        k = min(len(data), self.room)
        self.room -= k
        return self.f.write(data[:k])

    def __getattr__(self, name):  # type: ignore[no-untyped-def]
        return getattr(self.f, name)


def test_a_full_disk_cuts_a_chunk_back_to_whole_rows(tmp_path) -> None:
    """Storage review: a short write (the disk full mid-chunk) left part of a row, so
    every row written once space was freed was shifted: t_s read another column."""
    import numpy as np
    import pytest

    from app import recordings
    from app.db import Database

    db = Database(tmp_path / "mns.sqlite3")
    rec = recordings.Recorder(db, tmp_path / "recordings")
    rec_id = rec.start("svc", 0.0)
    path = recordings.get_path(db, rec_id)
    assert path is not None
    rec.append({"t_s": np.array([0.0005, 0.001])})
    disk = _FullDisk(rec._file, room=8 * len(COLUMNS) + 100)  # a row and a bit
    rec._file = disk  # type: ignore[assignment]
    with pytest.raises(OSError):
        rec.append({"t_s": np.array([0.0015, 0.002, 0.0025])})
    disk.room = 10**9  # space freed
    rec.append({"t_s": np.array([0.003, 0.0035]), "left.phi.reference": np.array([1.0, 2.0])})
    rec.stop()
    rows = list(csv.reader(io.StringIO(b"".join(recordings.iter_csv(path)).decode())))
    assert [float(r[0]) for r in rows[1:]] == [0.0005, 0.001, 0.003, 0.0035]
    assert [float(r[rows[0].index("left.phi.reference")]) for r in rows[1:]][2:] == [1.0, 2.0]
    db.close()


def test_sessions_a_killed_loop_left_open_are_ended_at_the_next_start(tmp_path) -> None:
    from app import recordings
    from app.db import Database

    db = Database(tmp_path / "mns.sqlite3")
    rec = recordings.Recorder(db, tmp_path / "recordings")
    rec_id = rec.start("svc", 0.0)  # and the process killed: no stop()

    def ended() -> str | None:
        return db.query("SELECT ended_utc FROM recordings WHERE id = ?", (rec_id,))[0]["ended_utc"]

    assert ended() is None
    again = recordings.Recorder(db, tmp_path / "recordings")
    assert again.close_stale() == 1
    assert ended()
    db.close()


def test_the_csv_keeps_t_s_to_the_microsecond_after_weeks() -> None:
    from app import recordings

    t = 3.0e6 + 0.0005  # five weeks of uptime, one servo tick past
    assert float(recordings._CSV_FMT[0] % t) == t
    assert float(recordings._CSV_FMT[0] % (t + 0.0005)) != float(recordings._CSV_FMT[0] % t)


def test_a_recording_pauses_at_the_disk_reserve_and_goes_on_with_room(
    tmp_path, monkeypatch
) -> None:
    """Storage review: at about 2 GB an hour a recording would fill the disk, and then
    no command could be audited, so none accepted.  It pauses at the reserve (alarm in
    words), goes on once there is 10 % more than the reserve, and says what is missing."""
    import numpy as np

    from app import recordings
    from app.db import Database

    monkeypatch.setattr(recordings, "FREE_SPACE_PERIOD_S", 0.0)
    free = iter([10_000, 500, 1050, 2000, 2000])
    db = Database(tmp_path / "mns.sqlite3")
    rec = recordings.Recorder(db, tmp_path / "recordings", reserve_bytes=1000)
    monkeypatch.setattr(rec, "free_bytes", lambda: next(free))
    rec_id = rec.start("svc", 0.0)
    for k in range(4):  # free space 10 000, 500 (pause), 1050 (still), 2000 (goes on)
        assert rec.append({"t_s": np.array([k + 0.25, k + 0.5])}) == (2 if k in (0, 3) else 0)
    assert rec.withheld_rows == 4
    words = list(rec.errors)
    assert len(words) == 2
    assert "less than 1000 bytes free" in words[0] and "pauses at t = 1.250 s" in words[0]
    assert "goes on at t = 3.250 s" in words[1] and "from t = 1.250 s (2.000 s, 4 rows)" in words[1]
    path = recordings.get_path(db, rec_id)
    assert path is not None
    t = recordings.read_recording(path).t_s
    assert list(t) == [0.25, 0.5, 3.25, 3.5]
    rec.stop()
    db.close()


def test_a_recording_that_ends_paused_says_what_is_missing(tmp_path, monkeypatch) -> None:
    import numpy as np

    from app import recordings
    from app.db import Database

    monkeypatch.setattr(recordings, "FREE_SPACE_PERIOD_S", 0.0)
    db = Database(tmp_path / "mns.sqlite3")
    rec = recordings.Recorder(db, tmp_path / "recordings", reserve_bytes=1000)
    monkeypatch.setattr(rec, "free_bytes", lambda: 10)
    rec.start("svc", 0.0)
    assert rec.append({"t_s": np.array([0.5, 1.0, 1.5])}) == 0
    rec.stop()
    assert "ended with its signals from t = 0.500 s missing (3 rows)" in rec.errors[-1]
    db.close()


def test_the_free_space_is_looked_at_once_a_period(tmp_path) -> None:
    """statvfs once a second at most, not for every 20 ms chunk; the answer stands between
    looks (here: the pause lasts until the next look)."""
    import numpy as np

    from app import recordings
    from app.db import Database

    db = Database(tmp_path / "mns.sqlite3")
    rec = recordings.Recorder(db, tmp_path / "recordings", reserve_bytes=2 * 2**30)
    looks = []
    rec.free_bytes = lambda: looks.append(1) or 2**30  # type: ignore[method-assign]
    rec.start("svc", 0.0)
    for k in range(50):
        assert rec.append({"t_s": np.array([0.02 * k])}) == 0
    assert len(looks) == 1 and rec.withheld_rows == 50
    assert "less than 2 GiB free" in rec.errors[0]
    rec.stop()
    db.close()


def test_a_recording_cut_back_while_served_is_served_to_its_new_end(tmp_path) -> None:
    """Review: the CSV was served from a memory map of the rows counted when the request
    came; a short write cut back meanwhile (a full disk) left mapped pages past the
    file's end, and reading one is SIGBUS: the whole server gone.  Read, not mapped: the
    rows that stand are served."""
    import numpy as np

    from app import recordings as R

    d = tmp_path / "rec"
    d.mkdir()
    width = len(R.COLUMNS)
    rows = np.arange(50000 * width, dtype=np.float64).reshape(50000, width)
    rows[:, 0] = np.arange(50000) * 5e-4
    (d / R.DATA_FILE).write_bytes(rows.tobytes())
    blocks = R.iter_csv(d, block_rows=20000)
    header = next(blocks).decode()
    first = next(blocks).decode().splitlines()
    with open(d / R.DATA_FILE, "r+b") as f:  # cut back to 30000 rows meanwhile
        f.truncate(30000 * width * 8)
    rest = [b.decode() for b in blocks]
    lines = first + [ln for b in rest for ln in b.splitlines()]
    assert header.startswith("t_s,") and len(lines) == 30000
    assert float(lines[-1].split(",")[0]) == pytest.approx(rows[29999, 0], rel=1e-12)
    assert R.read_recording(d) is not None and R._duration(d, R._rows(d)) == rows[29999, 0]


def test_the_twins_chunk_fills_every_column_of_the_recording(suite_cfg) -> None:
    """The recording takes the twin's chunk by column name (CONTRACT.md's columns), and a
    name it does not find is written as NaN without an error: the real twin's chunk
    names every column, no more, each a finite full-rate signal."""
    import numpy as np

    from app.recordings import COLUMNS
    from twin.live import LiveTwin

    twin = LiveTwin(suite_cfg)
    twin.advance(100)
    chunk = twin.recording_chunk()
    assert set(chunk) == set(COLUMNS)
    assert all(np.asarray(chunk[c]).shape == (100,) for c in COLUMNS)
    assert all(np.isfinite(np.asarray(chunk[c])).all() for c in COLUMNS)
    np.testing.assert_allclose(np.diff(chunk["t_s"]), suite_cfg.servo.period_s)


def test_an_ended_recording_is_deleted_by_an_admin_and_its_room_given_back(api: Api) -> None:
    rec = _one_session(api)
    folder = api.app.state.settings.recordings_dir / rec["id"]
    size = sum(f.stat().st_size for f in folder.iterdir())
    assert api.delete("svc", f"/recordings/{rec['id']}").status_code == 403
    assert folder.is_dir()
    r = api.delete("adm", f"/recordings/{rec['id']}")
    assert r.status_code == 200, r.text
    assert r.json() == {"id": rec["id"], "rows": rec["rows"], "bytes": size, "files_removed": True}
    assert not folder.exists()
    assert list(folder.parent.iterdir()) == []  # no trash left behind
    assert rec["id"] not in [x["id"] for x in api.get("svc", "/recordings").json()["items"]]
    assert api.get("svc", f"/recordings/{rec['id']}.csv").status_code == 404
    row = api.audit(action=f"/recordings/{rec['id']}")[0]
    assert row["user"] == "adm" and row["status"] == 200 and "recording deleted" in row["result"]
    again = api.delete("adm", f"/recordings/{rec['id']}")
    assert again.status_code == 404 and again.json()["detail"]["code"] == "not_found"
    assert api.delete("adm", "/recordings/..%2F..%2Fmns.db").status_code in (404, 422)


def test_a_recording_still_being_written_is_not_deleted(api: Api) -> None:
    api.post("cli", "/control/acquire", {})
    s = api.wait(lambda s: s["recording"] is not None, heartbeat="cli")
    folder = api.app.state.settings.recordings_dir / s["recording"]
    r = api.delete("adm", f"/recordings/{s['recording']}")
    assert r.status_code == 409 and r.json()["detail"]["code"] == "conflict", r.text
    assert "still being written" in r.json()["detail"]["message"]
    assert folder.is_dir()
    assert s["recording"] in [x["id"] for x in api.get("svc", "/recordings").json()["items"]]
    api.post("cli", "/control/release")


def test_a_deletion_that_cannot_drop_its_row_puts_the_files_back(tmp_path) -> None:
    from app import recordings
    from app.db import Database

    db = Database(tmp_path / "mns.sqlite3")
    root = tmp_path / "recordings"
    rec = recordings.Recorder(db, root)
    rec_id = rec.start("svc", 0.0)
    rec.append({"t_s": [0.0, 0.0005]})
    rec.stop()
    real = db.execute

    def failing(sql, params=()):  # type: ignore[no-untyped-def]
        if sql.startswith("DELETE FROM recordings"):
            raise __import__("sqlite3").OperationalError("disk I/O error")
        return real(sql, params)

    db.execute = failing  # type: ignore[method-assign]
    with pytest.raises(Exception, match="disk I/O"):
        recordings.delete_recording(db, root, rec_id)
    db.execute = real  # type: ignore[method-assign]
    assert (root / rec_id / recordings.DATA_FILE).stat().st_size == 2 * 8 * len(COLUMNS)
    assert recordings.get_path(db, rec_id) == root / rec_id
    # a row naming a folder outside the recordings: the row goes, that folder stays
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    db.execute("UPDATE recordings SET path = ? WHERE id = ?", (str(elsewhere), rec_id))
    out = recordings.delete_recording(db, root, rec_id)
    assert out is not None and out["files_removed"] is False
    assert elsewhere.is_dir() and recordings.get_path(db, rec_id) is None
    db.close()


def test_a_deletion_sweeps_only_old_leftovers(tmp_path, monkeypatch) -> None:
    """A crash's leftover trash is swept by a later deletion once it is old; a fresh one
    may be another deletion's on its way (which may still put it back)."""
    from app import recordings
    from app.db import Database

    db = Database(tmp_path / "mns.sqlite3")
    root = tmp_path / "recordings"
    rec = recordings.Recorder(db, root)
    ids = []
    for _ in range(2):
        ids.append(rec.start("svc", 0.0, rec.new_id() + str(len(ids))))
        rec.stop()
    left = root / f".other{recordings.TRASH_SUFFIX}"
    left.mkdir()
    recordings.delete_recording(db, root, ids[0])
    assert left.is_dir()  # fresh: left alone
    monkeypatch.setattr(recordings, "TRASH_MIN_AGE_S", -1.0)
    recordings.delete_recording(db, root, ids[1])
    assert not left.exists()
    assert sorted(p.name for p in root.iterdir()) == []
    db.close()


def _rows_dir(tmp_path, n: int):
    import numpy as np

    from app import recordings as R

    d = tmp_path / "rec"
    d.mkdir()
    rows = np.random.default_rng(1).normal(size=(n, len(R.COLUMNS)))
    rows[:, 0] = np.arange(n) * 5e-4
    (d / R.DATA_FILE).write_bytes(rows.tobytes())
    return d


def test_the_csv_is_formatted_by_a_child_that_ends_with_its_download(tmp_path) -> None:
    """The server streams app.csv_export's output (its own GIL stays free for a STOP):
    the same bytes as the in-process formatter, decimation included; a download that
    ends early (the client gone) ends its child, which would otherwise wait on a full
    pipe for ever."""
    import asyncio
    import sys

    from app import recordings as R
    from app.routes.recordings import ROOT, _stream

    d = _rows_dir(tmp_path, 30000)

    async def export(decimate: int, chunks: int | None):
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "app.csv_export", str(d), str(decimate),
            stdout=asyncio.subprocess.PIPE, cwd=ROOT,
        )  # fmt: skip
        body = _stream(proc, "test")
        got = []
        async for chunk in body:
            got.append(chunk)
            if chunks is not None and len(got) >= chunks:
                break
        await body.aclose()
        rc = await asyncio.wait_for(proc.wait(), 10)
        return b"".join(got), rc

    for decimate in (1, 7):
        out, rc = asyncio.run(export(decimate, None))
        assert rc == 0 and out == b"".join(R.iter_csv(d, decimate))
    out, rc = asyncio.run(export(1, 1))  # one 64 KiB chunk of about 9 MB, then gone
    assert rc != 0 and 0 < len(out) <= 1 << 16  # killed, not left waiting


def test_at_most_two_downloads_run_at_once(api: Api) -> None:
    from app.routes.recordings import CSV_DOWNLOADS_MAX

    class Child:  # what the route looks at of a download's child: whether it has ended
        returncode: int | None = None

    rec = _one_session(api)
    running = [Child() for _ in range(CSV_DOWNLOADS_MAX)]
    api.app.state.csv_children = set(running)  # two downloads under way
    r = api.get("svc", f"/recordings/{rec['id']}.csv")
    assert r.status_code == 429 and r.json()["detail"]["code"] == "busy", r.text
    assert "2 recordings are being downloaded" in r.json()["detail"]["message"]
    running[0].returncode = 0  # one has ended
    assert api.get("svc", f"/recordings/{rec['id']}.csv").status_code == 200
