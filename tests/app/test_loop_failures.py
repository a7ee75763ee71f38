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
    assert read_pose(data / "last_pose.json") is None
    if value != "NaN":
        return
    # a console started on it comes up (at home), and can stop and move
    with running_app(make_settings(data)) as api:
        s = api.state()
        assert all(math.isfinite(v["position"]) for js in s["joints"].values() for v in js.values())
        assert api.post("svc", "/control/acquire", {}).status_code == 200
        assert api.post("svc", "/jog", JOG).status_code == 200
        assert api.post("svc", "/stop").status_code == 200
