"""Field rotation plan (issue 4 item 3)."""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
import pytest

from twin.config import DEFAULT_SUITE, load_suite
from twin.fieldpath import check_path, plan_rotation, sample, time_within_bound
from twin.ik import solve
from twin.magnetics import field_at, magnets, to_magpylib
from twin.survey import preset_pairs


@pytest.fixture(scope="module")
def cfg():
    return load_suite(DEFAULT_SUITE)


@pytest.fixture(scope="module")
def rotation90(cfg):
    start = solve(cfg, [0, 1, 0])
    assert start.success
    return plan_rotation(cfg, start.joints, [0, 0, 1])


def test_90_degree_rotation_keeps_the_field(cfg, rotation90):
    p = rotation90
    assert p.success and p.arc, p.reason
    assert 0 < p.duration_s < 5.0  # measured 0.79 s (docs/magnetics.md)
    c = check_path(cfg, p)  # every servo sample (0.5 ms)
    assert len(c.t_s) >= p.duration_s / cfg.servo.period_s
    assert c.min_field_T >= cfg.target.min_field_during_rotation_T  # 60 mT
    assert c.max_off_arc_rad <= cfg.target.direction_tolerance_rad  # never outside the arc
    assert c.max_velocity_ratio <= 1.0 + 1e-9 and c.max_acceleration_ratio <= 1.0 + 1e-9
    # the kernel's field at the samples against magpylib at a subset of them
    t, q, _, _ = sample(p.times_s, p.joints, p.velocities, cfg.servo.period_s)
    for i in range(0, len(t), max(1, len(t) // 25)):
        B = magpy.getB(to_magpylib(magnets(cfg, q[i])), p.goal.point_m, sumup=True)
        np.testing.assert_allclose(B, c.field_T[i], rtol=1e-9, atol=1e-12)


def test_pvt_waypoints_are_consistent(cfg, rotation90):
    p = rotation90
    assert np.all(np.diff(p.times_s) > 0)
    np.testing.assert_allclose(p.velocities[0], 0, atol=1e-15)
    np.testing.assert_allclose(p.velocities[-1], 0, atol=1e-15)
    np.testing.assert_allclose(p.joints[-1], p.goal.joints)
    # the goal field is the request, within the IK tolerances
    b = p.fields_T[-1]
    assert math.acos(b[2] / np.linalg.norm(b)) <= cfg.target.direction_tolerance_rad
    # waypoints 1 deg apart: joint steps small (continuity)
    assert np.max(np.abs(np.diff(p.joints, axis=0))[..., 1:]) < math.radians(3)


def test_half_turn_and_direct_move(cfg):
    start = solve(cfg, [0, 1, 0])
    p = plan_rotation(cfg, start.joints, [0, -1, 0])
    assert p.success, p.reason
    c = check_path(cfg, p)
    assert c.min_field_T >= cfg.target.min_field_during_rotation_T
    assert c.max_off_arc_rad <= cfg.target.direction_tolerance_rad
    # from home the two magnets cancel at the target: no direction to turn from
    h = plan_rotation(cfg, np.zeros((2, 3)), [1, 0, 0])
    assert not h.arc and "direct move" in h.reason and h.duration_s > 0


def test_random_plans_keep_the_zeta_phi_bound_and_soft_limits_mid_move(cfg):
    """Requirement (vi) between the waypoints too: the IK puts zeta on the bound when the
    field needs it, and the cubic between two such waypoints bulged past it (up to 26 um
    in 10 of 26 plans of this chain before the path lowered them)."""
    rng = np.random.default_rng(1)
    q = np.zeros((2, 3))
    checked = 0
    for _ in range(12):
        d = rng.normal(size=3)
        p = plan_rotation(cfg, q, d / np.linalg.norm(d))
        if not p.success:
            continue
        c = check_path(cfg, p)
        assert c.zeta_bound_excess_m <= 1e-9, (d, c.zeta_bound_excess_m)
        assert c.soft_limit_excess <= 1e-9, (d, c.soft_limit_excess)
        assert c.max_velocity_ratio <= 1.0 + 1e-9 and c.max_acceleration_ratio <= 1.0 + 1e-9
        np.testing.assert_allclose(p.joints[-1], p.goal.joints)  # the goal is the IK's
        q = p.joints[-1]
        checked += 1
    assert checked >= 6


def test_every_preset_to_preset_turn_is_planned(cfg):
    """The console's presets, each reached from home, then every other from there: no
    turn refused.  With Theta's soft limits at +-180 deg 6 of the 90 were (head to
    posterior among them): the right magnet stands half a turn from the left when the
    field is near head or feet, and a turn about the magnets' axis crossed its wrap."""
    r = preset_pairs(cfg)
    assert r["turns"] == 90 and r["refused"] == 0, r["which"]


# from home to A, then toward B: the arc dead-ends after 95 of its 110 deg (seeded search
# of 100 random pairs, 2 such with +-270 deg Theta)
DEAD_END = ([0.8315, -0.1058, 0.5453], [0.0229, 0.878, -0.478])


def test_a_dead_ended_arc_says_how_far_and_offers_what_it_reaches(cfg):
    a, b = DEAD_END
    start = plan_rotation(cfg, np.zeros((2, 3)), a).joints[-1]
    p = plan_rotation(cfg, start, b)
    assert not p.success and solve(cfg, b, current=start).success  # reachable, not from here
    assert p.reason.startswith("the field turns continuously only ")
    assert "at its soft limit" in p.reason or "on the zeta-phi bound" in p.reason, p.reason
    r = p.reachable_direction
    assert r is not None and np.linalg.norm(r) == pytest.approx(1.0)
    # on the same arc, short of the goal, and a plan from the same joints reaches it
    b1 = np.asarray(b) / np.linalg.norm(b)
    b0 = p.fields_T[0] / np.linalg.norm(p.fields_T[0])
    assert abs(np.linalg.det(np.stack([b0, b1, r]))) < 1e-9
    assert r @ b1 < 1.0 - 1e-6
    offered = plan_rotation(cfg, start, r)
    assert offered.success, offered.reason
    assert plan_rotation(cfg, start, b, offer=False).reachable_direction is None


def test_a_goal_out_of_reach_at_its_magnitude_offers_the_weaker_choice(cfg):
    start = solve(cfg, [1, 0, 0]).joints
    p = plan_rotation(cfg, start, [0, 1, 0], magnitude_T=0.1)  # at most 83.7 mT along y
    assert not p.success and p.reachable_magnitude_T == pytest.approx(0.08)
    assert p.goal.nearest_feasible_direction is None  # no direction search: it reaches
    assert plan_rotation(cfg, start, [0, 1, 0], magnitude_T=p.reachable_magnitude_T).success
    assert (
        plan_rotation(cfg, start, [0, 1, 0], magnitude_T=0.1, offer=False).reachable_magnitude_T
        is None
    )


def test_lowering_converges_beside_an_end_on_the_bound(cfg):
    """Left zeta on the zeta-phi bound at every waypoint, from a start that is on it too
    (and fixed): the first segment's bulge shrank only in proportion to each lowering,
    and 12 plain passes left 13 nm (measured); doubling a repeated lowering ends within
    the 1 nm the function counts as rounding."""
    zb = cfg.manipulator.zeta_phi_bound
    ph = np.linspace(0.5, 0.9, 20)
    Q = np.zeros((20, 2, 3))
    Q[:, 0, 2] = ph
    Q[:, 0, 0] = [zb.zeta_max(float(p)) for p in ph]
    Q[:, 0, 1] = np.linspace(0.0, 0.5, 20)
    Q[:, 1] = [0.1, 0.2, 0.1]
    t, V, q, excess = time_within_bound(cfg, Q)
    assert excess <= 1e-9
    np.testing.assert_array_equal(q[[0, -1]], Q[[0, -1]])  # the ends stay
    assert np.all(q[:, :, 0] <= Q[:, :, 0])  # zeta only lowered


def test_the_surveyed_presets_are_the_consoles(repo_root):
    """twin.survey's presets (the preset-to-preset figure) are the console's buttons."""
    import re

    from twin.survey import PRESETS

    js = (repo_root / "static" / "js" / "console.js").read_text()
    axial = re.search(r"const AXIAL = \{(.*?)\};", js, re.S)
    assert axial is not None
    pairs = re.findall(r'"?([a-z-]+)"?: \[(-?\d), (-?\d), (-?\d)\]', axial.group(1))
    got = {k: tuple(int(v) for v in xyz) for k, *xyz in pairs}
    assert 'if (name === "head") return [0, 0, 1]' in js
    assert 'if (name === "feet") return [0, 0, -1]' in js
    assert got | {"head": (0, 0, 1), "feet": (0, 0, -1)} == PRESETS


def test_sample_is_the_cubic_hermite_spline_of_scipy():
    """The compiled interpolation against scipy.interpolate.CubicHermiteSpline through
    the same PVT points (uneven times, the last sample clipped to the end)."""
    from scipy.interpolate import CubicHermiteSpline

    rng = np.random.default_rng(11)
    T = np.concatenate([[0.0], np.cumsum(rng.uniform(0.003, 0.08, 24))])
    Q = rng.normal(size=(T.size, 2, 3))
    V = rng.normal(size=(T.size, 2, 3))
    dt = 0.0005
    t, q, qd, qdd = sample(T, Q, V, dt)
    assert t[0] == 0.0 and t[-1] == T[-1] and np.all(np.diff(t) > 0)
    ref = CubicHermiteSpline(T, Q.reshape(T.size, 6), V.reshape(T.size, 6))
    np.testing.assert_allclose(q.reshape(-1, 6), ref(t), atol=1e-12, rtol=1e-12)
    np.testing.assert_allclose(qd.reshape(-1, 6), ref(t, 1), atol=1e-9, rtol=1e-10)
    # the second derivative jumps at the knots: compare away from them
    away = np.min(np.abs(t[:, None] - T[None, :]), axis=1) > 1e-9
    np.testing.assert_allclose(qdd.reshape(-1, 6)[away], ref(t[away], 2), atol=1e-6, rtol=1e-8)


def test_a_goal_below_the_rotation_minimum_is_refused(cfg):
    """Review: a 30 mT goal took the turning field down to 30 mT (issue #4: never below
    60 mT while it turns); it is refused, nothing planned."""
    start = plan_rotation(cfg, np.zeros((2, 3)), [0.0, 1.0, 0.0])
    p = plan_rotation(cfg, start.joints[-1], [0.0, 0.0, 1.0], 0.03)
    assert not p.success and "below the 60 mT" in p.reason, p.reason
    assert p.duration_s == 0.0 and len(p.joints) == 1


def _clearance_along(cfg, p, dt=0.005):  # type: ignore[no-untyped-def]
    from twin.ik import clearance

    _, qs, _, _ = sample(p.times_s, p.joints, p.velocities, dt)
    return min(float(min(clearance(cfg, q).envelope_m)) for q in qs)


def test_a_weak_start_field_is_raised_along_its_direction_before_it_turns(cfg):
    """Review: from a start under 60 mT the plan was a straight joint move, unchecked:
    from 59 mT along +y to -y the field passed through zero and reversed, and another such
    move came 4.2 mm from the patient envelope (10 mm required).  Now the field is first
    raised along its own direction, then turned; the straight move, where it is still
    made (no start direction, at home), is checked for the clearances along it."""
    from twin.survey import random_directions

    s59 = solve(cfg, [0.0, 1.0, 0.0], 0.059)
    assert s59.success
    p = plan_rotation(cfg, s59.joints, [0.0, -1.0, 0.0])
    assert p.success and "first raised along its direction" in p.reason, p.reason
    c = check_path(cfg, p)
    assert c.min_field_T >= 0.059 * 0.98, c.min_field_T  # never through zero
    assert c.max_off_arc_rad < math.radians(1.0), math.degrees(c.max_off_arc_rad)
    # the reviewer's envelope case: a 59 mT start, its straight move not clear
    D = random_directions(60, 21)
    s = solve(cfg, D[16], 0.059)
    direct = plan_rotation(cfg, s.joints, D[46], ramp=False)
    assert not direct.success and "from the envelope" in direct.reason, direct.reason
    p = plan_rotation(cfg, s.joints, D[46])
    assert p.success, p.reason
    assert _clearance_along(cfg, p) > cfg.envelope.magnet_clearance_m - 0.5e-3


def _field_after_reaching_the_minimum(cfg, p):  # type: ignore[no-untyped-def]
    """|B| at every servo sample from the first at the minimum on (T), and the last."""
    c = check_path(cfg, p)
    m = np.linalg.norm(c.field_T, axis=1)
    bmin = cfg.target.min_field_during_rotation_T
    i = int(np.argmax(m >= bmin * (1.0 - 1e-9)))
    assert m[i] >= bmin * (1.0 - 1e-9)
    return m[i:], c


def _assert_on_the_arc_over_the_floor(cfg, p):  # type: ignore[no-untyped-def]
    assert p.success and p.arc, p.reason
    m, c = _field_after_reaching_the_minimum(cfg, p)
    # the floor, or the goal's own |B| (the IK lands it to ~1e-8) where that is under it
    floor = min(cfg.target.min_field_during_rotation_T, float(m[-1]))
    assert float(np.min(m)) >= floor * (1.0 - 1e-9), (np.min(m), floor)
    assert c.max_off_arc_rad <= cfg.target.direction_tolerance_rad, math.degrees(c.max_off_arc_rad)


def test_a_ramp_to_a_goal_just_over_the_minimum_keeps_the_floor_and_the_arc(cfg):
    """Review (HAZARD): from 30 mT to a 60 mT goal the ramp was aimed at exactly 60 mT,
    its last waypoint landed at 0.05999999999999994 T, the turn from there took the
    direct joint move (arc False) and the ramp-and-turn reported success, arc True:
    the field went down to 23.5 mT and 23.9 deg off the arc."""
    r = solve(cfg, [0.0187, 0.7429, 0.6691], 0.03)
    assert r.success
    p = plan_rotation(cfg, r.joints, [-0.6443, -0.3762, -0.6659], 0.06)
    assert "first raised along its direction" in p.reason, p.reason
    _assert_on_the_arc_over_the_floor(cfg, p)


def test_a_start_solved_at_the_minimum_a_rounding_under_it_turns_along_the_arc(cfg):
    """Review: a start solved at 60 mT landed at 0.059999999999987265 T; compared exactly
    it was "below the minimum", and the plan went 24.7 mT and 51.8 deg off the arc."""
    d0 = [0.018681436816318283, 0.742906754880426, 0.669134184952101]
    d1 = [-0.6442915638816851, -0.3762033705437209, -0.6658523895747738]
    r = solve(cfg, d0, 0.06)
    assert r.success and 0.06 * (1 - 1e-9) < r.magnitude_T < 0.06
    p = plan_rotation(cfg, r.joints, d1, 0.06)
    _assert_on_the_arc_over_the_floor(cfg, p)
    assert "raised" not in p.reason  # the start is at the minimum: the turn itself


def test_a_path_whose_field_dips_or_leaves_the_arc_is_refused(cfg, monkeypatch):
    """The plan checks its own path with the model before it says "ok": waypoints that
    land under the minimum (here every turn waypoint solved 5 % weaker), or directions
    that leave the great circle (here a 5 deg bump), are refused, not reported planned."""
    import twin.fieldpath as fp

    start = solve(cfg, [0.0, 1.0, 0.0], 0.062)
    real_solve = fp.solve

    def weaker(cfg_, d, mag=None, *a, **k):  # type: ignore[no-untyped-def]
        # the waypoints between the ends, not the goal's own solve nor the last one (a
        # goal landed under the minimum is refused before the path is checked)
        if k.get("restarts") is False and not np.allclose(d, [0.0, 0.0, 1.0]):
            mag = 0.95 * mag
        return real_solve(cfg_, d, mag, *a, **k)

    with monkeypatch.context() as m:
        m.setattr(fp, "solve", weaker)
        p = plan_rotation(cfg, start.joints, [0.0, 0.0, 1.0], 0.062)
    assert not p.success and "the field would drop to" in p.reason, p.reason
    with monkeypatch.context() as m:  # every waypoint weaker: the goal lands under it
        m.setattr(fp, "solve", lambda c, d, mag=None, *a, **k: real_solve(
            c, d, 0.95 * mag if k.get("restarts") is False else mag, *a, **k))  # fmt: skip
        p = plan_rotation(cfg, start.joints, [0.0, 0.0, 1.0], 0.062)
    assert not p.success and "the goal's field here is only" in p.reason, p.reason

    bumped = _bumped_off_the_arc(fp._slerp)

    with monkeypatch.context() as m:
        m.setattr(fp, "_slerp", bumped)
        p = plan_rotation(cfg, start.joints, [0.0, 0.0, 1.0], 0.062)
    assert not p.success and "leave the arc" in p.reason, p.reason


def _offset_grid_peaks(cfg, p, phases=10):  # type: ignore[no-untyped-def]
    """Largest |qd| / v_max and |qdd| / a_max of the path's cubic sampled at the servo
    period from several phases (the live twin's seam stop shifts the ticks)."""
    from servo.pvt import hermite_kernel
    from twin.fieldpath import _limits

    vmax, amax = _limits(cfg)
    T = p.times_s
    Q = p.joints.reshape(len(T), 6).copy()
    V = p.velocities.reshape(len(T), 6).copy()
    dt = cfg.servo.period_s
    rv = ra = 0.0
    for off in np.linspace(0.0, dt, phases + 1)[:-1]:
        t = np.arange(off, T[-1], dt)
        r, rd, rdd = (np.empty((t.size, 6)) for _ in range(3))
        hermite_kernel(T, Q, V, t, r, rd, rdd)
        rv = max(rv, float(np.max(np.abs(rd) / vmax)))
        ra = max(ra, float(np.max(np.abs(rdd) / amax)))
    return rv, ra


def test_accelerations_keep_the_limits_at_every_phase_of_the_servo_grid(cfg):
    """Review: the stretch checked the cubic on the servo grid from t = 0 only; its
    acceleration peaks at the waypoint times, off that grid, and at other phases (the
    live twin puts a seam stop first) it reached 1.0158 x a_max in this chain."""
    worst = 0.0
    for p in _seeded_chain(cfg, 5, 0.08, 5):
        rv, ra = _offset_grid_peaks(cfg, p)
        worst = max(worst, ra)
        assert rv <= 1.0 + 1e-9 and ra <= 1.0 + 1e-9, (rv, ra)
        c = check_path(cfg, p)  # reports the exact peaks
        assert c.max_acceleration_ratio >= ra - 1e-12 and c.max_acceleration_ratio <= 1.0 + 1e-9
    assert worst > 0.99  # the chain does run at the limit


def test_time_parametrize_fits_the_peaks_whatever_the_check_period(cfg):
    """The timing's limits hold at the cubic's peaks (acceleration at the segment ends,
    velocity where the acceleration crosses zero), not at samples of it: with a coarse
    check period of 20 ms the sampled stretch left 1.096 x a_max on this path (1.016 x
    at 5 ms)."""
    from twin.fieldpath import _limits, time_parametrize

    vmax, amax = _limits(cfg)
    s = np.linspace(0.0, 3.0, 60)[:, None] * np.arange(1, 7)[None] + np.arange(6)
    Q = np.sin(s).reshape(60, 2, 3) * np.array([0.05, 1.0, 0.5])
    for servo_dt in (0.02, 0.005, None):
        t, V = time_parametrize(cfg, Q, servo_dt)
        _, _, qd, qdd = sample(t, Q, V, 1e-5)  # finely: the peaks to 1e-4
        rv = float(np.max(np.abs(qd.reshape(-1, 6)) / vmax))
        ra = float(np.max(np.abs(qdd.reshape(-1, 6)) / amax))
        assert rv <= 1.0 + 1e-9 and ra <= 1.0 + 1e-9, (servo_dt, rv, ra)
        assert max(rv, ra) > 0.999  # and at the limit: not stretched further than needed


def test_peak_ratios_are_the_cubics_exact_peaks():
    from twin.fieldpath import peak_ratios

    rng = np.random.default_rng(4)
    T = np.array([0.0, 0.3, 0.5, 1.1])
    Q = rng.normal(size=(4, 2, 3))
    V = rng.normal(size=(4, 2, 3))
    rv, ra = peak_ratios(T, Q, V, np.ones(6), np.ones(6))
    _, _, qd, qdd = sample(T, Q, V, 1e-5)
    assert rv == pytest.approx(float(np.max(np.abs(qd))), rel=1e-8)
    assert ra == pytest.approx(float(np.max(np.abs(qdd))), rel=1e-4)
    assert rv >= float(np.max(np.abs(qd))) and ra >= float(np.max(np.abs(qdd)))


def test_a_nearly_antipodal_turn_ends_at_the_requested_direction(cfg):
    """Review: for ends within 1e-3 rad of opposite the path turned the start by omega
    toward a perpendicular through the world x axis and never used the goal: it ended up
    to 2 (pi - omega) (0.1 deg) from the request, while the goal's direction error,
    solved against that end, said 0."""
    from twin.fieldpath import _slerp
    from twin.magnetics import field_at

    s = solve(cfg, [0.0, 1.0, 0.0], 0.08)
    B0 = field_at(cfg, s.joints, s.point_m)
    b0 = B0 / np.linalg.norm(B0)
    e = np.cross(b0, [1.0, 0.0, 0.0])
    e /= np.linalg.norm(e)
    f = np.cross(b0, e)
    gap = 9e-4
    b1 = -math.cos(gap) * b0 + math.sin(gap) * (math.cos(2.5) * e + math.sin(2.5) * f)
    p = plan_rotation(cfg, s.joints, b1, 0.08, offer=False)
    assert p.success, p.reason
    end = p.fields_T[-1] / np.linalg.norm(p.fields_T[-1])
    err = math.acos(float(np.clip(end @ b1, -1.0, 1.0)))
    assert err <= p.goal.direction_error_rad + 1e-9, (math.degrees(err), p.goal.direction_error_rad)
    assert err < 1e-6, math.degrees(err)  # the IK lands the request itself
    c = check_path(cfg, p)
    assert c.max_off_arc_rad <= cfg.target.direction_tolerance_rad
    # the slerp: ends at b1, and its first circle is the great circle through both ends
    for turn in (0.0, 1.0):
        d = _slerp(b0, b1, 180, turn)
        np.testing.assert_array_equal(d[-1], b1)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
        assert np.max(np.degrees(np.arccos(np.clip(np.sum(d[1:] * d[:-1], 1), -1, 1)))) < 1.01
    d = _slerp(b0, b1, 180, 0.0)
    assert np.max(np.abs(d @ p.arc_normal)) < 1e-12
    assert np.max(np.abs(np.linalg.det(np.stack([np.repeat(b0[None], 181, 0), np.repeat(
        b1[None], 181, 0), d], axis=1)))) < 1e-12  # fmt: skip


def test_check_path_measures_an_exactly_antipodal_turn_against_its_plane(cfg, monkeypatch):
    """Review: for exactly opposite ends (|b0 x b1| <= 1e-9) check_path never measured
    the off-arc angle: a half turn bent 5 deg out of its circle read 0.  It measures
    against the plane the path turns in (``FieldPath.arc_normal``), and the plan refuses
    the bent path."""
    import dataclasses

    import twin.fieldpath as fp
    from twin.magnetics import field_at

    s = solve(cfg, [0.0, 1.0, 0.0], 0.08)
    B0 = field_at(cfg, s.joints, s.point_m)
    b1 = -B0 / np.linalg.norm(B0)
    p = plan_rotation(cfg, s.joints, b1, 0.08, offer=False)
    assert p.success and np.linalg.norm(np.cross(p.goal.direction, B0)) <= 1e-9 * np.linalg.norm(B0)
    c = check_path(cfg, p)
    assert 0.0 < c.max_off_arc_rad <= cfg.target.direction_tolerance_rad  # measured
    # against the wrong plane (turned 90 deg about the start) the path is far off it
    n = p.arc_normal
    assert n is not None
    wrong = np.cross(B0 / np.linalg.norm(B0), n)
    assert check_path(cfg, dataclasses.replace(p, arc_normal=wrong)).max_off_arc_rad > 1.0
    # without the plane, the one the waypoints turn in
    assert check_path(cfg, dataclasses.replace(p, arc_normal=None)).max_off_arc_rad < 1e-3

    bumped = _bumped_off_the_arc(fp._slerp)

    monkeypatch.setattr(fp, "_slerp", bumped)
    bent = plan_rotation(cfg, s.joints, b1, 0.08, offer=False)
    assert not bent.success and "leave the arc" in bent.reason, bent.reason
    assert check_path(cfg, bent).max_off_arc_rad > math.radians(4.0)


def _bumped_off_the_arc(real_slerp, deg: float = 5.0):
    """``_slerp`` with its waypoints bent up to ``deg`` out of their circle (a half sine
    along the turn): a path that leaves the arc, for the checks that must see it."""

    def bumped(b0, b1, n, turn=0.0):  # type: ignore[no-untyped-def]
        d = real_slerp(b0, b1, n, turn)
        ax = np.cross(d[0], d[n // 2])
        ax /= np.linalg.norm(ax)
        bump = np.sin(np.linspace(0.0, math.pi, n + 1))[:, None] * math.radians(deg)
        d = np.cos(bump) * d + np.sin(bump) * ax
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    return bumped


def test_chained_turns_at_the_minimum_turn_as_arcs_and_a_no_op_stays_one(cfg):
    """Review: goals aimed at 60 mT land up to 7e-8 under it (the IK stops at a residual
    of 1e-7); compared to 1e-9, the next turn from there took the ramp (ETAs 20-90 %
    longer).  And a turn of nothing at 60 mT raised its middle waypoint: 0.17 s of
    motion for a no-op."""
    planned = 0
    for p in _seeded_chain(cfg, 11, 0.06, 8):
        planned += 1
        assert p.arc and "raised" not in p.reason, p.reason
        c = check_path(cfg, p)
        assert c.min_field_T >= 0.06 * (1 - 1e-6)
        q = p.joints[-1]
    assert planned >= 5
    b = field_at(cfg, q, np.asarray(cfg.target.point_m))
    same = plan_rotation(cfg, q, b / np.linalg.norm(b), 0.06, offer=False)
    assert same.success and same.duration_s < 0.01, (same.reason, same.duration_s)


def _seeded_chain(cfg, seed: int, magnitude_T: float, n: int):  # type: ignore[no-untyped-def]
    """The successful plans of ``n`` seeded random turns at ``magnitude_T``, each from
    where the last one ended (from +y first)."""
    rng = np.random.default_rng(seed)
    q = solve(cfg, [0.0, 1.0, 0.0], magnitude_T).joints
    for _ in range(n):
        d = rng.normal(size=3)
        p = plan_rotation(cfg, q, d / np.linalg.norm(d), magnitude_T, offer=False)
        if p.success:
            yield p
            q = p.joints[-1]


def test_a_change_of_strength_alone_is_planned_in_small_steps(cfg):
    """Review 2026-12-21: 80 -> 100 mT in the same direction (the console's strength
    choice) was planned through two waypoints 10 mT apart; the cubic between the two
    distant IK solutions cut into the envelope's margin ("right magnet 9.5 mm from the
    envelope"), so a reachable change was refused.  The waypoints now change |B| by at
    most as much as a step of the turn changes the field (1.7 %), and every seeded
    change whose 100 mT goal solves is planned, and back down again."""
    rng = np.random.default_rng(5)
    home = np.array([[0.076935, -2.821746, -0.612857], [0.158588, -0.151654, 0.805965]])
    x = np.asarray(cfg.target.point_m)
    tried = 0
    for _ in range(12):
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        start = solve(cfg, v, 0.08, current=home)
        if not (start.success and solve(cfg, v, 0.10, current=start.joints).success):
            continue
        tried += 1
        up = plan_rotation(cfg, start.joints, v, 0.10)
        assert up.success, (v, up.reason)
        mags = np.linalg.norm(up.fields_T, axis=1)
        assert np.max(np.abs(np.diff(mags)) / mags[:-1]) <= math.radians(1.0), mags
        c = check_path(cfg, up)
        assert c.min_field_T >= 0.08 * (1 - 0.05)
        assert c.max_off_arc_rad <= cfg.target.direction_tolerance_rad
        down = plan_rotation(cfg, up.joints[-1], v, 0.08)
        assert down.success, (v, down.reason)
        b = field_at(cfg, down.joints[-1], x)
        assert abs(np.linalg.norm(b) - 0.08) <= 0.08 * cfg.target.magnitude_tolerance
    assert tried >= 3  # measured: 3 of the 12 (most directions reach under 100 mT)


def test_the_survey_commands_of_the_docs_figures_run(cfg):
    """`python -m twin.survey loads` and `rotation` print the figures docs/magnetics.md
    cites (here with few poses): the home force as magpylib's getFT has it, the loads
    within the rated motor torques, the turn's field kept."""
    from twin.survey import magnetic_loads, rotation_90

    loads = magnetic_loads(cfg, n=6)
    f = loads["home_force_on_right_N"]
    np.testing.assert_allclose(f["kernel"], f["getFT"], rtol=0, atol=1e-3)
    assert loads["poses_solved"] == 6
    for j, t in loads["largest_motor_torque_Nm"].items():
        assert 0 < t < loads["rated_motor_torque_Nm"][j], j
    assert loads["surrogate_error"]["poses"] == 3
    r = rotation_90(cfg)
    assert r["success"] and 0.5 < r["eta_s"] < 1.5
    assert r["min_field_T"] >= cfg.target.min_field_during_rotation_T
    assert r["max_velocity_ratio"] <= 1.0 + 1e-9 and r["max_acceleration_ratio"] <= 1.0 + 1e-9
