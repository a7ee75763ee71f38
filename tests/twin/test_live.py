"""The live twin as the worker drives it: moves, jogs, stops, field plans, experiments."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.live import Jog, LiveTwin, Unreachable

DEG = math.pi / 180


@pytest.fixture()
def twin(suite_cfg):
    t = LiveTwin(suite_cfg)
    t.advance(t.planner_ticks)
    t.hold()
    return t


def _seconds(t: LiveTwin, s: float) -> None:
    t.advance(int(round(s / t.period_s)))


def test_field_plan_reaches_the_direction(twin, suite_cfg):
    plan = twin.plan_field([0.0, 1.0, 1.0])
    twin.start_plan(plan)
    assert twin.mode == "moving"
    _seconds(twin, plan["duration_s"] + 0.3)
    b = np.array(twin.snapshot()["field_T"])
    assert twin.mode == "ready"
    # issue #4: direction within 0.5 deg, |B| within 5 % of the request (80 mT default)
    cos = b @ np.array([0.0, 1.0, 1.0]) / (np.linalg.norm(b) * math.sqrt(2))
    assert math.acos(min(1.0, cos)) < 0.5 * DEG
    assert np.linalg.norm(b) == pytest.approx(suite_cfg.target.field_magnitude_T, rel=0.05)


@pytest.mark.parametrize(("first", "second", "after_s"), [([1, 0, 0], [0, 0, 1], 0.5),
                                                         ([1, 0, 0], [-1, 0, 0], 0.6)])  # fmt: skip
def test_new_target_while_moving_keeps_the_limits_at_the_seam(twin, first, second, after_s):
    """Requirement (v) and (vi) across a replacement: the new path starts with a stop of
    the current reference (joining its first waypoint at speed bent the seam to 3x the
    acceleration limits), position and velocity continuous."""
    twin.start_plan(twin.plan_field(first))
    _seconds(twin, after_s)
    r_seam, v_seam, t_seam = twin.ref_r.copy(), twin.ref_v.copy(), twin.time_s
    assert np.max(np.abs(v_seam) / twin.v_max) > 0.3  # well under way
    plan = twin.plan_field(second)
    twin.start_plan(plan)
    assert plan["stop_first_s"] > 0 and plan["duration_s"] > plan["stop_first_s"]
    t = np.arange(t_seam, twin.eta_end + 1e-9, twin.period_s)
    r, rd, rdd = twin.motion.sample(t)
    np.testing.assert_allclose(r[0], r_seam, atol=1e-12)
    np.testing.assert_allclose(rd[0], v_seam, atol=1e-12)
    assert np.max(np.abs(rd) / twin.v_max) <= 1 + 1e-9
    assert np.max(np.abs(rdd) / twin.a_max) <= 1 + 1e-9
    zb = twin.cfg.manipulator.zeta_phi_bound
    for m in (0, 1):
        excess = r[:, 3 * m] - np.array([zb.zeta_max(x) for x in r[:, 3 * m + 2]])
        assert excess.max() <= 1e-9
    assert np.all(r >= twin.soft_lo - 1e-9) and np.all(r <= twin.soft_hi + 1e-9)
    _seconds(twin, plan["duration_s"] + 0.3)
    assert twin.mode == "ready"


def test_a_pose_settled_past_the_zeta_bound_does_not_block_the_next_plan(twin):
    """A goal on the zeta-phi bound: the servo settles a little past it (its steady-state
    error), and the next plan starts from the reference (on the bound), not the encoders;
    a path adds nothing to what its fixed ends already exceed (review: such plans were
    refused as crossing the bound by 104 um)."""
    from servo.pvt import ZetaPhiConstraint

    zp = ZetaPhiConstraint(twin.cfg.manipulator.zeta_phi_bound, i_zeta=0, i_phi=2)
    plan = twin.plan_field([-0.9748, -0.0878, 0.205], magnitude_T=0.1)
    twin.start_plan(plan)
    _seconds(twin, plan["duration_s"] + 0.5)
    settled = zp.excess(np.asarray(twin._last["position"]).reshape(2, 3))
    assert settled.max() > 0  # the case: the encoders past the bound (measured 104 um)
    assert settled.max() < 0.375e-3  # within zeta's steady-state error spec
    assert zp.excess(twin.ref_r.reshape(2, 3)).max() <= 1e-6
    rng = np.random.default_rng(0)
    for _ in range(2):  # the first two of this seed are reachable
        d = rng.normal(size=3)
        twin.plan_field(d / np.linalg.norm(d))


def test_a_plan_for_another_state_is_refused(twin):
    plan = twin.plan_field([1, 0, 0])
    twin.start_plan(plan)
    _seconds(twin, 0.3)
    with pytest.raises(ValueError, match="another pose or speed"):
        twin.start_plan(plan)  # made at rest, the machine now moves


@pytest.mark.parametrize("motion", ["path", "jog", "path ends first"])
def test_a_plan_made_ahead_joins_the_reference_where_the_motion_brings_it(twin, motion):
    """The worker plans off the loop while the reference moves on: ``planning_start``
    predicts the reference at a tick ahead without changing the motion, a plan made from
    it starts at that tick, and one started a tick late is refused."""
    from twin.live import PlanningStart

    if motion == "jog":
        twin.jog("left", "theta", velocity=0.2)
        _seconds(twin, 0.05)
        lead = 0.1  # within the jog's 200 ms: it is still accelerating, then cruising
    else:
        plan = twin.plan_field([1, 0, 0])
        twin.start_plan(plan)
        _seconds(twin, 0.3)
        lead = plan["duration_s"] + 0.1 if motion == "path ends first" else 0.15
    motion_before = twin.motion
    ahead = twin.planning_start(lead)
    assert isinstance(ahead, PlanningStart) and twin.motion is motion_before
    assert ahead.time_s == pytest.approx(twin.time_s + lead, abs=twin.period_s)
    plan2 = twin.plan_field([0, 0, 1], start=ahead)
    assert plan2["planned_at_s"] == ahead.time_s
    _seconds(twin, ahead.time_s - twin.time_s)
    assert twin.time_s == pytest.approx(ahead.time_s, abs=1e-12)
    np.testing.assert_allclose(twin.ref_r, ahead.r, atol=1e-12)
    np.testing.assert_allclose(twin.ref_v, ahead.v, atol=1e-12)
    if motion == "path ends first":
        assert not np.any(ahead.v) and twin.mode == "ready"
    else:
        assert np.max(np.abs(ahead.v)) > 0.05  # joined at speed: the stop comes first
        assert plan2["stop_first_s"] > 0
    twin.start_plan(plan2)
    assert twin.mode == "moving"
    # a plan made ahead but started a tick after its start is for another state
    again = twin.planning_start(0.1)
    plan3 = twin.plan_field([0, 1, 1], start=again)
    twin.advance(int(round((again.time_s - twin.time_s) / twin.period_s)) + 1)
    with pytest.raises(ValueError, match="another pose or speed"):
        twin.start_plan(plan3)


def test_the_planner_depends_on_the_configuration_and_the_start_only(twin, suite_cfg):
    """The planning thread plans with ``twin.planner``, never the twin: a planner of a
    fresh twin gives the same plan from the same start as the moving twin's, and its
    limits cannot be written."""
    from twin.live import FieldPlanner, LiveTwin

    twin.start_plan(twin.plan_field([1, 0, 0]))
    _seconds(twin, 0.3)
    ahead = twin.planning_start(0.15)
    mine = twin.plan_field([0, 0, 1], start=ahead)
    other = LiveTwin(suite_cfg).planner.plan([0, 0, 1], start=ahead)
    assert mine == other and mine["stop_first_s"] > 0
    assert isinstance(twin.planner, FieldPlanner)
    assert set(vars(twin.planner)) == {"cfg", "period_s", "soft_lo", "soft_hi", "a_max"}
    with pytest.raises(ValueError, match="read-only"):
        twin.planner.a_max[0] = 1.0


def test_the_compiled_code_releases_the_gil():
    """The worker plans on a thread beside the loop: the compiled code of both (the
    servo kernel, the plants, the field, the IK) runs without the GIL, so neither holds
    up the other.  Holding it, the loop lagged 30-48 ms behind wall time during plans
    (docs/benchmarks.md); without, at most 13 ms."""
    import importlib

    from numba.core.registry import CPUDispatcher

    for name in ("servo.kernel", "servo.dynamics", "twin.kinematics", "twin.magnetics", "twin.ik"):
        mod = importlib.import_module(name)
        jitted = [f for f in vars(mod).values() if isinstance(f, CPUDispatcher)]
        jitted = [f for f in jitted if f.__module__ == name]
        assert jitted, name
        held = [f.__name__ for f in jitted if not f.targetoptions.get("nogil")]
        assert not held, f"{name}: {held} hold the GIL"


def test_stop_mid_move_keeps_the_zeta_phi_bound(twin):
    """A STOP along the path's tangent left the bound by up to 49 um where the path curved
    along it; the stop now decelerates that manipulator's zeta and phi harder (within their
    limits) instead, no longer than the synchronized stop.  Seeded random moves, each
    stopped at a random point of its second half."""
    from servo.pvt import ZetaPhiConstraint
    from twin.live import Stop

    zp = ZetaPhiConstraint(twin.cfg.manipulator.zeta_phi_bound, i_zeta=0, i_phi=2)
    rng = np.random.default_rng(3)
    kept = stops = 0
    for _ in range(9):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        try:
            plan = twin.plan_field(d)
        except Unreachable:
            continue
        twin.start_plan(plan)
        _seconds(twin, rng.uniform(0.5, 0.97) * plan["duration_s"])
        tangent = Stop.plan(twin.time_s, twin.ref_r, twin.ref_v, twin.a_max)
        planned = twin.stop()
        st = twin.motion
        assert planned == st.duration <= tangent.duration + 1e-12
        t = np.linspace(st.t0, st.t0 + tangent.duration, 400)
        r, rd, rdd = st.sample(t)
        excess = max(zp.excess(r[:, 3 * m : 3 * m + 3]).max() for m in (0, 1))
        assert excess <= 1e-9
        assert np.all(np.abs(rdd) <= twin.a_max + 1e-9) and np.all(np.abs(rd[-1]) < 1e-12)
        assert np.all(r >= twin.soft_lo - 1e-9) and np.all(r <= twin.soft_hi + 1e-9)
        r_t = tangent.sample(t)[0]
        kept += max(zp.excess(r_t[:, 3 * m : 3 * m + 3]).max() for m in (0, 1)) > 1e-6
        stops += 1
        _seconds(twin, 1.0)
        twin.hold()
        plan = twin.plan_field(d)
        twin.start_plan(plan)
        _seconds(twin, plan["duration_s"] + 0.3)
    assert stops >= 5 and kept >= 1  # the tangent stop would have left the bound


def test_stop_keeps_the_soft_limits_where_the_tangent_would_pass_them(twin):
    """The hour's soak stopped a field rotation with right.theta at 3.48 rad/s (its
    deceleration sets the synchronized stop's 174 ms) and right.phi 6.8 mrad from its
    soft limit, heading for it at 0.174 rad/s while the path turned: along the tangent
    phi ran 15 mrad, 8.4 past the limit.  Phi now decelerates harder, within its limit."""
    from twin.live import Stop

    r0 = np.array([0.1674, -1.9856, 0.7591, 0.0992, 0.7978, -1.0753])
    v0 = np.array([-0.0225, -0.6805, 0.4586, 0.022, 3.4844, -0.1743])
    tangent = Stop.plan(0.0, r0, v0, twin.a_max)
    assert tangent.rest[5] < twin.soft_lo[5] - 8e-3  # the old stop: 8.4 mrad past
    twin.ref_r, twin.ref_v = r0.copy(), v0.copy()
    planned = twin.stop()
    st = twin.motion
    assert planned == st.duration <= tangent.duration + 1e-12
    t = np.linspace(0.0, tangent.duration, 400) + st.t0
    r, rd, rdd = st.sample(t)
    assert np.all(r >= twin.soft_lo - 1e-12) and np.all(r <= twin.soft_hi + 1e-12)
    assert np.all(np.abs(rdd) <= twin.a_max + 1e-9) and np.all(np.abs(rd[-1]) < 1e-12)
    np.testing.assert_allclose(st.rest[:5], tangent.rest[:5], atol=1e-12)  # the rest as before

    # seeded states near the limits, each stoppable within them at the joints' rates
    rng = np.random.default_rng(5)
    lo, hi = twin.soft_lo, twin.soft_hi
    for _ in range(300):
        v = rng.uniform(-1.0, 1.0, 6) * twin.v_max
        room = rng.uniform(0.0, 3.0, 6) * v * v / (2.0 * twin.a_max)
        r = np.where(v > 0, hi - room, lo + room)
        r = np.clip(r, lo, hi)
        feasible = v * v / (2.0 * twin.a_max) <= np.where(v > 0, hi - r, r - lo) + 1e-12
        st = Stop.plan(0.0, r, v, twin.a_max, limits=(lo, hi))
        rest = st.rest
        ok = (rest >= lo - 1e-12) & (rest <= hi + 1e-12)
        assert np.all(ok[feasible]), (r, v)
        a, _ = st._rates()
        assert np.all(a <= twin.a_max * (1 + 1e-12))


def test_new_target_where_the_tangent_stop_would_pass_a_limit_is_accepted(twin):
    """A new target mid-move joins through the STOP's own stop: from the soak's state
    above (the synchronized stop 8.4 mrad past right.phi's soft limit, which the seam
    once refused as "a stop that leaves the limits"), the plan is made, and its first
    PVT segments reproduce that limit-keeping stop exactly: right.phi decelerating
    harder and at rest before the others, every joint within its soft limits and
    acceleration limit, then the new path from the rest point."""
    from twin.live import PlanningStart, Stop

    r0 = np.array([0.1674, -1.9856, 0.7591, 0.0992, 0.7978, -1.0753])
    v0 = np.array([-0.0225, -0.6805, 0.4586, 0.022, 3.4844, -0.1743])
    lim = (twin.soft_lo, twin.soft_hi)
    st = Stop.plan(1.0, r0, v0, twin.a_max, twin.cfg.manipulator.zeta_phi_bound, limits=lim)
    assert st.decel is not None  # not the synchronized stop
    plan = twin.planner.plan([0, 0, 1], start=PlanningStart(1.0, r0, v0))
    assert plan["stop_first_s"] == pytest.approx(st.duration, abs=1e-12)
    n_seam = int(np.searchsorted(plan["times_s"], plan["stop_first_s"] - 1e-9))
    assert n_seam >= 2  # (r0, v0), phi at rest, ...: one PVT point per piece
    twin.ref_r, twin.ref_v = r0.copy(), v0.copy()
    twin.start_plan(plan)
    t = twin.time_s + np.linspace(0.0, st.duration, 401)
    r, rd, rdd = twin.motion.sample(t)
    r_st, rd_st, _ = st.sample(1.0 + (t - twin.time_s))
    np.testing.assert_allclose(r, r_st, atol=1e-9)
    np.testing.assert_allclose(rd, rd_st, atol=1e-7)
    assert np.all(np.abs(rdd) <= twin.a_max * (1 + 1e-9))
    assert np.all(r >= twin.soft_lo - 1e-12) and np.all(r <= twin.soft_hi + 1e-12)
    # and on from the rest point within the limits to the goal
    t = np.arange(twin.time_s, twin.eta_end + 1e-9, twin.period_s)
    r, rd, rdd = twin.motion.sample(t)
    assert np.all(r >= twin.soft_lo - 1e-9) and np.all(r <= twin.soft_hi + 1e-9)
    assert np.max(np.abs(rdd) / twin.a_max) <= 1 + 1e-9


def test_a_new_target_whose_joining_stop_nears_the_envelope_is_refused(twin):
    """Review 2026-12-21: the seam's stop was the one stretch of a plan whose magnets
    were never checked against the envelope (retargets every 50 ms of 20 plans came to
    9.73 mm of it).  A reference at a pose on the envelope's 10 mm margin (the IK's
    solution for a seeded direction), zeta running at 0.05 m/s toward the patient: its
    stop would come to 9.2 mm, past the paths' own 0.5 mm tolerance, so the new target
    is refused with the words of a joining stop, and the stop itself is what it says."""
    from twin.fieldpath import PATH_CLEARANCE_TOL_M
    from twin.ik import clearance
    from twin.live import PlanningStart, SeamUnreachable, Stop

    r0 = np.array([0.17077998806956926, -2.924606970712743, 0.3094857930212486,
                   0.2070094255876238, -0.0881346191089672, -0.3233829488303757])  # fmt: skip
    v0 = np.array([0.0, 0.0, 0.0, 0.05, 0.0, -0.006497044549393617])
    margin = twin.cfg.envelope.magnet_clearance_m
    assert clearance(twin.cfg, r0.reshape(2, 3)).envelope_m[1] == pytest.approx(margin, abs=1e-6)
    with pytest.raises(SeamUnreachable, match="from the envelope") as exc:
        twin.planner.plan([0, 0, 1], start=PlanningStart(1.0, r0, v0))
    assert "stop, then choose the target again" in str(exc.value)
    # the stop it judged: the STOP's own from that state, nearer than the tolerance
    stop = Stop.plan(1.0, r0, v0, twin.a_max, twin.cfg.manipulator.zeta_phi_bound,
                     limits=(twin.soft_lo, twin.soft_hi))  # fmt: skip
    r = stop.sample(1.0 + np.linspace(0.0, stop.duration, 50))[0]
    gap = min(clearance(twin.cfg, q.reshape(2, 3)).envelope_m[1] for q in r)
    assert gap < margin - PATH_CLEARANCE_TOL_M
    # at rest there, nothing to join: planned
    assert twin.planner.seam_stop(PlanningStart(1.0, r0, np.zeros(6))) is None


def test_unreachable_plan_raises_with_what_reaches(twin):
    with pytest.raises(Unreachable) as exc:
        twin.plan_field([0.0, 1.0, 0.0], magnitude_T=0.1)  # 100 mT along y: > 83.7 mT reachable
    # the direction is what steers: the weaker choice that reaches it, not another direction
    assert exc.value.magnitude_T == pytest.approx(0.08) and exc.value.nearest is None
    assert "best 83.7 mT" in exc.value.reason and "80 mT reaches this direction" in exc.value.reason
    twin.start_plan(twin.plan_field([0.0, 1.0, 0.0], magnitude_T=exc.value.magnitude_T))


def test_velocity_jog_lasts_200_ms_unless_repeated(twin):
    twin.jog("left", "theta", velocity=0.2)
    _seconds(twin, 0.1)
    assert twin.snapshot()["joints"]["left"]["theta"]["velocity"] > 0.1
    _seconds(twin, 0.4)  # no repeat: it expired and decelerated
    th = twin.snapshot()["joints"]["left"]["theta"]
    assert abs(th["velocity"]) < 1e-3
    assert twin.mode == "ready"
    assert 0.02 < th["position"] < 0.2 * 0.2 + 0.02


def _jog_reference(jog: Jog, t: np.ndarray, twin: LiveTwin) -> tuple[np.ndarray, ...]:
    """The jog as written plainly in Python (the loop the compiled kernel replaced), with
    the zeta-phi bound from the config's own ZetaPhiBound.zeta_max."""
    zb = twin.cfg.manipulator.zeta_phi_bound
    dt, i = twin.period_s, jog.index
    m, j = divmod(i, 3)
    lo, hi, zone, zzone = twin.soft_lo[i], twin.soft_hi[i], twin.slow_zone[i], twin.slow_zone[0]
    r, rd, rdd = np.empty((t.size, 6)), np.zeros((t.size, 6)), np.zeros((t.size, 6))
    pos, v = jog.r.copy(), jog.v
    for k in range(t.size):
        target = jog.velocity if t[k] < jog.expires else 0.0
        x = pos[i]
        if target > 0:
            target = min(target, abs(jog.velocity) * max(hi - x, 0.0) / zone)
        elif target < 0:
            target = max(target, -abs(jog.velocity) * max(x - lo, 0.0) / zone)
        margin = zb.zeta_max(pos[3 * m + 2]) - pos[3 * m]
        if j == 0 and target > 0:
            target = min(target, max(margin, 0.0) / zzone * abs(target))
        elif j == 2 and margin < zzone and pos[3 * m + 2] * target > 0:
            target = target * max(margin, 0.0) / zzone
        dv = float(np.clip(target - v, -jog.a_max * dt, jog.a_max * dt))
        v += dv
        pos[i] = min(max(x + v * dt, lo), hi)
        r[k], rd[k, i], rdd[k, i] = pos, v, dv / dt
    return r, rd, rdd, v


def test_the_compiled_jog_is_the_plain_one(twin):
    """The jog kernel against the plain loop: random joints, speeds and starts, near the
    soft limits and near the zeta-phi bound, over blocks that end mid-ramp and expire."""
    rng = np.random.default_rng(7)
    zb = twin.cfg.manipulator.zeta_phi_bound
    n = twin.planner_ticks
    near = 0
    for case in range(300):
        i = int(rng.integers(6))
        pos = rng.uniform(twin.soft_lo, twin.soft_hi)
        m = i // 3
        if case % 3 == 0:  # zeta close under its bound (at this phi)
            pos[3 * m] = zb.zeta_max(pos[3 * m + 2]) - rng.uniform(0.0, 2 * twin.slow_zone[0])
        elif case % 3 == 1:  # close to a soft limit
            edge = twin.soft_hi[i] if rng.random() < 0.5 else twin.soft_lo[i]
            pos[i] = edge - np.sign(edge - pos[i]) * rng.uniform(0.0, 2 * twin.slow_zone[i])
            pos[i] = min(max(pos[i], twin.soft_lo[i]), twin.soft_hi[i])
        v_jog = float(rng.uniform(-1.0, 1.0) * twin.v_jog[i])
        t0 = float(rng.uniform(0, 5))
        jog = Jog(i, v_jog, t0 + float(rng.uniform(0, 0.05)), float(twin.a_max[i]), pos.copy(),
                  float(rng.uniform(-0.5, 0.5) * abs(v_jog)))  # fmt: skip
        plain = Jog(jog.index, jog.velocity, jog.expires, jog.a_max, jog.r.copy(), jog.v)
        for block in range(3):
            t = t0 + twin.period_s * np.arange(1 + block * n, 1 + (block + 1) * n)
            r, rd, rdd = jog.sample_with(t, twin)
            r0, rd0, rdd0, v0 = _jog_reference(plain, t, twin)
            plain.r, plain.v = r0[-1].copy(), v0
            np.testing.assert_allclose(r, r0, rtol=0, atol=1e-12)
            np.testing.assert_allclose(rd, rd0, rtol=0, atol=1e-12)
            np.testing.assert_allclose(rdd, rdd0, rtol=0, atol=1e-9)
            assert jog.v == pytest.approx(v0, abs=1e-12)
        near += int(case % 3 == 0 and i % 3 in (0, 2))
    assert near > 50  # the bound's branches were exercised


def test_stop_within_v_over_a_plus_detection(twin, suite_cfg):
    twin.move_joints(np.array([[0.1, 1.5, 0.5], [0.1, -1.5, -0.5]]))
    _seconds(twin, 0.5)
    v = np.abs(twin.ref_v)
    planned = twin.stop()
    bound = float(np.max(v / twin.a_max)) + suite_cfg.safety.stop_detection_s
    assert planned <= bound
    _seconds(twin, planned + 0.05)
    assert twin.mode in ("stopping", "stopped")
    assert np.max(np.abs(twin.sim.joint_velocities)) < 1e-2
    # "stopped" only once every joint is at rest, not when the reference is: the servo's
    # lag settles within the settle bound, without the "still moving" alarm
    t_end = twin.time_s + suite_cfg.safety.standstill_settle_max_s
    while twin.mode == "stopping" and twin.time_s < t_end:
        twin.advance(twin.planner_ticks)
    assert twin.mode == "stopped"
    v_rest = np.array(suite_cfg.safety.standstill_velocity)
    assert np.all(np.abs(twin.sim.joint_velocities).reshape(2, 3) < 2 * v_rest)
    assert not any("still moving" in a for a in twin.alarms)


def test_the_stop_under_way_says_how_long_it_has_left(twin):
    assert twin.stop_remaining_s() == 0.0
    twin.start_plan(twin.plan_field([0.0, 1.0, 1.0]))
    _seconds(twin, 0.4)
    planned = twin.stop(2)
    assert planned > 0.05
    assert twin.stop_remaining_s() == pytest.approx(planned, abs=1e-12)
    _seconds(twin, 0.05)
    assert twin.stop_remaining_s() == pytest.approx(planned - 0.05, abs=1e-9)
    _seconds(twin, planned)
    assert twin.stop_remaining_s() == 0.0


def test_stopped_is_reported_only_at_rest(twin, suite_cfg):
    """A STOP at speed: every snapshot that says "stopped" has the joints at rest."""
    twin.move_joints(np.array([[0.15, 2.0, 0.8], [0.15, -2.0, -0.8]]))
    _seconds(twin, 0.6)
    twin.stop()
    v_rest = np.array(suite_cfg.safety.standstill_velocity * 2)
    seen_stopping = False
    for _ in range(100):
        twin.advance(twin.planner_ticks)
        snap = twin.snapshot()
        v = np.array([[j["velocity"] for j in snap["joints"][m].values()] for m in snap["joints"]])
        if snap["mode"] == "stopping":
            seen_stopping = True
        else:
            assert snap["mode"] == "stopped"
            assert np.all(np.abs(v.reshape(6)) < v_rest)
            break
    assert seen_stopping and twin.mode == "stopped"
    # and it stays true: not a ringing joint caught at a zero crossing
    for _ in range(15):
        twin.advance(twin.planner_ticks)
        snap = twin.snapshot()
        v = np.array([[j["velocity"] for j in snap["joints"][m].values()] for m in snap["joints"]])
        assert np.all(np.abs(v.reshape(6)) < v_rest), v


def test_live_experiments_meet_the_spec(twin):
    """Issue #5: experiments on the live loop, under its supervision (paper Sec. IV specs)."""
    T = twin.start_experiment("step", "left", "phi", 3 * DEG)
    _seconds(twin, T + 0.05)
    m = twin.experiment_result()["metrics"]
    assert m["rise_time_s"] <= 0.100 and m["settling_time_s"] <= 0.300
    assert m["steady_state_error"] <= 0.75 * DEG
    T = twin.start_experiment("sine", "right", "theta", 90 * DEG, frequency=0.5, cycles=3)
    _seconds(twin, T + 0.05)
    res = twin.experiment_result()
    assert res["kind"] == "sine" and res["manipulator"] == "right"
    assert res["metrics"]["max_tracking_error"] <= 0.375 * DEG
    assert twin.mode == "ready"


def test_an_interrupted_experiment_records_no_more_and_never_reports_done(twin):
    """Safety review: after a STOP mid-experiment its joint's signals were kept at 2 kHz
    until the next experiment (330 MiB an hour), and after a reset (mode ready) the
    result came back "done", its metrics from the stop and the hold."""
    T = twin.start_experiment("step", "left", "phi", 5 * DEG)
    _seconds(twin, 0.2)
    assert T > 0.3
    twin.stop(2)
    _seconds(twin, 1.0)
    kept = sum(c.shape[1] for c in twin._experiment["chunks"])
    assert kept == 0  # the incomplete window dropped, nothing recorded after the STOP
    assert twin.experiment_result() is None and not twin.experiment_running
    twin.hold()
    assert twin.mode == "ready"
    _seconds(twin, 0.5)
    assert twin.experiment_result() is None  # never "done" from a stop and a hold
    T = twin.start_experiment("step", "left", "phi", 3 * DEG)  # the next one runs whole
    _seconds(twin, T + 0.05)
    res = twin.experiment_result()
    assert res is not None and res["metrics"]["rise_time_s"] <= 0.100
    assert res["samples"]["t_s"][-1] <= T + 1e-9  # its own window only


def test_an_experiment_whose_last_block_faults_is_not_done(twin):
    """Review: the block that completes the window is recorded before its checks run; a
    fault tripping inside it left a whole window with braked samples, reported done."""
    from servo import kernel as K

    T = twin.start_experiment("step", "left", "phi", 3 * DEG)
    n = int(round(T / twin.period_s))
    twin.advance(n - 10)
    twin.sim.set_fault(0, 1, K.FAULT_ENC_NAN, 0.0)
    twin.advance(20)
    assert twin.mode == "fault"
    assert twin._experiment["samples"] >= twin._experiment["commanded"].size
    assert twin.experiment_result() is None


def test_experiment_refuses_what_the_limits_forbid(twin):
    with pytest.raises(ValueError, match="limit"):
        twin.start_experiment("sine", "left", "phi", 80 * DEG, frequency=0.5)
    with pytest.raises(ValueError, match="soft limits"):
        twin.start_experiment("step", "left", "theta", 5.0)  # soft limits +-4.71 rad
    # the plain sine within phi's 12 rad/s^2 (11.86), its fade-in not (12.44): review
    a_max = twin.cfg.manipulator.joints["phi"].limits.acceleration_max
    amp = 0.99 * a_max / (2 * math.pi * 2.0) ** 2
    with pytest.raises(ValueError, match="faded in"):
        twin.start_experiment("sine", "left", "phi", amp, frequency=2.0)
    assert twin.mode != "moving"
    twin.start_experiment("sine", "left", "phi", 0.95 * amp, frequency=2.0)  # 1.05 x fits


@pytest.mark.parametrize(
    "start",
    [
        # 1e5 s of reference built on the loop's thread (safety review: 2e8 ticks, GBs)
        lambda t: t.start_experiment("sine", "left", "phi", 5 * DEG, frequency=0.001, cycles=100),
        lambda t: t.start_experiment("step", "left", "phi", 3 * DEG, duration=1e6),
        lambda t: t.start_identification("friction", "left", "phi", frequencies_hz=[1e-4]),
    ],
    ids=["sine", "step", "friction"],
)
def test_a_live_run_longer_than_its_bound_is_refused_before_it_is_built(twin, start):
    most = twin.cfg.safety.max_live_run_s
    with pytest.raises(ValueError, match=f"at most {most:g} s"):
        start(twin)
    assert twin.mode != "moving" and twin.snapshot()["mode"] != "moving"


def test_a_dead_ended_arc_is_refused_with_the_direction_it_reaches(twin):
    """The goal is reachable, but not continuously from where the magnets stand: the
    refusal carries the furthest direction along the arc, which then plans."""
    a, b = [0.8315, -0.1058, 0.5453], [0.0229, 0.878, -0.478]  # test_fieldpath.DEAD_END
    plan = twin.plan_field(a)
    twin.start_plan(plan)
    _seconds(twin, plan["duration_s"] + 0.3)
    twin.hold()
    with pytest.raises(Unreachable) as exc:
        twin.plan_field(b)
    assert "turns continuously only" in exc.value.reason
    assert exc.value.nearest is not None
    twin.start_plan(twin.plan_field(exc.value.nearest))
    assert twin.mode == "moving"


def test_the_pvt_path_is_scipys_cubic_hermite_spline_and_holds_at_its_ends():
    from scipy.interpolate import CubicHermiteSpline

    from twin.live import PVTPath

    rng = np.random.default_rng(3)
    T = 2.0 + np.concatenate([[0.0], np.cumsum(rng.uniform(0.005, 0.05, 30))])
    P, V = rng.normal(size=(T.size, 6)), rng.normal(size=(T.size, 6))
    V[-1] = 0.0
    path = PVTPath(T, P, V)
    t = np.arange(T[0] - 0.01, T[-1] + 0.01, 0.0005)
    r, rd, rdd = path.sample(t)
    ref = CubicHermiteSpline(T, P, V)
    inside = (t >= T[0]) & (t < T[-1])
    np.testing.assert_allclose(r[inside], ref(t[inside]), atol=1e-12, rtol=1e-12)
    np.testing.assert_allclose(rd[inside], ref(t[inside], 1), atol=1e-9, rtol=1e-10)
    before, after = t < T[0], t >= T[-1]
    np.testing.assert_array_equal(r[before], np.tile(P[0], (before.sum(), 1)))
    np.testing.assert_allclose(r[after], np.tile(P[-1], (after.sum(), 1)), atol=1e-12)
    assert not np.any(rd[after]) and not np.any(rdd[after])


def test_the_block_fill_is_the_sample_rearranged_bit_for_bit():
    """PVTPath.fill (the loop's compiled block) against PVTPath.sample at the same ticks:
    before the path's start, across it, past its end (at rest there), in the plan's own
    time an hour into a session."""
    from twin.live import PVTPath

    rng = np.random.default_rng(8)
    T = np.concatenate([[0.0], np.cumsum(rng.uniform(0.005, 0.05, 12))])
    P, V = rng.normal(size=(T.size, 6)), rng.normal(size=(T.size, 6))
    t0, Ts = 3600.0 + 0.0123, 0.0005
    path = PVTPath(T, P, V, t0)
    for start in (t0 - 0.01, t0 + 0.1, t0 + T[-1] - 0.007):
        out = np.full((40, 2, 3, 3), np.nan)
        path.fill(start, Ts, out)
        r, rd, rdd = path.sample(start + Ts * np.arange(1, 41))
        np.testing.assert_array_equal(out[:, :, :, 0].reshape(40, 6), r)
        np.testing.assert_array_equal(out[:, :, :, 1].reshape(40, 6), rd)
        np.testing.assert_array_equal(out[:, :, :, 2].reshape(40, 6), rdd)
    assert not np.any(out[-5:, :, :, 1:])  # past its end: at rest
    for wrong in (np.empty((40, 6, 3)), np.empty((40, 2, 3, 3))[:, :, :, ::-1]):
        with pytest.raises(ValueError, match="a block reference is"):
            path.fill(start, Ts, wrong)


def test_the_block_summary_is_what_the_log_says(twin):
    """block_summary_kernel (what the supervision reads of a block) against numpy over a
    real block's log, and a NaN in a position, a commanded torque or the plant state
    seen, each alone."""
    from servo import kernel as K
    from twin.live import block_summary_kernel

    twin.start_plan(twin.plan_field([0.0, 1.0, 1.0]))
    _seconds(twin, 0.3)
    log = twin.sim.run(twin.sim.hold_reference(40))
    raw = log.raw.copy()
    out = np.empty((4, 6))
    assert block_summary_kernel(raw, twin.sim.q.copy(), out)
    pos = log.position_motor.reshape(-1, 6)
    fe = (log.reference - log.position_motor).reshape(-1, 6)
    np.testing.assert_array_equal(out[0], np.abs(fe).max(axis=0))
    np.testing.assert_array_equal(out[1], pos.min(axis=0))
    np.testing.assert_array_equal(out[2], pos.max(axis=0))
    np.testing.assert_array_equal(out[3], fe[-1])
    for channel in (K.L_POS_MOTOR, K.L_TAU_CMD):
        bad = raw.copy()
        bad[17, 1, 2, channel] = np.nan
        assert not block_summary_kernel(bad, twin.sim.q.copy(), out)
    q = twin.sim.q.copy()
    q[0, 3] = np.inf
    assert not block_summary_kernel(raw, q, out)
    # an empty block: no error and an empty range, whatever the array held
    out[:] = np.nan
    assert block_summary_kernel(raw[:0], twin.sim.q.copy(), out)
    np.testing.assert_array_equal(out, [[0.0] * 6, [np.inf] * 6, [-np.inf] * 6, [0.0] * 6])


def test_the_recording_chunk_is_every_tick_of_the_blocks_in_the_contract_columns(twin):
    """recording_chunk (built from the blocks' logs at the chunk, not at every block)
    against the logs themselves: every CONTRACT column, in its order, every tick, the
    field of each block's refresh."""
    from app.recordings import COLUMNS

    logs, fields = [], []
    run = twin.sim.run

    def spy(ref, log_every=1):
        lg = run(ref, log_every)
        logs.append(lg)
        fields.append(twin.field_T.copy())
        return lg

    twin.sim.run = spy
    twin.recording_chunk()
    logs.clear()
    fields.clear()
    twin.start_plan(twin.plan_field([0.0, 1.0, 1.0]))
    _seconds(twin, 0.13)  # a block split at the end
    chunk = twin.recording_chunk()
    assert tuple(chunk) == COLUMNS
    np.testing.assert_array_equal(chunk["t_s"], np.concatenate([lg.t_s for lg in logs]))
    for m, name in enumerate(("left", "right")):
        for i, j in enumerate(("zeta", "theta", "phi")):
            for col in ("reference", "position_motor", "position_load", "torque_command_Nm",
                        "torque_motor_Nm"):  # fmt: skip
                want = np.concatenate([getattr(lg, col)[:, m, i] for lg in logs])
                np.testing.assert_array_equal(chunk[f"{name}.{j}.{col}"], want)
    want = np.concatenate([np.tile(f, (len(lg), 1)) for lg, f in zip(logs, fields, strict=True)])
    np.testing.assert_array_equal(np.stack([chunk[f"field_{a}_T"] for a in "xyz"], 1), want)
    assert twin.recording_chunk() == {}


def test_a_microsecond_seam_segment_keeps_its_shape_hours_into_a_session(twin):
    """Two joints of a seam stop coming to rest 1.3 us apart make a PVT segment that
    short, across which a third still runs at 1.5 rad/s.  Kept in the plan's own time
    (PVTPath.t0), the cubic there is the stop's constant deceleration an hour into a
    session (measured: within 2e-6 rad/s^2); in absolute times the segment's length is
    off by an ulp of 3600 s, which bent it by 0.18 rad/s^2 (measured)."""
    from twin.live import PVTPath, Stop

    v0 = np.array([0.1, 2.0, -1.5, 0.0, 0.0, 0.0])
    t_stop = np.array([0.02, 0.02 + 1.3e-6, 0.05, 0.0, 0.0, 0.0])
    decel = np.divide(np.abs(v0), t_stop, out=np.zeros(6), where=t_stop > 0)
    r0 = np.zeros(6)
    T0 = 3600.0 + 0.1234567
    st = Stop(T0, r0, v0, float(t_stop.max()), decel)
    seam_t = st.breakpoints()
    assert np.min(np.diff(seam_t)) == pytest.approx(1.3e-6, rel=1e-6)
    r_k, v_k, _ = Stop(0.0, r0, v0, st.duration, decel).sample(seam_t)
    path = PVTPath(seam_t, r_k, v_k, T0)
    # ticks across the stop and three inside the short segment
    t = np.concatenate([T0 + np.linspace(0.0, st.duration - 2e-6, 200),
                        T0 + 0.02 + np.array([0.3e-6, 0.65e-6, 1.0e-6])])  # fmt: skip
    t.sort()
    r, rd, rdd = path.sample(t)
    r_st, rd_st, rdd_st = st.sample(t)
    np.testing.assert_allclose(r, r_st, atol=1e-12)
    np.testing.assert_allclose(rd, rd_st, atol=1e-9)
    np.testing.assert_allclose(rdd, rdd_st, atol=0.01)


def test_the_compiled_coupling_refresh_keeps_the_surrogate_to_the_full_model(suite_cfg):
    """twin.live.coupling_refresh_kernel against the model it refreshes from: the value
    taken where the joints left T0_RADIUS, the Jacobian where they left J_RADIUS or it
    aged, nothing inside; at each refresh the simulator's surrogate equals the full
    magnet-magnet torques there, and the field is the target's (twin.magnetics)."""
    from servo.sim import simulator_for
    from twin.live import MagneticCoupling
    from twin.magnetics import field_at, joint_torques

    sim = simulator_for(suite_cfg, mode="ctc", joints=np.zeros((2, 3)))
    c = MagneticCoupling(suite_cfg, sim)
    assert c.q_jac is None and c.q_lin is None
    point = np.asarray(suite_cfg.target.point_m)

    def at(q, time_s=0.0, force=False):
        sim.q[:, :3] = q
        sim.time_s = time_s
        return c.refresh(force)

    q = np.array([[0.02, 0.1, -0.1], [0.01, -0.2, 0.15]])
    assert at(q) == 2  # first: value and Jacobian
    np.testing.assert_allclose(sim.tm0, joint_torques(suite_cfg, q), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(c.field_T, field_at(suite_cfg, q, point[None])[0], rtol=1e-9)
    np.testing.assert_allclose(c.q_jac, q.reshape(6))
    jac = sim.jac.copy()
    step = 1e-3
    dq = np.zeros((2, 3))
    dq[1, 2] = step
    numeric = (joint_torques(suite_cfg, q + dq) - joint_torques(suite_cfg, q - dq)) / (2 * step)
    np.testing.assert_allclose(jac[:, :, 5], numeric, rtol=1e-3, atol=1e-2)

    inside = q + 0.5 * MagneticCoupling.T0_RADIUS.reshape(2, 3)
    assert at(inside, 0.1) == 0  # within the value's radius: the surrogate stands
    np.testing.assert_allclose(sim.q_lin, q.reshape(6))
    np.testing.assert_allclose(c.field_T, field_at(suite_cfg, inside, point[None])[0], rtol=1e-9)

    beyond = q.copy()
    beyond[0, 1] += 2 * MagneticCoupling.T0_RADIUS[1]
    assert at(beyond, 0.2) == 1  # the value again, at the same Jacobian
    np.testing.assert_allclose(sim.tm0, joint_torques(suite_cfg, beyond), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(sim.jac, jac)
    np.testing.assert_allclose(c.q_jac, q.reshape(6))

    assert at(beyond, 0.2 + MagneticCoupling.MAX_AGE_S) == 2  # an old Jacobian
    far = beyond.copy()
    far[1, 0] += 2 * MagneticCoupling.J_RADIUS[3]
    assert at(far, 1.3) == 2
    assert at(far, 1.35, force=True) == 2
    before = (sim.tm0.copy(), c.field_T)
    assert at(np.full((2, 3), np.nan), 1.4) == 0  # non-finite joints: nothing changes
    np.testing.assert_array_equal(sim.tm0, before[0])
    np.testing.assert_array_equal(c.field_T, before[1])


def test_a_stop_where_the_path_rides_the_bound_stops_on_the_path(suite_cfg):
    """The tangent stop of a path riding the zeta-phi bound down at speed (zeta on the
    bound, phi at 2.5 rad/s and decelerating) leaves the bound by millimetres, however
    zeta and phi brake: the bound curves down faster than any braking zeta follows.  The
    stop then keeps to the path (twin.live.PathStop): the bound as the path keeps it, the
    accelerations within their limits, and the manipulators at rest at its end."""
    from servo.pvt import ZetaPhiConstraint
    from twin.live import PathStop, PVTPath, Stop

    bound = suite_cfg.manipulator.zeta_phi_bound
    zc = ZetaPhiConstraint(bound, 0, 2)
    k = bound.drop / (1.0 - math.cos(bound.phi_ref))
    start = np.array([[float(zc.zeta_max(np.array([0.0]))[0]) - 2e-5, 0.0, 0.0], [0.0] * 3])
    t = LiveTwin(suite_cfg, joints=start)
    t.advance(t.planner_ticks)
    # phi: 12 rad/s^2 for 0.22 s, then -6 rad/s^2 to rest; zeta 20 um under the bound
    s = np.linspace(0.0, 0.66, 133)
    s1 = np.minimum(s, 0.22)
    s2 = np.maximum(s - 0.22, 0.0)
    phi = 6.0 * s1**2 + 2.64 * s2 - 3.0 * s2**2
    dphi = np.where(s < 0.22, 12.0 * s, 2.64 - 6.0 * s2)
    pos = np.tile(t.ref_r, (s.size, 1))
    vel = np.zeros((s.size, 6))
    pos[:, 2], vel[:, 2] = phi, dphi
    pos[:, 0] = zc.zeta_max(phi) - 2e-5
    vel[:, 0] = -k * np.sin(phi) * dphi
    path = PVTPath(s, pos, vel, t0=t.time_s)
    t.motion, t.mode = path, "moving"
    while t.ref_r[2] < 0.3:
        t.advance(1)
    r0, v0 = t.ref_r.copy(), t.ref_v.copy()
    assert v0[2] > 2.5 and v0[0] < -0.08, (v0, t.alarms)
    tangent = Stop.plan(t.time_s, r0, v0, t.a_max, bound, limits=(t.soft_lo, t.soft_hi))
    r, _, _ = tangent.sample(tangent.t0 + np.linspace(0, tangent.duration, 400))
    assert np.max(r[:, 0] - zc.zeta_max(r[:, 2])) > 1e-3  # what the tangent stop does

    t.stop()
    st = t.motion
    assert isinstance(st, PathStop)
    tau = st.t0 + np.linspace(0.0, st.duration, 2001)
    r, rd, rdd = st.sample(tau)
    np.testing.assert_allclose(r[0], r0, atol=1e-12)
    np.testing.assert_allclose(rd[0], v0, atol=1e-9)
    assert np.max(r[:, 0] - zc.zeta_max(r[:, 2])) < 0.0  # the path's 20 um margin kept
    assert np.all(np.abs(rdd) <= t.a_max * (1 + 1e-9))
    np.testing.assert_allclose(rd[-1], 0.0, atol=1e-12)
    # the time-optimal braking along the path: within 5 % of |v| / a_max here
    assert st.duration <= 1.05 * float(np.max(np.abs(v0) / t.a_max)) + 0.002, st.duration
    _seconds(t, 0.02)
    assert t.stop() == pytest.approx(st.t0 + st.duration - t.time_s)  # a second STOP
    assert t.motion is st  # the path stop stands (a new one would be the tangent's)
    t.fault("loop lag 0.150 s exceeds 0.100 s")  # and a fault during it: category 1
    assert t.motion is st and t.fault_stopping
    _seconds(t, st.duration + 0.5)
    assert t.mode == "fault" and not t.fault_stopping, t.alarms  # braked at its end


@pytest.mark.parametrize("second", ["torque_limit", "encoder_freeze"])
def test_a_second_fault_during_a_fault_stop_brakes_at_once(suite_cfg, second):
    """A category-1 fault stop is a controlled stop under servo: a second fault during it
    (a joint at its torque limit falling behind, an encoder frozen) brakes at once, as it
    would have alone, rather than when the stop's reference ends."""
    from servo import kernel as K
    from twin.faults import MOVE_GOAL

    t = LiveTwin(suite_cfg)
    t.move_joints(MOVE_GOAL)
    _seconds(t, 0.6)
    t.fault("loop lag 0.150 s exceeds 0.100 s")  # as the supervisor's lag fault
    assert t.fault_stopping and t.escalation is None
    code, value = (K.FAULT_AMP_SAT, 1.0) if second == "torque_limit" else (K.FAULT_ENC_FREEZE, 0.0)
    t.sim.set_fault(0, 2, code, value)
    t0, worst, braked = t.time_s, 0.0, None
    while t.time_s - t0 < 0.5 and braked is None:
        t.advance(t.planner_ticks)
        worst = max(worst, abs(t._last["following_error"][2]))
        if np.all(t.sim.modes == K.BRAKE):
            braked = t.time_s - t0
    assert braked is not None and braked <= 0.1, braked  # the stop alone runs ~0.3 s
    assert worst < t.fe_max[2]
    assert t.escalation is not None and "left phi" in t.escalation
    assert any("(during the fault stop)" in a for a in t.alarms), t.alarms
    assert t.fault_reason == "loop lag 0.150 s exceeds 0.100 s"  # the first cause stands


@pytest.mark.parametrize("spoil", ["nan", "limit", "bound", "times"])
def test_start_plan_refuses_a_plan_that_breaks_what_the_planner_keeps(twin, spoil):
    """Safety review: start_plan trusted its plan whole (a NaN passed the staleness check
    as max(nan, x) is x).  The last look: finite, ascending, within the soft limits and
    the zeta-phi bound; refused as ValueError (the supervisor's 422 ``limit``)."""
    plan = twin.plan_field([0.0, 1.0, 1.0])
    joints = np.asarray(plan["joints"], float).reshape(-1, 6)
    times = np.asarray(plan["times_s"], float)
    k = joints.shape[0] // 2
    if spoil == "nan":
        joints[k, 4] = np.nan
    elif spoil == "limit":
        joints[k, 1] = twin.soft_hi[1] + 1e-3
    elif spoil == "bound":
        joints[k, 2] = 0.5
        joints[k, 0] = twin.cfg.manipulator.zeta_phi_bound.zeta_max(0.5) + 1e-4
    else:
        times[k] = times[k - 1]
    bad = {**plan, "joints": joints.tolist(), "times_s": times.tolist()}
    before = type(twin.motion)
    with pytest.raises(ValueError, match="refused|soft limit|zeta-phi bound") as e:
        twin.start_plan(bad)
    assert not getattr(e.value, "stale", False)
    assert type(twin.motion) is before and twin.mode != "moving"
    twin.start_plan(plan)  # the plan as made starts
    assert twin.mode == "moving"


def test_a_following_error_fault_stop_is_not_its_own_second_fault(suite_cfg):
    """Review: the error that faulted a category-1 stop still stands in the next block;
    taken as a second fault it braked at once, so the following error's controlled stop
    never ran.  During the stop it escalates only past twice its bound."""
    from twin.faults import MOVE_GOAL

    t = LiveTwin(suite_cfg)
    t.move_joints(MOVE_GOAL)
    _seconds(t, 0.6)
    fe = np.abs(t._last["following_error"])
    t.fe_max = np.maximum(0.9 * fe, 1e-9)  # as if the error had just passed its bound
    t.advance(t.planner_ticks)
    assert t.mode == "fault" and "following error" in (t.fault_reason or "")
    assert t.fault_stopping
    for _ in range(5):
        t.advance(t.planner_ticks)
    assert t.escalation is None, t.escalation


def test_the_kernel_ab_tool_refuses_a_missing_file(tmp_path, capsys):
    """twin.kernel_ab (docs/benchmarks.md's A/B timing): a kernel file that is not there
    is one line on stderr and exit 2, before anything compiles."""
    from twin.kernel_ab import main

    assert main([str(tmp_path / "no_kernel.py")]) == 2
    assert "existing kernel file" in capsys.readouterr().err


def test_a_torque_command_that_is_not_a_number_trips_the_drives(twin):
    """Review of the kernel's arithmetic (no division checks): a NaN in a servo's state
    gave zero torque with no word, the following error left to notice it.  Now the drive
    trips at once: every axis brakes and the alarm names the manipulator (the computed
    torque couples its three joints through M(q)).  An infinite command is not clipped
    to the peak torque either."""
    from servo import kernel as K

    twin.advance(10)
    assert twin.mode == "ready"
    twin.sim.cstate[1, 2, K.S_W1] = np.nan  # right phi's C(z) state
    twin.advance(20)
    assert twin.mode == "fault"
    reason = twin.fault_reason or ""
    assert "servo of the right manipulator computed a torque that is not a number" in reason
    assert (twin.sim.modes == K.BRAKE).all()


def test_an_infinite_torque_command_trips_instead_of_the_peak(suite_cfg):
    """Review: +-inf was clipped to the peak torque before the finiteness check."""
    from servo import kernel as K
    from servo.sim import simulator_for

    sim = simulator_for(suite_cfg, mode="torque")
    ref = sim.hold_reference(4)
    ref[:, 0, 1, 0] = np.inf  # left theta, a torque reference
    sim.run(ref, log_every=0)
    st = sim.take_status()
    assert st[0, 1] & K.ST_CMD_INVALID and not st[0, 1] & K.ST_AMP_SATURATED
    assert (sim.modes == K.BRAKE).all()


def test_the_live_twin_through_the_plant_boundary_is_the_embedded_one(suite_cfg):
    """MNS_PLANT=boundary: the live loop's servo drives the twin's plant tick by tick
    through servo.plant's boundary; a move, a STOP and a new move give the embedded
    (fused) twin's states and telemetry exactly."""
    twins = [LiveTwin(suite_cfg), LiveTwin(suite_cfg, plant="boundary")]
    assert twins[0].sim.plant is None and twins[1].sim.plant is not None
    for t in twins:
        t.advance(t.planner_ticks)
        t.hold()
        t.move_joints(np.array([[0.1, 1.0, 0.4], [0.1, -1.0, -0.4]]))
        _seconds(t, 0.4)
        t.stop()
        _seconds(t, 0.5)
        t.hold()
        t.move_joints(np.array([[0.08, 0.5, 0.2], [0.08, -0.5, -0.2]]))
        _seconds(t, 0.3)
    a, b = twins
    assert np.array_equal(a.sim.q, b.sim.q) and np.array_equal(a.sim.qd, b.sim.qd)
    sa, sb = a.snapshot(), b.snapshot()
    assert sa == sb
    assert np.abs(a.sim.qd).max() > 0.1  # it was moving


def test_an_unknown_plant_is_refused_with_its_name(suite_cfg):
    with pytest.raises(ValueError, match="'module:factory'; got 'drives'"):
        LiveTwin(suite_cfg, plant="drives")
    with pytest.raises(ValueError, match="cannot be loaded"):
        LiveTwin(suite_cfg, plant="no_such_module_x:connect")
    # a factory that fails (a drive that does not answer) or gives something else
    with pytest.raises(ValueError, match="its factory failed: object of type 'Simulator'"):
        LiveTwin(suite_cfg, plant="builtins:len")
    with pytest.raises(ValueError, match="a plant needs sense, actuate"):
        LiveTwin(suite_cfg, plant="builtins:repr")


def test_drive_faults_are_the_twins_only(suite_cfg):
    t = LiveTwin(suite_cfg, plant="boundary")  # the twin's plant: its drives can fault
    assert t.inject_drive_fault("clear")["drive"] == "clear"
    t.sim.plant = type("Drives", (), {})()  # type: ignore[assignment]  # another machine's
    with pytest.raises(ValueError, match="no twin drive to fault"):
        t.inject_drive_fault("clear")
