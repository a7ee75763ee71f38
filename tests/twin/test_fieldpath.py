"""Field rotation plan (issue 4 item 3)."""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
import pytest

from twin.config import DEFAULT_SUITE, load_suite
from twin.fieldpath import check_path, plan_rotation, sample
from twin.ik import solve
from twin.magnetics import magnets, to_magpylib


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
