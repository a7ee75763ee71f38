"""Field plans are computed off the live loop (fake twin with a gated planner).

A plan takes 40-70 ms of IK on the real twin (50-200 ms before the IK's checks were
compiled).  The worker used to compute it with the loop's simulated time paused:
telemetry stood still and a STOP waited behind the plan.
Now the plan runs on a planning thread while the loop, heartbeats and STOP go on, and a
move is committed afterwards, judged again (a STOP meanwhile refuses it).  The stand-in
planner here finishes only when the test opens its gate (a file), so nothing depends on
how fast this machine is.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from conftest import Api, make_settings, running_app

FIELD = {"direction": [1.0, 0.0, 0.0]}


@pytest.fixture
def gated(tmp_path, monkeypatch):
    gate = tmp_path / "plan-gate"
    monkeypatch.setenv("MNS_FAKE_PLAN_GATE", str(gate))  # read by the spawned worker
    with running_app(make_settings(tmp_path / "data")) as a:
        yield a, gate


def beat(api: Api, seconds: float) -> None:
    """Heartbeats every 0.1 s for ``seconds`` (the lease times out after 0.5 s)."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        assert api.post("cli", "/control/heartbeat").status_code == 200
        time.sleep(0.1)


def test_the_loop_runs_and_stop_answers_while_a_plan_is_computed(gated) -> None:
    api, gate = gated
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    paused0 = api.state()["loop"]["paused_s"]
    with ThreadPoolExecutor(1) as pool:
        target = pool.submit(api.post, "cli", "/field/target", FIELD)
        beat(api, 0.2)  # the plan is under way; the lease lives on heartbeats meanwhile
        t0 = api.state()["time_s"]
        beat(api, 0.3)
        t1 = api.state()["time_s"]
        # simulated time goes on with wall time (it stood still for the whole plan)
        assert t1 - t0 >= 0.2
        r = api.post("obs", "/stop")
        assert r.status_code == 200, r.text
        assert not target.done()  # STOP answered while the plan is still being computed
        gate.touch()
        while not target.done():
            beat(api, 0.1)
        reply = target.result()
    # the move was judged again when its plan came: the STOP latched meanwhile
    assert reply.status_code == 423, reply.text
    assert reply.json()["detail"]["code"] == "stop_latched"
    s = api.state()
    assert s["mode"] == "stopped" and s["stop_latched"]
    # no plan was computed with the clock stopped (only the small in-line commands)
    assert s["loop"]["paused_s"] - paused0 < 0.2


def test_a_plan_computed_off_the_loop_is_started(gated) -> None:
    api, gate = gated
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    with ThreadPoolExecutor(1) as pool:
        target = pool.submit(api.post, "cli", "/field/target", FIELD)
        beat(api, 1.0)
        assert not target.done()
        gate.touch()
        while not target.done():
            beat(api, 0.1)
        reply = target.result()
    assert reply.status_code == 200, reply.text
    assert reply.json()["duration_s"] > 0
    loop = api.state()["loop"]
    # measured: the first guess (0.2 s) moved toward the gated plan's 1 s
    assert loop["plan_wall_s"] > 0.3
    assert loop["plans_queued"] == {"target": 0, "plan": 0}
