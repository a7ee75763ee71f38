"""The PVT planner of Sec. IV (servo.pvt): limits (v), the zeta-phi bound (vi), arrival
together, continuity on replan, sines, stops and jogs.

Limits and the bound are read here from configs/fixture.toml directly and checked at every
servo sample k Ts and on a grid offset from it (between samples), independent of the
planner's own ``violations``.  Tolerance: bounds hold to 1e-9 relative (servo.pvt
LIMIT_RTOL): the cubic through two samples of a quadratic is that quadratic, so the only
errors are floating-point rounding and the 1e-12 bisection of the replan solve.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from servo.config import load_fixture
from servo.pvt import Planner

ROOT = Path(__file__).resolve().parents[2]
CFG = load_fixture(ROOT / "configs" / "fixture.toml")
NAMES = ("zeta", "theta", "phi")
LIM = [CFG.manipulator.joints[j].limits for j in NAMES]
BOUND = CFG.manipulator.zeta_phi_bound
TS = CFG.servo.period_s
RTOL = 1e-9
P3 = Planner.from_config(CFG.manipulator, CFG.servo, joints=NAMES)
# PVT_EXAMPLES=3000 for a thorough run (the default keeps `make test` fast)
HYP = settings(
    max_examples=int(os.environ.get("PVT_EXAMPLES", "40")),
    deadline=None,
    suppress_health_check=[HealthCheck.filter_too_much],
)


def _feasible(q) -> bool:
    return q[0] <= BOUND.zeta_max(q[2]) - 1e-6


@st.composite
def positions(draw):
    q = [draw(st.floats(lim.soft[0], lim.soft[1])) for lim in LIM]
    assume(_feasible(q))
    return np.array(q)


def _samples(tr, t_from=None):
    t0 = tr.start if t_from is None else t_from
    k = np.arange(math.ceil(t0 / TS), math.floor(tr.end / TS) + 1)
    t = np.concatenate([k * TS, (k[:-1] + 0.37) * TS])  # servo ticks and between them
    return t, tr.sample(t)


def _assert_within_limits(tr, t_from=None):
    _, (r, rd, rdd) = _samples(tr, t_from)
    for j, lim in enumerate(LIM):
        assert np.all(r[:, j] >= lim.soft[0] - 1e-9) and np.all(r[:, j] <= lim.soft[1] + 1e-9)
        assert np.max(np.abs(rd[:, j])) <= lim.velocity_max * (1 + RTOL), NAMES[j]
        assert np.max(np.abs(rdd[:, j])) <= lim.acceleration_max * (1 + RTOL), NAMES[j]
    zmax = BOUND.zeta_max_at_phi0 - BOUND.drop * (1 - np.cos(r[:, 2])) / (
        1 - math.cos(BOUND.phi_ref)
    )
    assert np.max(r[:, 0] - zmax) <= 1e-9, "zeta-phi bound (vi) crossed"


@HYP
@given(q0=positions(), goal=positions(), slow=st.floats(1.0, 3.0))
def test_move_within_limits_and_arrives_together(q0, goal, slow):
    assume(np.max(np.abs(goal - q0)) > 1e-6)  # a null move is a hold of one planner period
    T = P3.fastest_move_time(q0, goal) * slow
    tr = P3.move(q0, goal, t0=0.1, move_time=T)
    assert tr.duration == pytest.approx(T, rel=1e-12)
    _assert_within_limits(tr)
    t, (r, rd, _) = _samples(tr)
    np.testing.assert_allclose(tr.sample([tr.end])[0][0], goal, atol=1e-9)
    # all joints arrive together: one progress s(t) for every joint (a straight line)
    D = goal - q0
    moving = np.abs(D) > 1e-6
    if np.any(moving):
        s = (r[:, moving] - q0[moving]) / D[moving]
        np.testing.assert_allclose(s, s[:, :1].repeat(s.shape[1], axis=1), atol=1e-6)
        assert np.all(s[t < tr.end - 2 * TS, 0] < 1.0)


@HYP
@given(q0=positions(), goal=positions())
def test_fastest_move_saturates_a_limit(q0, goal):
    # "fastest the limits allow": the slowest joint reaches its acceleration_max
    assume(np.max(np.abs(goal - q0)) > 1e-3)
    tr = P3.move(q0, goal)
    _, (_, rd, rdd) = _samples(tr)
    ratio_a = np.max(np.abs(rdd), axis=0) / [lim.acceleration_max for lim in LIM]
    ratio_v = np.max(np.abs(rd), axis=0) / [lim.velocity_max for lim in LIM]
    assert max(ratio_a.max(), ratio_v.max()) > 0.99


def test_move_time_too_short_is_an_error():
    q0, goal = np.array([0.0, 0.0, 0.0]), np.array([0.1, 1.0, 0.3])
    T = P3.fastest_move_time(q0, goal)
    with pytest.raises(ValueError, match="move_time must be >="):
        P3.move(q0, goal, move_time=0.9 * T)


def test_infeasible_goal_is_an_error():
    with pytest.raises(ValueError, match="zeta-phi bound"):
        P3.move([0.0, 0.0, 0.0], [0.21, 0.0, 1.0])
    with pytest.raises(ValueError, match="goal.phi"):
        P3.move([0.0, 0.0, 0.0], [0.0, 0.0, 1.2])


def test_pvt_points_on_the_planner_grid():
    tr = P3.move([0.0, 0.0, 0.0], [0.1, 1.0, 0.3], t0=0.0)
    Tp = CFG.servo.planner_period_s
    assert np.max(np.diff(tr.t)) <= Tp * (1 + 1e-12)
    grid = np.arange(0.0, tr.end, Tp)
    assert np.all(np.min(np.abs(tr.t[None, :] - grid[:, None]), axis=1) < 1e-12)


@HYP
@given(q0=positions(), g1=positions(), g2=positions(), frac=st.floats(0.05, 0.95))
def test_replan_continuous_and_within_limits(q0, g1, g2, frac):
    assume(np.max(np.abs(g1 - q0)) > 1e-3)
    tr = P3.move(q0, g1, t0=0.0)
    t_now = frac * tr.duration
    new = tr.replan(t_now, g2)
    a, b = tr.sample([t_now]), new.sample([t_now])
    np.testing.assert_allclose(b[0], a[0], atol=1e-12)  # position continuous
    np.testing.assert_allclose(b[1], a[1], atol=1e-12)  # velocity continuous
    _assert_within_limits(new, t_from=t_now)
    np.testing.assert_allclose(new.sample([new.end])[0][0], g2, atol=1e-9)
    # and a second replan on top of the first
    t2 = t_now + 0.5 * (new.end - t_now)
    newer = new.replan(t2, q0)
    np.testing.assert_allclose(newer.sample([t2])[1], new.sample([t2])[1], atol=1e-12)
    _assert_within_limits(newer, t_from=t2)


@HYP
@given(q0=positions(), g1=positions(), frac=st.floats(0.05, 0.95))
def test_stop_along_the_path(q0, g1, frac):
    assume(np.max(np.abs(g1 - q0)) > 1e-3)
    tr = P3.move(q0, g1)
    t_now = frac * tr.duration
    s = tr.stop(t_now)
    np.testing.assert_allclose(s.sample([t_now])[1], tr.sample([t_now])[1], atol=1e-12)
    _assert_within_limits(s, t_from=t_now)
    assert np.all(s.sample([s.end])[1] == 0.0)
    # on a straight-line move, the stop stays on the segment q0 -> g1
    r = s.sample([s.end])[0][0]
    D = g1 - q0
    k = int(np.argmax(np.abs(D)))
    lam = (r[k] - q0[k]) / D[k]
    assert -1e-9 <= lam <= 1 + 1e-9
    np.testing.assert_allclose(r, q0 + lam * D, atol=1e-9)
    # the most constrained joint decelerates at its acceleration_max
    rdd = s.sample(np.arange(t_now, s.end, TS))[2]
    ratio = np.max(np.abs(rdd), axis=0) / [lim.acceleration_max for lim in LIM]
    assert ratio.max() == pytest.approx(1.0, rel=1e-6)


@HYP
@given(q0=positions(), joint=st.integers(0, 2), v=st.floats(-1.0, 1.0), hold=st.floats(0, 2))
def test_jog_within_limits(q0, joint, v, hold):
    tr = P3.hold(q0)
    j = tr.jog(0.0, joint, v * LIM[joint].jog_velocity_max * 1.5, hold)
    _assert_within_limits(j)
    rd = j.sample(np.arange(0.0, j.end, TS))[1]
    assert np.max(np.abs(rd[:, joint])) <= LIM[joint].jog_velocity_max * (1 + RTOL)


def test_jog_shortened_next_to_a_grid_point():
    # found by hypothesis: the bisected hold puts zeta's deceleration 2.2e-11 s after the
    # 0.5 s grid point; merging the two made one cubic span the switch (|r_ddot| was
    # 0.8000000017 for a_max 0.8).  Every switch is now a PVT point.
    j = P3.hold(np.array([0.01, 0.0, 0.0])).jog(0.0, 0, -0.03, 1.0)
    assert j.reason.startswith("jog (shortened")
    _assert_within_limits(j)
    t = np.linspace(j.start, j.end, 20001)
    assert np.max(np.abs(j.sample(t)[2][:, 0])) <= LIM[0].acceleration_max * (1 + RTOL)


def test_knots_arbitrarily_close_keep_r_ddot():
    # two switches 1e-13 s apart (the tiny interval is one quadratic): no eps |v| / h error
    p = Planner.from_config(CFG.manipulator, CFG.servo, joints=NAMES)
    prof_q0, v0 = np.array([0.1, 0.0, 0.0]), np.array([0.0, 5.0, -3.5])
    s = p.stop_from(0.0123456789, prof_q0, v0, mode="fastest")
    theta_stop = 5.0 / LIM[1].acceleration_max
    tr = s.replan(0.0123456789 + theta_stop - 1e-13, [0.1, 0.3, -0.2])
    _assert_within_limits(tr, t_from=0.0123456789 + theta_stop - 1e-13)


def test_jog_stops_at_the_zeta_phi_bound():
    q0 = np.array([0.10, 0.0, 1.0])  # zeta_max(1.0 rad) = 0.1648 m
    j = P3.hold(q0).jog(0.0, 0, +0.02, hold_s=10.0)
    _assert_within_limits(j)
    end = j.sample([j.end])[0][0]
    assert end[0] == pytest.approx(BOUND.zeta_max(1.0), abs=1e-6)
    assert j.reason.startswith("jog (shortened")


def test_sine_analytic_derivatives_and_limits():
    p = Planner.from_config(CFG.manipulator, CFG.servo)  # the fixture: theta, phi
    A = math.radians(60.0)
    s = p.sine([0.0, 0.0], [0.0, A], 0.5, t0=0.0, cycles=3)
    assert s.end == pytest.approx(6.0)
    t = np.linspace(0.1, 5.9, 500)
    r, rd, rdd = s.sample(t)
    np.testing.assert_allclose(r[:, 1], A * np.sin(math.pi * t), rtol=1e-12, atol=1e-15)
    h = 1e-5
    fd = (s.sample(t + h)[0] - s.sample(t - h)[0]) / (2 * h)
    np.testing.assert_allclose(rd, fd, atol=1e-7)
    fdd = (s.sample(t + h)[1] - s.sample(t - h)[1]) / (2 * h)
    np.testing.assert_allclose(rdd, fdd, atol=1e-6)
    with pytest.raises(ValueError, match="peak velocity"):
        p.sine([0.0, 0.0], [0.0, A], 0.6)


def test_replan_from_a_sine_is_continuous():
    p = Planner.from_config(CFG.manipulator, CFG.servo)
    s = p.sine([0.0, 0.0], [math.radians(90.0), math.radians(60.0)], 0.5)
    new = s.replan(1.3, [0.0, 0.0])
    for a, b in zip(s.sample([1.3])[:2], new.sample([1.3])[:2], strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
    k = np.arange(math.ceil(1.3 / TS), math.floor(new.end / TS))
    r, rd, rdd = new.sample(k * TS)
    lims = [CFG.manipulator.joints[j].limits for j in ("theta", "phi")]
    for j, lim in enumerate(lims):
        assert np.max(np.abs(rd[:, j])) <= lim.velocity_max * (1 + RTOL)
        assert np.max(np.abs(rdd[:, j])) <= lim.acceleration_max * (1 + RTOL)


def test_fill_matches_sample():
    tr = P3.move([0.0, 0.0, 0.0], [0.1, 1.0, 0.3])
    n = 300
    r, rd, rdd = (np.empty((n, 3)) for _ in range(3))
    tr.fill(100, TS, r, rd, rdd)
    ref = tr.sample((100 + np.arange(n)) * TS)
    for a, b in zip((r, rd, rdd), ref, strict=True):
        np.testing.assert_array_equal(a, b)


def test_phi_step_of_the_step_experiment():
    # CONTRACT.md: a 3 deg Phi step is shaped by the planner at the fastest the limits allow
    p = Planner.from_config(CFG.manipulator, CFG.servo)
    tr = p.move([0.0, 0.0], [0.0, math.radians(3.0)])
    # triangular law at 12 rad/s^2: T = 2 sqrt(0.05236 / 12) = 0.1321 s
    assert tr.duration == pytest.approx(2 * math.sqrt(math.radians(3.0) / 12.0), rel=1e-12)


def test_replan_that_would_cross_the_bound_is_reshaped():
    # zeta rising near its 0.22 m bound when the new goal tilts phi to 1 rad: the direct
    # fixed-time replan would tilt phi before zeta has retreated (zeta_max(1.0) = 0.165 m)
    tr = P3.move([0.15, 0.0, 0.0], [0.22, 0.0, 0.0])
    t_now = 0.9 * tr.duration  # late enough that zeta is still near the bound
    q, v = tr.state(t_now)
    direct = P3._fixed_time(t_now, q, v, np.array([0.10, 0.0, 1.0]), None)
    assert "zeta-phi bound (vi)" in P3.violations(direct)
    new = tr.replan(t_now, [0.10, 0.0, 1.0])
    assert new.reason.startswith("replan: ")
    np.testing.assert_allclose(new.sample([t_now])[1], tr.sample([t_now])[1], atol=1e-12)
    _assert_within_limits(new, t_from=t_now)


def test_times_and_jog_arguments_that_are_not_finite_or_in_range_are_refused():
    """Review: replan with a NaN time bisected for ever; jog(joint=-1) jogged phi, a NaN
    hold made a 0.01 s jog, an infinite one overflowed; move_time 1e300 allocated its
    knots."""
    p = P3
    tr = p.move([0.1, 0.0, 0.0], [0.15, 1.0, 0.3])
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="t_now"):
            p.replan(tr, bad, [0.1, 0.0, 0.0])
    with pytest.raises(ValueError, match="move_time"):
        p.move([0.1, 0.0, 0.0], [0.15, 1.0, 0.3], move_time=1e300)
    with pytest.raises(ValueError, match="move_time"):
        p.move([0.1, 0.0, 0.0], [0.15, 1.0, 0.3], move_time=float("inf"))
    q, v = [0.1, 0.0, 0.0], [0.0, 0.0, 0.0]
    for kw, what in (
        ({"joint": -1}, "joint"),
        ({"joint": 3}, "joint"),
        ({"hold_s": float("nan")}, "hold_s"),
        ({"hold_s": float("inf")}, "hold_s"),
        ({"velocity": float("nan")}, "velocity"),
    ):
        args = {"joint": 2, "velocity": 0.1, "hold_s": 0.2, **kw}
        with pytest.raises(ValueError, match=what):
            p.jog(0.0, q, v, **args)
    assert p.jog(0.0, q, v, joint=2, velocity=0.1).end > 0.2  # and a good one runs
