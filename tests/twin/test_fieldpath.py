"""Field rotation plan (issue 4 item 3)."""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
import pytest

from twin.config import DEFAULT_SUITE, load_suite
from twin.fieldpath import check_path, plan_rotation, sample, time_within_bound
from twin.ik import solve
from twin.magnetics import magnets, to_magpylib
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
