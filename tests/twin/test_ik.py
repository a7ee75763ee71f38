"""The inverse solve (issue 4 items 1 and 5), checked with magpylib from the returned magnets."""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
import pytest

from twin.config import DEFAULT_SUITE, load_suite
from twin.ik import FEASIBILITY_TOL, clearance, onto_limits, random_directions, solve
from twin.magnetics import magnets, to_magpylib


@pytest.fixture(scope="module")
def cfg():
    return load_suite(DEFAULT_SUITE)


def _body_points(m, n=7):
    """Points on the surface of a returned cuboid primitive, world frame."""
    h = np.array(m["dimension_m"]) / 2
    s = np.linspace(-1, 1, n)
    pts = []
    for ax in range(3):
        for sgn in (-1, 1):
            u, v = np.meshgrid(s, s)
            p = np.zeros((n * n, 3))
            p[:, ax] = sgn
            p[:, (ax + 1) % 3] = u.ravel()
            p[:, (ax + 2) % 3] = v.ravel()
            pts.append(p * h)
    P = np.concatenate(pts)
    return np.array(m["position_m"]) + P @ np.array(m["rotation"]).T


def _check(cfg, r, d, mag):
    """Independent checks of one solution: field by magpylib's object interface, limits,
    zeta-phi bound, envelope by points on each body's surface."""
    prim = magnets(cfg, r.joints)
    B = magpy.getB(to_magpylib(prim), r.point_m, sumup=True)
    err = math.acos(np.clip(B @ d / np.linalg.norm(B), -1, 1))
    assert err <= cfg.target.direction_tolerance_rad  # 0.5 deg (issue 4)
    assert abs(np.linalg.norm(B) - mag) <= cfg.target.magnitude_tolerance * mag  # 5 %
    np.testing.assert_allclose(B, r.field_T, rtol=1e-9, atol=1e-12)
    for k, j in enumerate(("zeta", "theta", "phi")):
        lo, hi = cfg.manipulator.joints[j].limits.soft
        assert np.all(r.joints[:, k] >= lo - 1e-9) and np.all(r.joints[:, k] <= hi + 1e-9)
    zb = cfg.manipulator.zeta_phi_bound
    for k in range(2):
        assert r.joints[k, 0] <= zb.zeta_max(r.joints[k, 2]) + 1e-9
    rmin = cfg.envelope.radius_m + cfg.envelope.magnet_clearance_m
    for m in prim:
        P = _body_points(m)
        assert np.min(np.hypot(P[:, 0], P[:, 1])) >= rmin - 1e-6


def _run(cfg, n, seed):
    fails = []
    for d in random_directions(n, seed):
        r = solve(cfg, d)
        if r.success:
            _check(cfg, r, d, cfg.target.field_magnitude_T)
        else:
            fails.append((d, r.reason))
    return fails


def test_random_directions_default_magnitude(cfg):
    # issue 4 item 1 (reduced seeded count; the full 1000 is the slow test below)
    fails = _run(cfg, 150, seed=2024)
    assert len(fails) == 0, fails


@pytest.mark.slow
def test_1000_random_directions(cfg):
    fails = _run(cfg, 1000, seed=2024)
    assert len(fails) <= 10, fails  # >= 99 % (measured: 1000 of 1000, docs/magnetics.md)


def test_off_centre_point_and_current(cfg):
    x = np.array([0.05, -0.06, 0.04])  # 8.8 cm from the target
    cur = np.array([[0.1, 0.3, 0.2], [0.05, -0.4, -0.1]])
    for d in random_directions(10, 7):
        r = solve(cfg, d, point_m=x, current=cur)
        assert r.success, r.reason
        _check(cfg, r, d, cfg.target.field_magnitude_T)


def test_bad_input_rejected(cfg):
    with pytest.raises(ValueError, match="zero"):
        solve(cfg, [0, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        solve(cfg, [np.inf, 0, 1])
    with pytest.raises(ValueError, match="within 0.1 m"):
        solve(cfg, [0, 1, 0], point_m=[0, 0, 0.2])
    with pytest.raises(ValueError, match="magnitude_T"):
        solve(cfg, [0, 1, 0], magnitude_T=-0.1)


def test_unreachable_reports_nearest_feasible_direction(cfg):
    # 100 mT across the pod axis: two magnets at their nearest (0.46 m) give about 84 mT
    r = solve(cfg, [0, 1, 0], magnitude_T=0.1)
    assert not r.success and "unreachable" in r.reason
    nfd = r.nearest_feasible_direction
    assert nfd is not None and abs(np.linalg.norm(nfd) - 1) < 1e-12
    r2 = solve(cfg, nfd, magnitude_T=0.1)
    assert r2.success, r2.reason
    _check(cfg, r2, nfd, 0.1)


def test_small_target_change_gives_small_motion(cfg):
    # issue 4 item 5: a sweep in 1 deg steps, each solved from the previous solution
    rng = np.random.default_rng(21)
    for axis in ([0.0, 0.0, 1.0], [0.0, 1.0, 0.0]):  # full circles that keep theta in range
        a = np.array(axis)
        e1 = np.cross(a, [0.3, 0.5, 0.7])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        q = None
        for k in range(361):
            t = math.radians(k)
            d = math.cos(t) * e1 + math.sin(t) * e2
            r = solve(cfg, d, current=q, restarts=q is None)
            assert r.success, (axis, k, r.reason)
            if q is not None:
                step = np.abs(r.joints - q).max(axis=0)
                # per 1 deg of field: at most 1 cm, 8 deg, 4 deg (measured 3.4 mm, 5.7, 1.4)
                assert step[0] <= 0.01 and step[1] <= math.radians(8) and step[2] <= math.radians(4)
            q = r.joints
    for _ in range(5):  # random 90 deg arcs
        d0 = rng.normal(size=3)
        d0 /= np.linalg.norm(d0)
        e = rng.normal(size=3)
        e -= (e @ d0) * d0
        e /= np.linalg.norm(e)
        q = solve(cfg, d0).joints
        for k in range(1, 91):
            t = math.radians(k)
            r = solve(cfg, math.cos(t) * d0 + math.sin(t) * e, current=q, restarts=False)
            if not r.success:  # a dead end at the theta limit is reported, never jumped
                assert "unreachable" in r.reason or "bound" in r.reason
                break
            step = np.abs(r.joints - q).max(axis=0)
            assert step[0] <= 0.01 and step[1] <= math.radians(8) and step[2] <= math.radians(4)
            q = r.joints


def test_onto_limits_moves_only_what_the_tolerance_covers(cfg):
    """A pose a few hundred nanometres past the zeta-phi bound and a soft limit is put on
    them; one farther out (beyond FEASIBILITY_TOL) is left for the checks to refuse."""
    zb = cfg.manipulator.zeta_phi_bound
    lo, hi = cfg.manipulator.joints.theta.limits.soft
    q = np.array([[0.0, 0.3, 0.8], [0.1, hi + 4e-7, 0.2]])
    q[0, 0] = zb.zeta_max(0.8) + 3e-7
    p = onto_limits(cfg, q)
    assert p[0, 0] == zb.zeta_max(0.8) and p[1, 1] == hi
    np.testing.assert_array_equal(np.delete(p.ravel(), [0, 4]), np.delete(q.ravel(), [0, 4]))
    far = q.copy()
    far[0, 0] = zb.zeta_max(0.8) + 3 * FEASIBILITY_TOL
    far[1, 1] = hi + 3 * FEASIBILITY_TOL
    np.testing.assert_array_equal(onto_limits(cfg, far), far)
    assert not clearance(cfg, far).ok(cfg)[0]
