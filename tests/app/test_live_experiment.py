"""Experiments on the live machine (issue #5: ``"target": "live"``): the lease holder runs
``mns experiment``'s step or sine on the live loop under the safety supervisor, and polls
the job for the CONTRACT JSON.  On the real twin."""

from __future__ import annotations

import math
import threading
import time

import pytest
from conftest import REAL, make_settings, running_app

DEG = math.pi / 180


class Heartbeats:
    def __init__(self, api, user: str) -> None:
        self.api, self.user = api, user
        self.run = True
        self.t = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        while self.run:
            self.api.post(self.user, "/control/heartbeat", json={})
            time.sleep(0.1)

    def __enter__(self):
        self.t.start()
        return self

    def __exit__(self, *exc) -> None:
        self.run = False
        self.t.join(2)


def _job(api, user: str, job_id: str, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        j = api.get(user, f"/jobs/{job_id}").json()
        if j["status"] in ("done", "failed"):
            return j
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not finish in {timeout_s} s")


@pytest.fixture(scope="module")
def live_api(tmp_path_factory):
    settings = make_settings(tmp_path_factory.mktemp("live") / "data", twin=REAL)
    with running_app(settings) as a:
        yield a


def live_step(api, joint: str) -> dict:
    """A 3 deg live step of ``joint`` by the service user, the lease taken and held: its
    finished job."""
    assert api.post("svc", "/control/acquire", json={}).status_code == 200
    with Heartbeats(api, "svc"):
        api.post("svc", "/reset", json={})
        body = {"kind": "step", "joint": joint, "amplitude_deg": 3.0, "target": "live"}
        r = api.post("svc", "/experiments", json=body)
        assert r.status_code == 202, r.text
        j = _job(api, "svc", r.json()["id"], 30)
    assert j["status"] == "done", j
    return j


def test_live_step_meets_the_spec(live_api):
    api = live_api
    j = live_step(api, "phi")
    res = j["result"]
    assert res["kind"] == "step" and res["config"] == "live" and res["unit"] == "rad"
    m = res["metrics"]
    # paper Sec. IV requirements (i)-(iii)
    assert m["rise_time_s"] <= 0.100 and m["settling_time_s"] <= 0.300
    assert m["steady_state_error"] <= 0.75 * DEG
    assert len(res["samples"]["t_s"]) == len(res["samples"]["position_load"]) > 1000
    api.post("svc", "/control/release", json={})


def test_live_experiment_needs_the_lease_and_stop_interrupts_it(live_api):
    api = live_api
    body = {"kind": "sine", "joint": "theta", "amplitude_deg": 30.0, "frequency_hz": 0.5,
            "target": "live"}  # fmt: skip
    r = api.post("svc", "/experiments", json=body)
    assert r.status_code == 409, r.text  # no lease
    assert api.post("svc", "/control/acquire", json={}).status_code == 200
    with Heartbeats(api, "svc"):
        r = api.post("svc", "/experiments", json=body)
        assert r.status_code == 202, r.text
        time.sleep(1.0)
        assert api.post("obs", "/stop", json={}).status_code == 200
        j = _job(api, "svc", r.json()["id"], 30)
        assert j["status"] == "failed" and "STOP" in j["error"], j
        r = api.post("svc", "/experiments", json=body)
        assert r.status_code == 423, r.text  # latched
        api.wait(lambda s: s["mode"] == "stopped", 10)
        assert api.post("svc", "/reset", json={}).status_code == 200
    api.post("svc", "/control/release", json={})


def test_live_pid_is_refused_with_a_reason(live_api):
    api = live_api
    assert api.post("svc", "/control/acquire", json={}).status_code == 200
    with Heartbeats(api, "svc"):
        body = {"kind": "step", "joint": "phi", "amplitude_deg": 3.0, "controller": "pid",
                "target": "live"}  # fmt: skip
        r = api.post("svc", "/experiments", json=body)
        assert r.status_code == 422 and "sim" in r.json()["detail"]["message"], r.text
    api.post("svc", "/control/release", json={})


def test_live_friction_identification_and_its_recording_agree(live_api):
    """Issue 7 must-show 4 through the API: the live loop runs the large sines under the
    supervisor, the job estimates from the session's recording (its float64 rows); the
    same recording identified again with "from_recording" and the answer's window (a job
    of the simulated side, reading the recording's rows itself) gives the same values.
    (The CSV of a recording against its rows: tests/app/test_live_identification.py.)"""
    api = live_api
    assert api.post("svc", "/control/acquire", json={}).status_code == 200
    with Heartbeats(api, "svc"):
        api.post("svc", "/reset", json={})
        body = {"experiment": "friction", "joint": "phi", "manipulator": "right",
                "target": "live", "frequencies_hz": [0.4], "cycles": 2}  # fmt: skip
        r = api.post("svc", "/identify", json=body)
        assert r.status_code == 202, r.text
        live = _job(api, "svc", r.json()["id"], 90)
        assert live["status"] == "done", live
        res = live["result"]
        assert res["live"]["source"] == "live" and res["source"] == "recording"
        body = {"experiment": "friction", "joint": "phi", "manipulator": "right",
                "from_recording": res["recording"], "window_s": res["window_s"],
                "load_degree": res["live"]["load_degree"]}  # fmt: skip
        r = api.post("svc", "/identify", json=body)
        assert r.status_code == 202, r.text
        again = _job(api, "svc", r.json()["id"], 90)
    api.post("svc", "/control/release", json={})
    assert again["status"] == "done", again
    c = again["result"]
    assert c["source"] == "recording"
    for d in ("positive", "negative"):
        assert c["coulomb_pct"][d] == pytest.approx(res["coulomb_pct"][d], rel=1e-4)
        assert c["viscous_pct_at_rated_speed"][d] == pytest.approx(
            res["viscous_pct_at_rated_speed"][d], rel=1e-4
        )


def test_live_identification_refuses_what_needs_a_rig(live_api):
    api = live_api
    assert api.post("svc", "/control/acquire", json={}).status_code == 200
    try:
        r = api.post("svc", "/identify", json={"experiment": "compliance", "target": "live"})
        assert r.status_code == 422 and "rig" in r.json()["detail"]["message"]
        r = api.post("svc", "/identify", json={"experiment": "friction", "target": "live",
                                               "from_recording": "x"})  # fmt: skip
        assert r.status_code == 422
    finally:
        api.post("svc", "/control/release", json={})


def test_load_identification_on_the_fixture_twin(live_api):
    """POST /identify {"experiment": "load"} (an addition to CONTRACT's kinds) runs on a
    separate fixture twin and answers the table the controller's T_m-hat takes."""
    api = live_api
    r = api.post("svc", "/identify", json={"experiment": "load", "config": "fixture"})
    assert r.status_code == 202, r.text
    job = _job(api, "svc", r.json()["id"], 120)
    assert job["status"] == "done", job
    res = job["result"]
    assert len(res["position_rad"]) == len(res["torque_joint_Nm"]) >= 2
    assert max(res["torque_joint_Nm"]) == pytest.approx(248.6, rel=0.015)  # the 36 psi piston


def test_identify_with_the_default_body_runs_on_the_fixture(live_api):
    """CONTRACT.md: "target": "sim" is the default, and with it the default config is the
    fixture (Sec. III's rigs); "suite" there is refused with the reason, not a job that
    fails."""
    api = live_api
    r = api.post("svc", "/identify", json={"experiment": "compliance"})
    assert r.status_code == 202, r.text
    job = _job(api, "svc", r.json()["id"], 120)
    assert job["status"] == "done", job
    assert job["result"]["config"].endswith("fixture.toml")
    r = api.post("svc", "/identify", json={"experiment": "compliance", "config": "suite"})
    assert r.status_code == 422 and "runs on the fixture" in r.text, r.text
