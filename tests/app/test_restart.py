"""A restarted live loop comes up stopped at the last recorded pose, never resuming.

Two ways to die: the worker alone killed with SIGKILL mid-move (the web process starts
a new one), and the whole server stopped and started again on the same data dir.
"""

from __future__ import annotations

import json
import os
import signal
import time

import pytest
from conftest import Api, make_settings, running_app

MOVE = {"direction": [-1.0, 0.2, 0.3]}


def _start_move(api: Api) -> None:
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    assert api.post("cli", "/field/target", MOVE).status_code == 200
    api.wait(lambda s: s["mode"] == "moving", heartbeat="cli")
    time.sleep(0.3)  # mid-move, a pose or two persisted (every 0.1 s here)


def _also(hook, more):  # type: ignore[no-untyped-def]
    """The worker's state hook, and ``more`` after it."""

    def both(s):  # type: ignore[no-untyped-def]
        if hook is not None:
            hook(s)
        more(s)

    return both


def _signal_mid_move(api: Api, sig: int):  # type: ignore[no-untyped-def]
    """Start a move, send the live loop's process ``sig``, and return the web side's
    worker client once a new live loop is up."""
    _start_move(api)
    worker = api.app.state.worker
    pid = worker.pid
    os.kill(pid, sig)
    t_end = time.monotonic() + 60
    while worker.pid == pid or not worker.alive:
        assert time.monotonic() < t_end, "no new worker"
        time.sleep(0.05)
    return worker


def test_worker_killed_mid_move_restarts_stopped_at_the_last_pose(api: Api, tmp_path) -> None:
    seen: list[dict] = []
    api.app.state.worker.on_state = _also(api.app.state.worker.on_state, seen.append)
    _signal_mid_move(api, signal.SIGKILL)
    # while it restarted the state said what the next loop comes up with (review: the
    # old lease holder and "not latched" beside mode fault)
    between = [s for s in seen if not s.get("live_loop", {}).get("alive", True)]
    assert between, "no state of the restart"
    assert all(s["lease"] is None and s["stop_latched"] for s in between), between[0]
    pose = json.loads((tmp_path / "data" / "last_pose.json").read_text())["joints"]
    s = api.wait(lambda s: any("restarted at the last recorded pose" in a for a in s["alarms"]))
    # a crash is a fault: latched until the lease holder resets, never a resumed motion
    assert s["mode"] == "fault" and s["stop_latched"], s["alarms"]
    assert any("the live loop crashed (exit -9)" in a for a in s["alarms"])
    assert s["lease"] is None and s["target"] is None
    for m in ("left", "right"):
        for j in ("zeta", "theta", "phi"):
            js = s["joints"][m][j]
            assert js["velocity"] == 0.0
            assert abs(js["position"] - pose[m][j]) < 1e-12
    assert abs(pose["left"]["zeta"]) > 1e-3  # it had moved: not home
    time.sleep(0.5)
    assert api.state()["joints"] == s["joints"]  # and it stays there
    row = api.audit(action="worker_restart")[0]
    assert row["user"] == "supervisor" and "crashed (exit -9)" in row["result"]
    assert api.post("cli", "/field/target", MOVE).status_code == 409  # the lease is gone
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    assert api.post("cli", "/field/target", MOVE).status_code == 423  # latched
    assert api.post("cli", "/reset").status_code == 200
    assert api.state()["mode"] == "ready"


def test_a_sigterm_to_the_live_loop_is_a_shutdown_not_a_kill(api: Api, tmp_path) -> None:
    """Worker review 2026-12-21: systemctl stop signals the whole process group; the
    worker ignored only SIGINT, so a SIGTERM killed the loop mid-move before the web
    process could send its shutdown.  Now the worker takes it as a shutdown: the motion
    brought to a controlled stop, latched, its pose saved by itself (exit 0); the web
    process, not closing (it waits a few seconds for its own close, which a systemctl
    stop brings), starts a new one at that pose: a clean restart, latched because it
    moved, not a crash (review: its restart was a crash's, so a systemctl stop of a
    machine at rest left a crash latch for the next start)."""
    worker = _signal_mid_move(api, signal.SIGTERM)
    assert worker.crashes[-1]["exit"] == 0  # it ended by itself, not killed by the signal
    saved = json.loads((tmp_path / "data" / "last_pose.json").read_text())
    assert "shut down while the machine moved" in (saved["latched"] or ""), saved
    s = api.wait(lambda s: s["stop_latched"])
    assert "shut down while the machine moved" in s["latch_reason"], s["latch_reason"]
    assert not any("crashed" in a for a in s["alarms"]), s["alarms"]
    for m in ("left", "right"):
        for j in ("zeta", "theta", "phi"):
            assert s["joints"][m][j]["velocity"] == 0.0
            assert abs(s["joints"][m][j]["position"] - saved["joints"][m][j]) < 1e-12


def test_a_stop_while_the_live_loop_restarts_is_taken_and_handed_to_the_next(api: Api) -> None:
    """Worker review 2026-12-21: while a crashed live loop restarted (seconds), POST /stop
    answered 503 and the page's three tries were spent in milliseconds ("STOP NOT
    CONFIRMED").  A STOP is taken now: none runs and the next comes up latched; the
    answer says ``carried_over``, the audit row says so, and the STOP is handed to the
    next loop the moment it is up."""
    _start_move(api)
    worker = api.app.state.worker
    pid = worker.pid
    os.kill(pid, signal.SIGKILL)
    answers = []
    t_end = time.monotonic() + 60
    while worker.pid == pid or not worker.alive:
        assert time.monotonic() < t_end, "no new worker"
        r = api.post("obs", "/stop")
        answers.append((r.status_code, r.json()))
        time.sleep(0.02)
    assert all(code == 200 for code, _ in answers), answers[:3]
    carried = [a for _, a in answers if a.get("carried_over")]
    assert carried, answers[-3:]  # the restart takes a second or more: some came then
    assert all(a["latched"] and a["mode"] == "fault" for a in carried)
    # handed over: the new loop itself took the STOP (its own alarms say so)
    api.wait(lambda s: s["stop_latched"] and "STOP by obs" in s["alarms"])
    assert worker._carried == []
    rows = api.audit(action="/stop", who="obs")
    assert any("while the live loop was restarting" in r["result"] for r in rows), rows[:3]
    # the new loop took them: no motion, latched; a STOP now is an ordinary one
    r = api.post("obs", "/stop")
    assert r.status_code == 200 and not r.json()["carried_over"], r.text


def test_server_restart_comes_up_stopped_where_it_was_and_latched_if_it_was(tmp_path) -> None:
    settings = make_settings(tmp_path / "data")
    with running_app(settings) as api:
        _start_move(api)
        api.post("cli", "/stop")
        s = api.wait(lambda s: s["mode"] == "stopped", heartbeat="cli")
        before = s["joints"]
    with running_app(settings) as api:
        s = api.state()
        # a restart is not a reset: the STOP nobody reset is latched still, in words
        assert s["mode"] == "stopped" and s["stop_latched"] and s["lease"] is None
        assert "before the restart" in s["latch_reason"], s["latch_reason"]
        assert any("latched before the restart" in a for a in s["alarms"]), s["alarms"]
        for m in before:
            for j in before[m]:
                assert abs(s["joints"][m][j]["position"] - before[m][j]["position"]) < 1e-12
        reason = s["latch_reason"]
    with running_app(settings) as api:  # a second restart: the same words, once
        s = api.state()
        assert s["stop_latched"] and s["latch_reason"] == reason, (s["latch_reason"], reason)
        assert api.post("cli", "/control/acquire", {}).status_code == 200
        assert api.post("cli", "/field/target", MOVE).status_code == 423
        assert api.post("cli", "/reset").status_code == 200
        assert api.wait(lambda s: not s["stop_latched"], heartbeat="cli")["mode"] == "ready"
    with running_app(settings) as api:  # reset before the restart: not latched after it
        s = api.state()
        assert not s["stop_latched"] and s["mode"] in ("stopped", "ready"), s


def test_a_shutdown_while_moving_stops_first_and_the_next_start_is_latched(tmp_path) -> None:
    """Safety review: a shutdown mid-move ended the loop where it was, and the next start
    came up unlatched at a pose taken mid-move.  The loop now stops the machine to
    standstill before it ends (a controlled stop, audited) and the next start is
    latched until the lease holder resets."""
    from app.worker import read_pose

    settings = make_settings(tmp_path / "data")
    with running_app(settings) as api:
        _start_move(api)
    pose = read_pose(settings.pose_path)
    assert pose is not None and "shut down while the machine moved" in (pose["latched"] or "")
    with running_app(settings) as api:
        s = api.state()
        assert s["stop_latched"] and "shut down while the machine moved" in s["latch_reason"], s
        assert s["mode"] == "stopped" and s["lease"] is None, s
        assert all(abs(js["velocity"]) < 1e-9 for m in s["joints"].values() for js in m.values())
        rows = api.audit(action="stop")
        assert any("stopped before the live loop ended" in r["result"] for r in rows), rows[:3]
        assert api.post("cli", "/control/acquire", {}).status_code == 200
        assert api.post("cli", "/field/target", MOVE).status_code == 423
        assert api.post("cli", "/reset").status_code == 200


def test_a_start_after_an_end_that_was_no_shutdown_is_latched(tmp_path) -> None:
    """Safety review: a server that crashed or was killed (or lost power) left a pose the
    next start took as a clean restart, unlatched.  The live loop's pose says "running"
    until a shutdown; a start on it is latched, in words, and a reset clears it."""
    from app.worker import UNCLEAN_END, read_pose

    settings = make_settings(tmp_path / "data")
    with running_app(settings) as api:
        deadline = time.monotonic() + 10.0
        while (running := read_pose(settings.pose_path)) is None and time.monotonic() < deadline:
            time.sleep(0.05)  # the first pose persisted
        assert running is not None and running["latched"] == UNCLEAN_END  # while it runs
        pose = json.loads(settings.pose_path.read_text())
    assert read_pose(settings.pose_path)["latched"] is None  # a shutdown: clean
    settings.pose_path.write_text(json.dumps(pose))  # as a kill -9 leaves it
    with running_app(settings) as api:
        s = api.state()
        assert s["stop_latched"] and UNCLEAN_END in s["latch_reason"], s["latch_reason"]
        assert api.post("cli", "/control/acquire", {}).status_code == 200
        assert api.post("cli", "/field/target", MOVE).status_code == 423
        assert api.post("cli", "/reset").status_code == 200
    with running_app(settings) as api:
        assert not api.state()["stop_latched"]


def test_a_worker_that_cannot_start_fails_the_start_and_closes_the_database(tmp_path) -> None:
    """A live loop that dies at start fails the console's start with the reason, and the
    database it had opened is closed (its writer thread ended, nothing left half-open)."""
    import sqlite3

    from fastapi.testclient import TestClient

    from app.main import create_app

    app = create_app(make_settings(tmp_path / "data", twin="twin.no_such_module:Twin"))
    with pytest.raises(RuntimeError, match="the live-loop worker died at start"):
        with TestClient(app):
            pass
    db = app.state.db
    assert db is not None
    with pytest.raises(sqlite3.ProgrammingError):
        db._conn.execute("SELECT 1")  # closed
    assert db.writes._shutdown
