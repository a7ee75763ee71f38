"""Field plans are computed off the live loop (fake twin with a slow planner).

A plan takes 50-200 ms of IK on the real twin.  The worker used to compute it with the
loop's simulated time paused: telemetry stood still and a STOP waited behind the plan.
Now the plan runs on a planning thread while the loop, heartbeats and STOP go on, and a
move is committed afterwards, judged again (a STOP meanwhile refuses it).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from conftest import Api, make_settings, running_app

PLAN_DELAY_S = 1.2  # the stand-in planner's wall time, far above the real one's
FIELD = {"direction": [1.0, 0.0, 0.0]}


@pytest.fixture
def slow_api(tmp_path, monkeypatch):
    monkeypatch.setenv("MNS_FAKE_PLAN_DELAY_S", str(PLAN_DELAY_S))  # the spawned worker's
    with running_app(make_settings(tmp_path / "data")) as a:
        yield a


def beat(api: Api, seconds: float) -> None:
    """Heartbeats every 0.1 s for ``seconds`` (the lease times out after 0.5 s)."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        assert api.post("cli", "/control/heartbeat").status_code == 200
        time.sleep(0.1)


def test_the_loop_runs_and_stop_answers_while_a_plan_is_computed(slow_api: Api) -> None:
    api = slow_api
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    with ThreadPoolExecutor(1) as pool:
        t_sent = time.monotonic()
        target = pool.submit(api.post, "cli", "/field/target", FIELD)
        beat(api, 0.2)  # the plan is under way; the lease lives on heartbeats meanwhile
        assert not target.done()
        t0 = api.state()["time_s"]
        beat(api, 0.3)
        t1 = api.state()["time_s"]
        # simulated time goes on with wall time (it stood still for the whole plan)
        assert t1 - t0 >= 0.2
        t_stop = time.monotonic()
        r = api.post("obs", "/stop")
        stop_wall = time.monotonic() - t_stop
        assert r.status_code == 200, r.text
        assert not target.done()  # STOP was answered before the plan
        assert stop_wall < 0.5 * PLAN_DELAY_S
        while not target.done():
            beat(api, 0.1)
        reply = target.result()
    # the move was judged again when its plan came: the STOP latched meanwhile
    assert reply.status_code == 423, reply.text
    assert reply.json()["detail"]["code"] == "stop_latched"
    assert time.monotonic() - t_sent >= PLAN_DELAY_S
    s = api.state()
    assert s["mode"] == "stopped" and s["stop_latched"]
    assert s["loop"]["paused_s"] < 0.2  # no plan was computed with the clock stopped


def test_a_plan_computed_off_the_loop_is_started(slow_api: Api) -> None:
    api = slow_api
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    with ThreadPoolExecutor(1) as pool:
        target = pool.submit(api.post, "cli", "/field/target", FIELD)
        while not target.done():
            beat(api, 0.1)
        reply = target.result()
    assert reply.status_code == 200, reply.text
    assert reply.json()["duration_s"] > 0
    api.wait(lambda s: s["mode"] == "moving" or s["mode"] == "ready", heartbeat="cli")
    assert api.state()["loop"]["plan_wall_s"] > 0.1  # measured: the guess moved toward 1.2 s
