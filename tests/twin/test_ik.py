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
    # a direction of any length but none is one (review: 1e-13 was taken for zero)
    tiny = solve(cfg, [0, 1e-13, 0])
    assert tiny.success and np.allclose(tiny.direction, [0, 1, 0]), tiny.reason


def test_unreachable_reports_nearest_feasible_direction(cfg):
    # 100 mT across the pod axis: two magnets at their nearest (0.46 m) give about 84 mT
    r = solve(cfg, [0, 1, 0], magnitude_T=0.1)
    assert not r.success and "unreachable" in r.reason
    nfd = r.nearest_feasible_direction
    assert nfd is not None and abs(np.linalg.norm(nfd) - 1) < 1e-12
    r2 = solve(cfg, nfd, magnitude_T=0.1)
    assert r2.success, r2.reason
    _check(cfg, r2, nfd, 0.1)


def test_the_offered_direction_is_the_nearest_of_its_ring(cfg):
    """IK review: the search refined the first azimuth that hit and offered it; another
    azimuth of the same cone reached much nearer (58.4 deg offered, 36.6 found)."""
    b = np.array([0.2, 1.0, 0.1]) / np.linalg.norm([0.2, 1.0, 0.1])
    r = solve(cfg, b, magnitude_T=0.1)
    assert not r.success and r.nearest_feasible_direction is not None
    nfd = r.nearest_feasible_direction
    assert math.degrees(math.acos(min(1.0, float(b @ nfd)))) < 45.0
    assert solve(cfg, nfd, magnitude_T=0.1).success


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


def _hull_distance_peer(pts):
    """scipy's Qhull for the hull, then the distance to each of its edges; inside from
    the hull's facet equations."""
    from scipy.spatial import ConvexHull  # noqa: PLC0415

    h = ConvexHull(pts)
    best = math.inf
    for a, b in h.simplices:
        pa, ab = pts[a], pts[b] - pts[a]
        t = min(1.0, max(0.0, -pa @ ab / (ab @ ab)))
        best = min(best, float(np.linalg.norm(pa + t * ab)))
    inside = bool(np.all(h.equations[:, 2] <= 0.0))  # n . 0 + c <= 0 for every facet
    return -best if inside else best


def test_the_compiled_hull_distance_matches_qhull():
    """The envelope check's distance from the axis to a magnet's projected corners, on
    random rotated boxes around, across and inside the origin, against scipy's Qhull."""
    from twin.ik import _hull_distance  # noqa: PLC0415

    rng = np.random.default_rng(11)
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    seen = {True: 0, False: 0}
    for _ in range(400):
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        half = rng.uniform(0.05, 0.4, 3)
        centre = rng.uniform(-0.8, 0.8, 3)
        pts = np.ascontiguousarray((centre + (signs * half) @ R.T)[:, :2])
        got, want = _hull_distance(pts), _hull_distance_peer(pts)
        assert got == pytest.approx(want, abs=1e-12), (pts, got, want)
        seen[want < 0] += 1
    assert min(seen.values()) >= 50, seen  # inside and outside both well represented
    square = np.array([[1.0, 1.0], [1.0, 2.0], [2.0, 1.0], [2.0, 2.0]] * 2)  # duplicates
    assert _hull_distance(square) == pytest.approx(math.sqrt(2.0))
    assert _hull_distance(square - 1.5) == pytest.approx(-0.5)
    # degenerate hulls (no box projects so; Qhull refuses them): a line has no inside
    assert _hull_distance(np.array([[0.3, 0.4]] * 8)) == pytest.approx(0.5)
    line = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    assert _hull_distance(line) == pytest.approx(1.0)
    assert _hull_distance(line - [2.0, 0.0]) == 0.0  # the origin on the segment
    assert _hull_distance(np.array([[1.0, 0.0], [2.0, 0.0]])) == pytest.approx(1.0)


def test_the_compiled_separating_axis_test_matches_a_linear_program():
    """Two boxes overlap exactly when a point lies in both: a linear program (scipy's
    HiGHS) finds the largest margin t with |R_k^T (x - p_k)| <= h_k - t for both boxes;
    t > 0 overlaps, t < 0 is separated.  Random poses, near-touching ones skipped."""
    from scipy.optimize import linprog  # noqa: PLC0415

    from twin.ik import _obb_separated  # noqa: PLC0415

    rng = np.random.default_rng(5)
    seen = {True: 0, False: 0}
    for _ in range(300):
        R1, R2 = (np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(2))
        h1, h2 = rng.uniform(0.1, 0.4, 3), rng.uniform(0.1, 0.4, 3)
        p1, p2 = rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.3, 0.3, 3) + [0.6, 0, 0]
        # variables (x, t): maximize t;  +-R^T x + t <= h +- R^T p
        A, b = [], []
        for R, h, p in ((R1, h1, p1), (R2, h2, p2)):
            for sgn in (1.0, -1.0):
                A.append(np.hstack([sgn * R.T, np.ones((3, 1))]))
                b.append(h + sgn * R.T @ p)
        res = linprog([0, 0, 0, -1], A_ub=np.vstack(A), b_ub=np.concatenate(b),
                      bounds=[(None, None)] * 3 + [(None, 1.0)], method="highs")  # fmt: skip
        assert res.status == 0
        t = res.x[3]
        if abs(t) < 1e-6:
            continue
        sep = bool(_obb_separated(p1, R1, h1, p2, R2, h2))
        assert sep == (t < 0), (t, sep)
        seen[sep] += 1
    assert min(seen.values()) >= 50, seen  # both outcomes well represented


def test_a_target_at_the_edge_of_reach_is_met_not_left_near(cfg):
    """Review 2026-12-21: the search for the nearest solution used the 60 iterations up
    and the last three (Gauss-Newton toward the field) left the pose 0.45 deg and 0.7 %
    off a 100 mT target that it meets exactly; within the 0.5 deg tolerance, so reported
    as a success.  The solve now polishes on past the budget while the residual keeps
    falling, and gives up as soon as it stalls (a target out of reach)."""
    from twin.ik import POLISH_WINDOW

    current = [[0.171126, -1.132629, -0.692105], [0.172738, -1.937092, 0.667266]]
    d = np.array([-0.73026, -0.54754, -0.40856])
    r = solve(cfg, d, 0.1, current=current, restarts=False, nearest_direction=False)
    assert r.success, r.reason
    assert r.direction_error_rad < 1e-5 and abs(r.magnitude_T - 0.1) < 1e-6, (
        math.degrees(r.direction_error_rad), r.magnitude_T)  # fmt: skip
    _check(cfg, r, d / np.linalg.norm(d), 0.1)
    # out of reach: one window past the budget, not the whole polish
    far = solve(cfg, [1, 0, 0], 0.2, restarts=False, nearest_direction=False)
    assert not far.success and far.iterations <= 60 + 2 * POLISH_WINDOW, far.iterations


def test_a_restarted_solve_keeps_the_feasible_solution_nearest_the_current_joints(cfg):
    """When the start from the current joints fails, every start is run and the feasible
    solution with the least range-weighted change is kept, not the first to succeed (a
    case from random current poses at 80 mT: the first start's solution is 2.4 times as
    far, in the solver's own objective, as the last start's)."""
    from twin import ik

    d = np.array([0.937987451, 0.344766572, -0.036270534])
    q0 = np.array([0.194429876, 2.490613670, 0.426072747, 0.215952768, 0.688645035, 0.257080161])
    pk = ik.packed(cfg)
    b, mag, x = ik._check_inputs(cfg, d, None, None)
    warm = ik.onto_limits(cfg, ik._run(pk, q0, q0, mag * b, x, 60)[0])
    assert not ik._evaluate(cfg, warm, b, mag, x)[3]  # so it restarts
    costs = []
    for qs in ik._starts(cfg, mag * b, x):
        q2 = ik.onto_limits(cfg, ik._run(pk, q0, qs.reshape(6), mag * b, x, 60)[0])
        if ik._evaluate(cfg, q2, b, mag, x)[3]:
            costs.append(float(np.sum(pk.w2 * (q2.reshape(6) - q0) ** 2)))
    assert len(costs) >= 2 and min(costs) < 0.6 * costs[0], costs
    r = solve(cfg, d, current=q0.reshape(2, 3))
    assert r.success, r.reason
    cost = float(np.sum(pk.w2 * (r.joints.reshape(6) - q0) ** 2))
    assert cost == pytest.approx(min(costs), rel=1e-9), (cost, costs)
