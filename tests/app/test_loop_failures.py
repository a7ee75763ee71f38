"""The live loop's own failures: a twin that raises while stepping, and a pose on disk
that is not finite (an encoder fault reads NaN).  Neither may leave the console unable
to stop, nor a fault that a reset would clear.
"""

from __future__ import annotations

import json
import math
import time

import pytest
from conftest import ORIGIN, make_settings, password, running_app

from app.worker import read_pose, write_pose

JOG = {"manipulator": "left", "joint": "phi", "velocity": 0.05}


def test_a_twin_that_raises_latches_a_fault_and_the_console_goes_on(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MNS_TEST_TWIN_FAILS_AT_S", "3.0")
    settings = make_settings(tmp_path / "data", twin="fake_twin:FailingTwin")
    with running_app(settings) as api:
        s = api.wait(lambda s: s["mode"] == "fault", timeout_s=30.0)
        assert s["stop_latched"], s
        assert "fault: the twin failed: injected: the step raised" in s["alarms"]
        rows = api.audit(action="fault")
        assert rows and rows[0]["user"] == "supervisor", rows
        assert "the twin failed: injected: the step raised" in rows[0]["result"]
        assert api.post("svc", "/control/acquire", {}).status_code == 200
        r = api.post("svc", "/jog", JOG)
        assert r.status_code == 423, r.text
        r = api.post("svc", "/reset")
        assert r.status_code == 423 and "restart the console" in r.text, r.text
        assert api.post("obs", "/stop").status_code == 200  # STOP is always taken
        assert api.state()["mode"] == "fault"


def test_telemetry_goes_on_after_the_twin_failed(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MNS_TEST_TWIN_FAILS_AT_S", "1.0")
    settings = make_settings(tmp_path / "data", twin="fake_twin:FailingTwin")
    with running_app(settings) as api:
        api.wait(lambda s: s["mode"] == "fault", timeout_s=30.0)
        r = api.c.post("/api/v1/auth/login", json={"username": "obs", "password": password("obs")})
        assert r.status_code == 200
        with api.c.websocket_connect("/api/v1/telemetry", headers={"Origin": ORIGIN}) as ws:
            t0 = time.monotonic()
            n = 0
            while time.monotonic() - t0 < 1.0:
                n += ws.receive_json()["mode"] == "fault"
        # its simulated time stands; the state goes on in wall time (50 Hz; 30 at least)
        assert n >= 30, f"{n} states in 1 s after the twin failed"


def test_a_failed_encoder_faults_and_the_state_still_reaches_every_page(
    tmp_path, monkeypatch
) -> None:
    """Review: a joint reading NaN (a failed encoder) faulted the loop, but the state it
    published kept the NaN, which JSON cannot carry: GET /state answered 500 and every
    telemetry frame was unparsable (a bare NaN), so the pages lost the machine just when
    it faulted.  A value that is not finite goes out as null."""
    monkeypatch.setenv("MNS_TEST_TWIN_NAN_AT_S", "1.0")
    settings = make_settings(tmp_path / "data", twin="fake_twin:NanEncoderTwin")
    with running_app(settings) as api:
        s = api.wait(lambda s: s["mode"] == "fault", timeout_s=30.0)  # each /state a 200
        assert s["joints"]["right"]["phi"]["position"] is None, s["joints"]["right"]
        assert s["joints"]["right"]["phi"]["following_error"] is None
        assert isinstance(s["joints"]["left"]["phi"]["position"], float)
        assert s["field_T"] == [None, None, None], s["field_T"]
        assert s["stop_latched"] and any("right.phi" in a for a in s["alarms"]), s["alarms"]
        r = api.c.post("/api/v1/auth/login", json={"username": "obs", "password": password("obs")})
        assert r.status_code == 200

        def strict(text: str) -> dict:
            def refuse(word: str) -> None:
                raise AssertionError(f"{word} in a telemetry frame")

            return json.loads(text, parse_constant=refuse)

        with api.c.websocket_connect("/api/v1/telemetry", headers={"Origin": ORIGIN}) as ws:
            frames = [strict(ws.receive_text()) for _ in range(5)]
        assert all(f["joints"]["right"]["phi"]["position"] is None for f in frames)
        assert api.post("obs", "/stop").status_code == 200


def test_a_pose_that_is_not_finite_is_never_written(tmp_path) -> None:
    path = tmp_path / "last_pose.json"
    good = {m: {j: 0.1 for j in ("zeta", "theta", "phi")} for m in ("left", "right")}
    write_pose(path, good, 1.0)
    bad = json.loads(json.dumps(good))
    bad["right"]["phi"] = math.nan
    with pytest.raises(ValueError, match="not a finite pose"):
        write_pose(path, bad, 2.0)
    kept = read_pose(path)
    assert kept is not None and kept["time_s"] == 1.0 and kept["joints"] == good


@pytest.mark.parametrize("value", ["NaN", "Infinity", '"0.1"', "null", "true"])
def test_a_pose_on_disk_that_is_not_finite_is_not_started_from(tmp_path, value) -> None:
    data = tmp_path / "data"
    data.mkdir()
    left = '{"zeta": 0.01, "theta": 0.0, "phi": ' + value + "}"
    doc = '{"joints": {"left": ' + left + ', "right": {"zeta": 0.0, "theta": 0.0, "phi": 0.0}}'
    doc += ', "time_s": 5.0}'
    (data / "last_pose.json").write_text(doc)
    pose = read_pose(data / "last_pose.json")
    assert pose is not None and pose["joints"] is None and "not a finite pose" in pose["latched"]
    if value != "NaN":
        return
    # a console started on it comes up at home, latched (worker review: unlatched, as if
    # nothing were amiss), says why, and after a reset can move and stop
    with running_app(make_settings(data)) as api:
        s = api.state()
        assert all(math.isfinite(v["position"]) for js in s["joints"].values() for v in js.values())
        assert s["stop_latched"] and "recorded pose could not be used" in s["latch_reason"], s
        assert any("started at home" in a for a in s["alarms"]), s["alarms"]
        assert api.post("svc", "/control/acquire", {}).status_code == 200
        assert api.post("svc", "/jog", JOG).status_code == 423  # latched
        assert api.post("svc", "/reset").status_code == 200
        assert api.post("svc", "/jog", JOG).status_code == 200
        assert api.post("svc", "/stop").status_code == 200


def test_a_pose_file_that_cannot_be_read_starts_latched_at_home(tmp_path) -> None:
    """Not JSON (a torn or corrupt file): the same, the file's "running" being lost."""
    data = tmp_path / "data"
    data.mkdir()
    (data / "last_pose.json").write_text('{"joints": {"left": {"zeta": 0.0')
    pose = read_pose(data / "last_pose.json")
    assert pose is not None and pose["joints"] is None and "cannot be read" in pose["latched"]
    assert read_pose(data / "nothing.json") is None  # no file: a first start, unlatched
    with running_app(make_settings(data)) as api:
        s = api.state()
        assert s["stop_latched"] and "cannot be read" in s["latch_reason"], s["latch_reason"]


def test_a_command_the_loop_had_when_it_went_silent_is_not_audited_as_refused(
    api, monkeypatch
) -> None:
    """Storage review: a 503 after the live loop had the command (it died, or did not
    answer in time) overwrote the write-ahead row with "refused", though the machine may
    have moved.  The answer and the row say the outcome is not known."""
    from app.worker import WorkerUnavailable

    assert api.post("cli", "/control/acquire", {}).status_code == 200
    worker = api.app.state.worker

    async def silent(kind, payload, timeout_s=30.0, heard_s=None):  # type: ignore[no-untyped-def]
        raise WorkerUnavailable(f"the live loop did not answer {kind} in 30 s", sent=True)

    monkeypatch.setattr(worker, "call", silent)
    r = api.post("cli", "/field/target", {"direction": [0.0, 1.0, 0.0]})
    assert r.status_code == 503, r.text
    d = r.json()["detail"]
    assert d["code"] == "unavailable" and d["outcome_unknown"] is True
    assert "not known" in d["message"]
    row = api.audit(action="/field/target", who="cli")[0]
    assert row["status"] == 503 and row["result"].startswith("outcome unknown"), row

    async def gone(kind, payload, timeout_s=30.0, heard_s=None):  # type: ignore[no-untyped-def]
        raise WorkerUnavailable("the live loop is restarting")  # never sent: refused

    monkeypatch.setattr(worker, "call", gone)
    r = api.post("cli", "/field/target", {"direction": [0.0, 1.0, 0.0]})
    assert r.status_code == 503 and "outcome_unknown" not in r.json()["detail"]
    assert api.audit(action="/field/target", who="cli")[0]["result"].startswith("refused")


def test_the_reader_of_the_live_loop_survives_a_cancelled_request_and_a_failing_hook() -> None:
    """Safety review: an ack for a command whose request had just timed out or been
    cancelled raised InvalidStateError in the reader thread (the check and the set raced
    the cancel), and so would any error in the state hook: the reader died, no state or
    ack arrived again, and no new worker was started (only the reader restarts one)."""
    import concurrent.futures

    from app.worker import WorkerClient, WorkerConfig

    seen: list[dict] = []

    def hook(state: dict) -> None:
        seen.append(state)
        if state.get("bad"):
            raise RuntimeError("the hub failed")

    client = WorkerClient(WorkerConfig("c", "t", "d", "r", "p"), on_state=hook)
    cancelled: concurrent.futures.Future = concurrent.futures.Future()
    later: concurrent.futures.Future = concurrent.futures.Future()
    client._pending = {1: cancelled, 2: later}
    # cancelled after the reader's check, before its set: the race, made certain
    cancelled.done = lambda: False  # type: ignore[method-assign]
    cancelled.cancel()
    messages = [
        ("ack", 1, True, {"n": 1}),
        ("state", {"bad": True}),
        ("state", {"mode": "ready"}),
        ("ack", 2, True, {"n": 2}),
    ]

    class Conn:
        def recv(self):
            if messages:
                return messages.pop(0)
            client._closing = True
            raise EOFError

    client._conn = Conn()  # type: ignore[assignment]
    client._read_loop()  # returns only once closing: it read every message
    assert client.state == {"mode": "ready"} and len(seen) == 2
    assert later.result(timeout=0) == (True, {"n": 2})


def test_a_pose_that_cannot_be_saved_raises_an_alarm(tmp_path) -> None:
    """Worker review 2026-12-21: a failed pose write (EIO, a read-only or full disk) was
    only logged, and a later restart came up at a pose that might be hours old.  Here
    the pose's path is a directory: the start cannot read it (latched at home) and every
    save fails, which the alarms now say."""
    data = tmp_path / "data"
    (data / "last_pose.json").mkdir(parents=True)
    with running_app(make_settings(data)) as api:
        s = api.wait(lambda s: any("pose cannot be saved" in a for a in s["alarms"]))
        assert s["stop_latched"], s
        said = [a for a in s["alarms"] if "pose cannot be saved" in a]
        assert len(said) == 1 and "a restart now would start at the pose saved last" in said[0]


def test_health_is_degraded_while_the_live_loop_is_silent(api) -> None:
    """Worker review 2026-12-21: /health said "ok" for as long as the worker process was
    alive, hung included (the watchdog ends a silent one after worker_hang_timeout_s, 20 s
    in these tests).  The worker stopped (SIGSTOP) for 1.5 s: degraded, then ok again."""
    import os
    import signal

    h = api.c.get("/api/v1/health").json()
    assert h["status"] == "ok" and h["live_loop"] and h["live_loop_silent_s"] < 1.0, h
    pid = api.app.state.worker.pid
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(1.5)
        h = api.c.get("/api/v1/health").json()
    finally:
        os.kill(pid, signal.SIGCONT)
    assert h["status"] == "degraded" and h["live_loop"] and h["live_loop_silent_s"] > 1.0, h
    api.wait(lambda s: api.c.get("/api/v1/health").json()["status"] == "ok")
