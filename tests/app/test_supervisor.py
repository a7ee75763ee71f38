"""The supervisor at unit level (no processes): faults, lag, lease deadlines.

With the fake twin (kinematics only), and the real :class:`twin.live.LiveTwin` for the
stopping times of CONTRACT/issue #5 ("needs the real twin" tests at the end).
"""

from __future__ import annotations

import math

import pytest
from fake_twin import FakeTwin

from app.lease import Refused
from app.supervisor import Supervisor


@pytest.fixture
def sup(suite_cfg) -> Supervisor:
    return Supervisor(FakeTwin(suite_cfg), suite_cfg)


def test_non_finite_state_faults_with_words(sup: Supervisor) -> None:
    sup.twin.inject_nan = True
    sup.advance(1)
    s = sup.state()
    assert s["mode"] == "fault" and s["stop_latched"]
    assert "non-finite value in joints.left.theta.velocity" in " ".join(s["alarms"])
    sup.handle("acquire", {"user": "a", "role": "service"})
    with pytest.raises(Refused) as e:
        sup.handle("reset", {"user": "a"})
    assert e.value.status == 423  # the cause persists
    sup.twin.inject_nan = False
    sup.advance(1)
    assert sup.handle("reset", {"user": "a"})["reset"] is True


def test_following_error_over_its_bound_faults(sup: Supervisor, suite_cfg) -> None:
    bound = suite_cfg.safety.following_error_max[0]  # zeta, m
    sup.twin.following_error = 0.9 * bound
    sup.advance(1)
    assert sup.state()["mode"] != "fault"
    sup.twin.following_error = 1.1 * bound
    sup.advance(1)
    s = sup.state()
    assert s["mode"] == "fault" and "left.zeta following error" in " ".join(s["alarms"])


def test_lag_is_counted_and_faults_over_its_bound(sup: Supervisor, suite_cfg) -> None:
    warn, fault = suite_cfg.safety.lag_warn_s, suite_cfg.safety.lag_fault_s  # 20 ms, 100 ms
    for lag in (0.001, 1.5 * warn, 0.001, 1.5 * warn, 1.2 * warn, 0.0):
        sup.note_lag(lag)
    assert sup.lag_warnings == 2 and sup.state()["mode"] != "fault"  # episodes, not samples
    assert "counted 2 times" in " ".join(sup.state()["alarms"])
    sup.note_lag(1.01 * fault)
    assert sup.state()["mode"] == "fault"


def test_chunks_end_on_the_heartbeat_deadline(sup: Supervisor, suite_cfg) -> None:
    sup.handle("acquire", {"user": "a", "role": "clinician"})
    n = sup.ticks_until_deadline()
    assert n == round(suite_cfg.safety.heartbeat_timeout_s / suite_cfg.servo.period_s)
    sup.advance(n - 1)
    assert sup.state()["lease"] is not None
    sup.advance(1)
    assert sup.state()["lease"] is None


def test_takeover_stops_a_moving_machine_without_latching(sup: Supervisor) -> None:
    sup.handle("acquire", {"user": "a", "role": "clinician"})
    sup.handle("target", {"user": "a", "direction": [1.0, 0.0, 0.0]})
    sup.advance(100)
    assert sup.state()["mode"] == "moving"
    res = sup.handle("acquire", {"user": "b", "role": "clinician", "takeover": True})
    assert res["took_over_from"] == "a"
    s = sup.state()
    assert s["mode"] == "stopping" and not s["stop_latched"]


# ---- needs the real twin (twin.live.LiveTwin) ------------------------------------------
def _worst_stop_s(cfg) -> float:
    """max over the joints of v_max / a_max, plus the detection time.

    configs/suite.toml: zeta 0.1 / 0.5 = 0.200 s, theta 5.5 / 20 = 0.275 s,
    phi 3.6 / 12 = 0.300 s; detection 0.002 s: 0.302 s."""
    lim = [cfg.manipulator.joints[j].limits for j in ("zeta", "theta", "phi")]
    return max(x.velocity_max / x.acceleration_max for x in lim) + cfg.safety.stop_detection_s


def _real(cfg):
    from twin.live import LiveTwin

    return LiveTwin(cfg)


def test_real_twin_stop_at_speed_within_the_stopping_time(suite_cfg) -> None:
    twin = _real(suite_cfg)
    sup = Supervisor(twin, suite_cfg)
    assert math.isclose(_worst_stop_s(suite_cfg), 0.302)
    sup.handle("acquire", {"user": "a", "role": "service"})
    goal = [[0.1, 2.5, 0.9], [0.1, -2.5, -0.9]]
    twin.move_joints(goal)
    for _ in range(40):  # 0.4 s into the move: near its peak speed
        sup.handle("heartbeat", {"user": "a"})
        sup.advance(20)
    speeds = [abs(v["velocity"]) for m in sup.state()["joints"].values() for v in m.values()]
    assert max(speeds) > 1.0
    res = sup.handle("stop", {"user": "a"})
    assert res["planned_stopping_time_s"] <= _worst_stop_s(suite_cfg)
    for _ in range(100):
        sup.handle("heartbeat", {"user": "a"})
        sup.advance(10)
    ls = sup.state()["last_stop"]
    assert ls["standstill_time_s"] is not None
    assert ls["stopping_time_s"] <= _worst_stop_s(suite_cfg), ls


def test_real_twin_heartbeat_loss_to_standstill(suite_cfg) -> None:
    twin = _real(suite_cfg)
    sup = Supervisor(twin, suite_cfg)
    sup.handle("acquire", {"user": "a", "role": "service"})
    t_hb = sup.now
    twin.move_joints([[0.1, 2.5, 0.9], [0.1, -2.5, -0.9]])
    while sup.state()["lease"] is not None:
        n = sup.ticks_until_deadline()
        sup.advance(min(20, n))
    ls = sup.state()["last_stop"]
    assert ls is not None and "lease of a lost" in ls["reason"]
    assert abs(ls["time_s"] - (t_hb + suite_cfg.safety.heartbeat_timeout_s)) < 1e-9
    for _ in range(100):
        sup.advance(10)
    ls = sup.state()["last_stop"]
    assert ls["stopping_time_s"] <= _worst_stop_s(suite_cfg), ls
    assert sup.state()["stop_latched"]
