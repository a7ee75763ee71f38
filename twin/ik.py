"""The inverse: from a target field at a point to the joints of both manipulators.

Problem
-------
Six joints ``q`` (left zeta, theta, phi, right zeta, theta, phi), three equations
``B(q, x) = |B*| b`` at the point ``x``.  Among the solutions the solver takes the one
nearest to the current joints ``q_c`` in the range-weighted metric

    minimize  1/2 sum_i ((q_i - q_c,i) / range_i)^2   subject to  B(q, x) = B*,

with ``range_i`` the soft range of joint i, within the soft limits, the zeta-phi bound
``zeta <= zeta_max(phi)`` (requirement (vi) of the paper) and the patient envelope: every
corner ``c`` of each magnet satisfies ``n . c >= R + clearance``, ``n`` the horizontal
unit vector from the envelope axis away from the patient along the pod axis.  A convex
body whose corners all lie in that half-space is clear of the cylinder, so this is
sufficient; the result is checked again exactly (distance from the axis to the magnet's
projection, and a separating-axis test between the two magnets).

Method
------
A line-search SQP (Nocedal & Wright, Numerical Optimization, 2nd ed., Alg. 18.3) in
numba: each iteration linearizes the field (exact cuboid field, gradient by central
differences of the closed form) and the constraints, solves the equality-constrained
QP with a diagonal Hessian by its dual (an m x m system, m <= 3 + active constraints),
adds the most violated linearized inequality and repeats (a few passes), then backtracks
on the exact L2 penalty merit ``f + rho ||B - B*||``.  A warm start from the current
joints converges in 2-4 iterations; a cold solve that fails from the current joints is
restarted from a dipole-model guess and its mirrors, the nearest success kept.
Unreachable targets are reported, not raised, with the nearest direction found feasible
at the requested magnitude.

A plain peer (:func:`solve_peer`: scipy SLSQP over magpylib's object interface) solves
the same problem for the benchmark :func:`bench_ik`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from servo.numba_cache import invalidate_on_change
from servo.sources import ConfigError
from twin import kinematics as _kinematics
from twin import magnetics as _magnetics
from twin.config import SuiteConfig
from twin.kinematics import (
    JOINTS,
    as_joints,
    joints_dict,
    pose_jacobian_kernel,
    pose_kernel,
)
from twin.magnetics import (
    MU0,
    field_and_jacobian_kernel,
    field_at,
    kernel_arrays,
    magnets,
)

# --- result -----------------------------------------------------------------------------


@dataclass(frozen=True)
class IKResult:
    """Outcome of one inverse solve (the solver reports, it does not raise).

    Attributes
    ----------
    joints : ndarray, shape (2, 3)
        Joints of left and right (zeta m, theta rad, phi rad); on failure the best
        feasible iterate found.
    success : bool
        Direction within ``cfg.target.direction_tolerance_rad``, magnitude within
        ``cfg.target.magnitude_tolerance``, and every limit and clearance kept.
    reason : str
        ``"ok"`` or what failed.
    field_T : ndarray, shape (3,)
        Field at ``point_m`` at ``joints``, T.
    direction_error_rad : float
        Angle between ``field_T`` and ``direction``.
    magnitude_T : float
        ``|field_T|``.
    nearest_feasible_direction : ndarray, shape (3,) or None
        On failure, the nearest direction found reachable at the requested magnitude
        (None on success or if none was found).
    iterations : int
        SQP iterations, all starts together.
    solve_time_s : float
        Wall time of the solve.
    direction : ndarray, shape (3,)
        The requested unit direction.
    point_m : ndarray, shape (3,)
        The point where the field is set.
    magnitude_target_T : float
        The magnitude aimed at.
    """

    joints: np.ndarray
    success: bool
    reason: str
    field_T: np.ndarray
    direction_error_rad: float
    magnitude_T: float
    nearest_feasible_direction: np.ndarray | None
    iterations: int
    solve_time_s: float
    direction: np.ndarray
    point_m: np.ndarray
    magnitude_target_T: float


def result_json(cfg: SuiteConfig, res: IKResult) -> dict:
    """The CONTRACT.md JSON object of one IK result (``mns ik`` and ``POST /ik``)."""
    nfd = res.nearest_feasible_direction
    return {
        "direction": res.direction.tolist(),
        "point_m": res.point_m.tolist(),
        "magnitude_target_T": float(res.magnitude_target_T),
        "success": bool(res.success),
        "reason": res.reason,
        "nearest_feasible_direction": None if nfd is None else nfd.tolist(),
        "joints": joints_dict(res.joints),
        "magnets": magnets(cfg, res.joints),
        "field_T": res.field_T.tolist(),
        "direction_error_rad": float(res.direction_error_rad),
        "solve_time_s": float(res.solve_time_s),
    }


# --- packed problem ---------------------------------------------------------------------


@dataclass(frozen=True)
class Packed:
    """Everything the kernel needs from the config, as arrays (built once per config)."""

    base_pos: np.ndarray
    base_rot: np.ndarray
    d3: float
    L1: float
    dim: np.ndarray
    pol: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    w2: np.ndarray
    zp: np.ndarray  # zeta_max_at_phi0, drop, 1 - cos(phi_ref)
    env_n: np.ndarray  # (2, 3)
    env_r: float
    corners: np.ndarray  # (8, 3) magnet-frame corners
    moment_Am2: float


_PACKED: dict[int, tuple[SuiteConfig, Packed]] = {}


def packed(cfg: SuiteConfig) -> Packed:
    """The packed arrays of ``cfg`` (cached per config object)."""
    hit = _PACKED.get(id(cfg))
    if hit is not None and hit[0] is cfg:
        return hit[1]
    g, ma = kernel_arrays(cfg)
    lim = [cfg.manipulator.joints[j].limits.soft for j in JOINTS]
    lb = np.array([lo for lo, _ in lim] * 2, dtype=float)
    ub = np.array([hi for _, hi in lim] * 2, dtype=float)
    w2 = 1.0 / (ub - lb) ** 2
    zb = cfg.manipulator.zeta_phi_bound
    zp = np.array([zb.zeta_max_at_phi0, zb.drop, 1.0 - math.cos(zb.phi_ref)])
    env_n = np.zeros((2, 3))
    for k in range(2):
        ax = g.base_rot[k][:, 2].copy()
        ax[2] = 0.0
        n = np.linalg.norm(ax)
        if n < 1e-6:
            raise ConfigError(
                f"{('left', 'right')[k]}.base: the pod axis must not be parallel to the "
                "envelope's z axis (no side of the patient to stand on)"
            )
        env_n[k] = -ax / n
    env_r = cfg.envelope.radius_m + cfg.envelope.magnet_clearance_m
    h = ma.dim / 2.0
    corners = np.array(
        [[sx * h[0], sy * h[1], sz * h[2]] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    )
    moment = float(np.linalg.norm(ma.pol)) * cfg.magnet.volume_m3 / MU0
    pk = Packed(
        g.base_pos, g.base_rot, g.d3, g.L1, ma.dim, ma.pol, lb, ub, w2, zp, env_n, env_r,
        corners, moment,
    )  # fmt: skip
    _PACKED[id(cfg)] = (cfg, pk)
    return pk


# --- the SQP kernel ---------------------------------------------------------------------
MAX_ROWS = 3 + 12 + 2 + 16
#: Gauss-Newton iterations past ``max_iter`` to meet the field where the search for the
#: nearest solution used the budget up, for as long as every POLISH_WINDOW of them cut
#: the residual to at most POLISH_GAIN (review 2026-12-21: with the budget's last three
#: alone, a solve at the edge of reach reported success 0.45 deg and 0.7 % off a target
#: it meets exactly after 26 more, converging linearly and unevenly; a target out of
#: reach stalls at its best and stops after one window)
POLISH_ITER = 200
POLISH_WINDOW = 10
POLISH_GAIN = 0.9
#: how far (m, rad) a solved pose may be past a limit or clearance and still count as within
FEASIBILITY_TOL = 1e-6


@njit(cache=True, nogil=True)
def _constraints(q, base_pos, base_rot, d3, L1, lb, ub, zp, env_n, env_r, corners, A, g):
    """All inequality constraints ``g(q) >= 0`` and their gradients ``A`` (30, 6):
    12 box, 2 zeta-phi, 16 envelope corners."""
    n = 0
    for i in range(6):
        for c in range(6):
            A[n, c] = 0.0
            A[n + 1, c] = 0.0
        A[n, i] = 1.0
        g[n] = q[i] - lb[i]
        A[n + 1, i] = -1.0
        g[n + 1] = ub[i] - q[i]
        n += 2
    for k in range(2):
        phi = q[3 * k + 2]
        for c in range(6):
            A[n, c] = 0.0
        g[n] = zp[0] - zp[1] * (1.0 - math.cos(phi)) / zp[2] - q[3 * k]
        A[n, 3 * k] = -1.0
        A[n, 3 * k + 2] = -zp[1] * math.sin(phi) / zp[2]
        n += 1
    p = np.empty(3)
    R = np.empty((3, 3))
    Jv = np.empty((3, 3))
    Jw = np.empty((3, 3))
    qk = np.empty(3)
    for k in range(2):
        for i in range(3):
            qk[i] = q[3 * k + i]
        pose_kernel(qk, base_pos[k], base_rot[k], d3, L1, p, R)
        pose_jacobian_kernel(qk, base_rot[k], d3, Jv, Jw)
        nx, ny, nz = env_n[k, 0], env_n[k, 1], env_n[k, 2]
        for m in range(corners.shape[0]):
            cx = p[0] + R[0, 0] * corners[m, 0] + R[0, 1] * corners[m, 1] + R[0, 2] * corners[m, 2]
            cy = p[1] + R[1, 0] * corners[m, 0] + R[1, 1] * corners[m, 1] + R[1, 2] * corners[m, 2]
            cz = p[2] + R[2, 0] * corners[m, 0] + R[2, 1] * corners[m, 1] + R[2, 2] * corners[m, 2]
            g[n] = nx * cx + ny * cy + nz * cz - env_r
            rx, ry, rz = cx - p[0], cy - p[1], cz - p[2]
            for c in range(6):
                A[n, c] = 0.0
            for j in range(3):
                wx, wy, wz = Jw[0, j], Jw[1, j], Jw[2, j]
                vx = Jv[0, j] + wy * rz - wz * ry
                vy = Jv[1, j] + wz * rx - wx * rz
                vz = Jv[2, j] + wx * ry - wy * rx
                A[n, 3 * k + j] = nx * vx + ny * vy + nz * vz
            n += 1


@njit(cache=True, nogil=True)
def _qp_step(JB, r, grad, w2, A, g, dq, act_tol, max_add, mu):
    """Equality-constrained QP step with greedy activation of violated inequalities.

    minimize 1/2 dq' H dq + grad' dq  s.t.  JB dq = -r,  A_i dq = -g_i (i active),
    H = diag(w2).  Returns the field multipliers' norm (for the merit penalty).
    """
    nc = A.shape[0]
    active = np.zeros(nc, dtype=np.bool_)
    hinv = 1.0 / w2
    lam_norm = 0.0
    for _ in range(max_add + 1):
        m = 3
        for i in range(nc):
            if active[i]:
                m += 1
        C = np.empty((m, 6))
        d = np.empty(m)
        for c in range(6):
            C[0, c] = JB[0, c]
            C[1, c] = JB[1, c]
            C[2, c] = JB[2, c]
        d[0], d[1], d[2] = -r[0], -r[1], -r[2]
        row = 3
        for i in range(nc):
            if active[i]:
                for c in range(6):
                    C[row, c] = A[i, c]
                d[row] = -g[i]
                row += 1
        # dual: (C H^-1 C' + D) lam = d + C H^-1 grad ; dq = H^-1 (C' lam - grad)
        S = np.empty((m, m))
        rhs = np.empty(m)
        for a in range(m):
            s = 0.0
            for c in range(6):
                s += C[a, c] * hinv[c] * grad[c]
            rhs[a] = d[a] + s
            for b in range(m):
                s = 0.0
                for c in range(6):
                    s += C[a, c] * hinv[c] * C[b, c]
                S[a, b] = s
        tr = S[0, 0] + S[1, 1] + S[2, 2]
        for a in range(3):
            S[a, a] += mu * tr
        for a in range(3, m):
            S[a, a] += 1e-13 * (S[a, a] + 1e-12)
        lam = np.linalg.solve(S, rhs)
        for c in range(6):
            s = -grad[c]
            for a in range(m):
                s += C[a, c] * lam[a]
            dq[c] = hinv[c] * s
        lam_norm = math.sqrt(lam[0] ** 2 + lam[1] ** 2 + lam[2] ** 2)
        worst = -1
        wv = -act_tol
        for i in range(nc):
            if active[i]:
                continue
            v = g[i]
            for c in range(6):
                v += A[i, c] * dq[c]
            if v < wv:
                wv = v
                worst = i
        if worst < 0:
            break
        active[worst] = True
    return lam_norm


@njit(cache=True, nogil=True)
def _residual(q, obs, bt, base_pos, base_rot, d3, L1, dim, pol, B, JB, P, RR, r):
    field_and_jacobian_kernel(q.reshape(2, 3), obs, base_pos, base_rot, d3, L1, dim, pol,
                              B, JB, P, RR, 1e-5)  # fmt: skip
    s = 0.0
    for i in range(3):
        r[i] = B[i] - bt[i]
        s += r[i] * r[i]
    return math.sqrt(s)


@njit(cache=True, nogil=True)
def _violation(g):
    v = 0.0
    for i in range(g.shape[0]):
        if g[i] < 0.0:
            v = max(v, -g[i])
    return v


@njit(cache=True, nogil=True)
def sqp_kernel(
    q0, qs, bt, obs, base_pos, base_rot, d3, L1, dim, pol, lb, ub, w2, zp, env_n, env_r,
    corners, max_iter, tol_r, tol_step, qout,
):  # fmt: skip
    """Solve the IK problem from ``qs`` (6,) toward the nearest solution to ``q0`` (6,).

    Returns (iterations, |B - B*| (T), max constraint violation (m or rad)); the
    solution in ``qout`` (6,).
    """
    q = qs.copy()
    for i in range(6):
        q[i] = min(max(q[i], lb[i]), ub[i])
    B = np.empty(3)
    JB = np.empty((3, 6))
    P = np.empty((2, 3))
    RR = np.empty((2, 3, 3))
    r = np.empty(3)
    nA = 12 + 2 + 2 * corners.shape[0]
    A = np.empty((nA, 6))
    g = np.empty(nA)
    grad = np.empty(6)
    dq = np.empty(6)
    qn = np.empty(6)
    rn_tmp = np.empty(3)
    An = np.empty((nA, 6))
    gn = np.empty(nA)
    bscale = math.sqrt(bt[0] ** 2 + bt[1] ** 2 + bt[2] ** 2) + 1e-12
    rho = 1.0
    mu = 1e-9
    it = 0
    rn = _residual(q, obs, bt, base_pos, base_rot, d3, L1, dim, pol, B, JB, P, RR, r)
    _constraints(q, base_pos, base_rot, d3, L1, lb, ub, zp, env_n, env_r, corners, A, g)
    tol_switch = 1e-3 * bscale
    polish = False
    rn_mark = rn
    while it < max_iter or (polish and it < max_iter + POLISH_ITER):
        it += 1
        # phase 1 (far from the solution set): minimum-norm Gauss-Newton toward B*;
        # phase 2 (on it): SQP toward the point nearest to q0; the last iterations of the
        # budget, and up to POLISH_ITER more until the field is met, Gauss-Newton again
        if it > max_iter - 4:
            polish = True
        feas = rn > tol_switch or polish
        for i in range(6):
            grad[i] = 0.0 if feas else w2[i] * (q[i] - q0[i])
        lam = _qp_step(JB, r, grad, w2, A, g, dq, 1e-12, 8, mu)
        # trust region: at most 15 % of a joint's range per iteration
        smax = 0.0
        for i in range(6):
            smax = max(smax, abs(dq[i]) * math.sqrt(w2[i]))
        if smax > 0.15:
            for i in range(6):
                dq[i] *= 0.15 / smax
        rho = max(rho, 1.5 * lam * bscale)
        f0 = 0.0
        df = 0.0
        for i in range(6):
            f0 += 0.5 * w2[i] * (q[i] - q0[i]) ** 2
            df += grad[i] * dq[i]
        v0 = _violation(g)
        alpha = 1.0
        accepted = False
        rn_new = rn
        for _ in range(12):
            for i in range(6):
                qn[i] = min(max(q[i] + alpha * dq[i], lb[i]), ub[i])
            rn_new = _residual(qn, obs, bt, base_pos, base_rot, d3, L1, dim, pol, B, JB, P, RR,
                               rn_tmp)  # fmt: skip
            _constraints(qn, base_pos, base_rot, d3, L1, lb, ub, zp, env_n, env_r, corners,
                         An, gn)  # fmt: skip
            v1 = _violation(gn)
            if feas:
                if rn_new + bscale * v1 < (rn + bscale * v0) * (1.0 - 1e-4 * alpha):
                    accepted = True
                    break
            else:
                f1 = 0.0
                for i in range(6):
                    f1 += 0.5 * w2[i] * (qn[i] - q0[i]) ** 2
                phi0 = f0 + rho * (rn / bscale + v0)
                phi1 = f1 + rho * (rn_new / bscale + v1)
                if phi1 <= phi0 + 1e-4 * alpha * min(df - rho * rn / bscale, 0.0) or (
                    rn_new <= tol_switch and f1 <= f0 and v1 <= max(v0, 1e-9)
                ):
                    accepted = True
                    break
            alpha *= 0.5
        if accepted:
            mu = max(mu * 0.1, 1e-9)
        else:
            mu = min(mu * 100.0, 1.0)
        step = 0.0
        for i in range(6):
            step = max(step, abs(qn[i] - q[i]) * math.sqrt(w2[i]))
            q[i] = qn[i]
        for i in range(3):
            r[i] = rn_tmp[i]
        for i in range(nA):
            g[i] = gn[i]
            for c in range(6):
                A[i, c] = An[i, c]
        rn = rn_new
        if rn <= tol_r and _violation(g) <= 1e-9 and (step <= tol_step or polish):
            break
        if it >= max_iter and (it - max_iter) % POLISH_WINDOW == 0:
            if it > max_iter and rn > POLISH_GAIN * rn_mark:
                break  # past the budget and no longer closing in: out of reach from here
            rn_mark = rn
        if not feas and step <= tol_step:
            polish = True  # converged toward q0: drive the residual to tol_r
    # B, JB hold the field at q (the last residual evaluation was at qn == q)
    for i in range(6):
        qout[i] = q[i]
    return it, rn, _violation(g)


# --- exact checks -----------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _hull_distance(points: np.ndarray) -> float:
    """Signed distance from the origin to the convex hull of 2-D ``points`` (K, 2):
    positive outside, negative inside (Andrew's monotone chain, then the nearest edge).

    Compiled: a plan checks every pose of its path, and this in Python (with the
    separating-axis test) was three quarters of a plan's time."""
    k = points.shape[0]
    if k < 3:
        best = math.inf
        for i in range(k):
            best = min(best, math.hypot(points[i, 0], points[i, 1]))
        return best
    # sort by (x, y): insertion sort, K is 8 (a box's corners)
    order = np.arange(k)
    for i in range(1, k):
        j = i
        while j > 0:
            a, b = order[j - 1], order[j]
            if points[a, 0] > points[b, 0] or (
                points[a, 0] == points[b, 0] and points[a, 1] > points[b, 1]
            ):
                order[j - 1], order[j] = b, a
                j -= 1
            else:
                break
    hull = np.empty((2 * k, 2))
    n = 0
    for rev in range(2):  # the lower chain, then the upper
        base = n
        for ii in range(k):
            p = order[ii] if rev == 0 else order[k - 1 - ii]
            px, py = points[p, 0], points[p, 1]
            while n - base >= 2:
                ox, oy = hull[n - 2, 0], hull[n - 2, 1]
                ax, ay = hull[n - 1, 0], hull[n - 1, 1]
                if (ax - ox) * (py - oy) - (ay - oy) * (px - ox) <= 0.0:
                    n -= 1
                else:
                    break
            hull[n, 0], hull[n, 1] = px, py
            n += 1
        n -= 1  # each chain's last point is the other's first
    inside = n >= 3  # a hull of 1 or 2 vertices (all points on a line) has no inside
    best = math.inf
    for i in range(n):
        ax, ay = hull[i, 0], hull[i, 1]
        bx, by = hull[(i + 1) % n, 0], hull[(i + 1) % n, 1]
        ex, ey = bx - ax, by - ay
        ee = ex * ex + ey * ey
        t = 0.0 if ee <= 0.0 else min(1.0, max(0.0, -(ax * ex + ay * ey) / ee))
        best = min(best, math.hypot(ax + t * ex, ay + t * ey))
        if ex * (-ay) - ey * (-ax) < 0.0:  # origin right of a counter-clockwise edge
            inside = False
    return -best if inside else best


@njit(cache=True, nogil=True)
def _obb_separated(p1, R1, h1, p2, R2, h2) -> bool:
    """Separating-axis test of two boxes (centres, rotations, half-sides): the 3 face
    normals of each and the 9 cross products of their edges (Gottschalk et al. 1996)."""
    ax = np.empty(3)
    for m in range(15):
        if m < 3:
            for r in range(3):
                ax[r] = R1[r, m]
        elif m < 6:
            for r in range(3):
                ax[r] = R2[r, m - 3]
        else:
            i, j = (m - 6) // 3, (m - 6) % 3
            ax[0] = R1[1, i] * R2[2, j] - R1[2, i] * R2[1, j]
            ax[1] = R1[2, i] * R2[0, j] - R1[0, i] * R2[2, j]
            ax[2] = R1[0, i] * R2[1, j] - R1[1, i] * R2[0, j]
        nrm = math.sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2])
        if nrm < 1e-9:
            continue
        r1 = 0.0
        r2 = 0.0
        for c in range(3):
            r1 += h1[c] * abs(R1[0, c] * ax[0] + R1[1, c] * ax[1] + R1[2, c] * ax[2])
            r2 += h2[c] * abs(R2[0, c] * ax[0] + R2[1, c] * ax[1] + R2[2, c] * ax[2])
        dd = (p2[0] - p1[0]) * ax[0] + (p2[1] - p1[1]) * ax[1] + (p2[2] - p1[2]) * ax[2]
        if abs(dd) > r1 + r2:  # both sides scale with |ax|: no need to normalize
            return True
    return False


@dataclass(frozen=True)
class Clearance:
    """Exact checks of a pose.

    Attributes
    ----------
    envelope_m : ndarray, shape (2,)
        Distance from each magnet body to the envelope cylinder (its projection onto the
        xy plane against the circle of ``cfg.envelope.radius_m``), m; negative inside.
    magnets_separated : bool
        The two bodies, each grown by half the clearance, do not overlap.
    zeta_phi_margin_m : ndarray, shape (2,)
        ``zeta_max(phi) - zeta`` per manipulator, m.
    limit_margin : ndarray, shape (2, 3)
        Distance to the nearer soft limit per joint (m, rad); negative outside.
    """

    envelope_m: np.ndarray
    magnets_separated: bool
    zeta_phi_margin_m: np.ndarray
    limit_margin: np.ndarray

    def ok(self, cfg: SuiteConfig, tol: float = FEASIBILITY_TOL) -> tuple[bool, str]:
        """Whether every limit and clearance holds (within ``tol``), and what failed."""
        c = cfg.envelope.magnet_clearance_m
        for k, m in enumerate(("left", "right")):
            if self.envelope_m[k] < c - tol:
                return False, f"{m} magnet {self.envelope_m[k] * 1e3:.1f} mm from the envelope"
            if self.zeta_phi_margin_m[k] < -tol:
                return False, f"{m} zeta beyond the zeta-phi bound"
            for j, name in enumerate(JOINTS):
                if self.limit_margin[k, j] < -tol:
                    return False, f"{m}.{name} outside its soft limits"
        if not self.magnets_separated:
            return False, "the magnets overlap"
        return True, "ok"


def clearance(cfg: SuiteConfig, joints: np.ndarray | dict) -> Clearance:
    """Exact limit and clearance checks of ``joints`` (2, 3)."""
    q = as_joints(joints)
    pk = packed(cfg)
    half = pk.dim / 2.0
    env = np.empty(2)
    P = np.empty((2, 3))
    RR = np.empty((2, 3, 3))
    for k in range(2):
        pose_kernel(q[k], pk.base_pos[k], pk.base_rot[k], pk.d3, pk.L1, P[k], RR[k])
        corners = P[k] + pk.corners @ RR[k].T
        env[k] = _hull_distance(np.ascontiguousarray(corners[:, :2])) - cfg.envelope.radius_m
    c = cfg.envelope.magnet_clearance_m
    sep = bool(_obb_separated(P[0], RR[0], half + c / 2, P[1], RR[1], half + c / 2))
    zb = cfg.manipulator.zeta_phi_bound
    zpm = np.array([zb.zeta_max(q[k, 2]) - q[k, 0] for k in range(2)])
    lb = pk.lb.reshape(2, 3)
    ub = pk.ub.reshape(2, 3)
    lim = np.minimum(q - lb, ub - q)
    return Clearance(env, sep, zpm, lim)


# --- the public solver ------------------------------------------------------------------


#: the strongest field a target may ask for, T: twice a Niobe-class system's 0.1 T, past
#: what two 300 kg magnets give at the heart from outside the patient envelope (derived)
MAX_FIELD_T = 0.2


def _check_inputs(
    cfg: SuiteConfig, direction, magnitude_T, point_m
) -> tuple[np.ndarray, float, np.ndarray]:
    d = np.asarray(direction, dtype=float)
    if d.shape != (3,) or not np.all(np.isfinite(d)):
        raise ValueError(f"direction must be 3 finite numbers; got {d.tolist()}")
    scale = float(np.max(np.abs(d)))
    if scale == 0.0:  # any other length is a direction (review: 1e-13 was taken for zero)
        raise ValueError("direction must not be the zero vector")
    d = d / scale  # its norm cannot overflow (1e200 would make it inf, and d / inf = 0)
    nd = float(np.linalg.norm(d))
    b = cfg.target.field_magnitude_T if magnitude_T is None else float(magnitude_T)
    if not (math.isfinite(b) and 0 < b <= MAX_FIELD_T):
        raise ValueError(f"magnitude_T must be in (0, {MAX_FIELD_T:g}] T; got {magnitude_T!r}")
    c0 = np.array(cfg.target.point_m, dtype=float)
    x = c0.copy() if point_m is None else np.asarray(point_m, dtype=float)
    if x.shape != (3,) or not np.all(np.isfinite(x)):
        raise ValueError(f"point_m must be 3 finite numbers; got {x.tolist()}")
    dist = float(np.linalg.norm(x - c0))
    if dist > cfg.target.navigation_radius_m + 1e-12:
        raise ValueError(
            f"point_m must lie within {cfg.target.navigation_radius_m} m of the target "
            f"{c0.tolist()}; got {dist:.4f} m"
        )
    return d / nd, b, x


def dipole_guess(cfg: SuiteConfig, bt: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A start from the dipole model: each magnet's moment along ``(3 r r' - I)^-1 B*``,
    at the distance where the two together give ``|B*|``; shape (2, 3)."""
    pk = packed(cfg)
    q = np.zeros((2, 3))
    bmag = float(np.linalg.norm(bt))
    for k in range(2):
        p = np.empty(3)
        R = np.empty((3, 3))
        pose_kernel(np.zeros(3), pk.base_pos[k], pk.base_rot[k], pk.d3, pk.L1, p, R)
        rvec = x - p
        rn = float(np.linalg.norm(rvec))
        rh = rvec / rn
        M = 3.0 * np.outer(rh, rh) - np.eye(3)
        m = np.linalg.solve(M, bt / bmag)
        gain = float(np.linalg.norm(M @ (m / np.linalg.norm(m))))
        m /= np.linalg.norm(m)
        mb = pk.base_rot[k].T @ m  # (cos phi cos theta, cos phi sin theta, -sin phi)
        phi = -math.asin(float(np.clip(mb[2], -1, 1)))
        theta = math.atan2(mb[1], mb[0])
        r_need = (MU0 * pk.moment_Am2 * gain / (4 * math.pi * bmag / 2)) ** (1 / 3)
        zeta = rn - r_need
        q[k] = (zeta, theta, phi)
    q = np.clip(q, pk.lb.reshape(2, 3), pk.ub.reshape(2, 3))
    zb = cfg.manipulator.zeta_phi_bound
    for k in range(2):
        q[k, 0] = min(q[k, 0], zb.zeta_max(q[k, 2]) - 0.01)
    return q


def _run(pk: Packed, q0: np.ndarray, qs: np.ndarray, bt: np.ndarray, x: np.ndarray,
         max_iter: int) -> tuple[np.ndarray, int]:  # fmt: skip
    qout = np.empty(6)
    tol_r = 1e-7 * float(np.linalg.norm(bt))
    it, _, _ = sqp_kernel(
        q0, qs, bt, x, pk.base_pos, pk.base_rot, pk.d3, pk.L1, pk.dim, pk.pol, pk.lb, pk.ub,
        pk.w2, pk.zp, pk.env_n, pk.env_r, pk.corners, max_iter, tol_r, 1e-4, qout,
    )  # fmt: skip
    return qout.reshape(2, 3), int(it)


def onto_limits(cfg: SuiteConfig, q: np.ndarray, tol: float = FEASIBILITY_TOL) -> np.ndarray:
    """``q`` (2, 3) with what the solver's last Gauss-Newton polish left past the soft
    limits or the zeta-phi bound, by at most ``tol``, put back on them.

    The polish solves the field equations without the inequalities, so a solution on the
    bound can end a few tens of nanometres past it (seen: 24 nm of zeta); moving it back
    changes the field by about 1e-7 of itself.  Anything farther out stays, and is
    judged infeasible by :meth:`Clearance.ok`."""
    out = np.array(q, dtype=float, copy=True)
    pk = packed(cfg)
    lo, hi = pk.lb.reshape(2, 3), pk.ub.reshape(2, 3)
    near = ((out < lo) & (out >= lo - tol)) | ((out > hi) & (out <= hi + tol))
    out = np.where(near, np.clip(out, lo, hi), out)
    zb = cfg.manipulator.zeta_phi_bound
    for k in range(out.shape[0]):
        zmax = zb.zeta_max(float(out[k, 2]))
        if zmax < out[k, 0] <= zmax + tol:
            out[k, 0] = zmax
    return out


def _evaluate(cfg: SuiteConfig, q: np.ndarray, b: np.ndarray, mag: float, x: np.ndarray):
    B = field_at(cfg, q, x)
    nB = float(np.linalg.norm(B))
    err = math.acos(float(np.clip(B @ b / nB, -1.0, 1.0))) if nB > 0 else math.pi
    ok_dir = err <= cfg.target.direction_tolerance_rad
    ok_mag = abs(nB - mag) <= cfg.target.magnitude_tolerance * mag
    ok_geo, why = clearance(cfg, q).ok(cfg)
    if not ok_geo:
        reason = why
    elif not (ok_dir and ok_mag):
        reason = (
            f"unreachable within the limits: best {nB * 1e3:.1f} mT of {mag * 1e3:.1f} mT, "
            f"{math.degrees(err):.2f} deg off"
        )
    else:
        reason = "ok"
    return B, nB, err, ok_geo and ok_dir and ok_mag, reason


def solve(
    cfg: SuiteConfig,
    direction,
    magnitude_T: float | None = None,
    point_m=None,
    current: np.ndarray | dict | None = None,
    *,
    max_iter: int = 60,
    restarts: bool = True,
    nearest_direction: bool = True,
) -> IKResult:
    """Joints of both manipulators that set the field at a point.

    Parameters
    ----------
    cfg : SuiteConfig
    direction : array-like, shape (3,)
        Field direction in the world (normalized here); zero or non-finite raises
        ``ValueError``.
    magnitude_T : float, optional
        |B| to set, T (default ``cfg.target.field_magnitude_T``).
    point_m : array-like, shape (3,), optional
        Where, within ``cfg.target.navigation_radius_m`` of the target (default: the
        target); outside raises ``ValueError``.
    current : ndarray (2, 3) or CONTRACT joints dict, optional
        Current joints (default home); the solution nearest to them is preferred and
        they are the first start.
    max_iter : int
        SQP iterations per start.
    restarts : bool
        If the start from ``current`` fails, try the dipole-model guess.
    nearest_direction : bool
        On failure, search the nearest direction reachable at this magnitude.

    Returns
    -------
    IKResult
    """
    t0 = time.perf_counter()
    b, mag, x = _check_inputs(cfg, direction, magnitude_T, point_m)
    pk = packed(cfg)
    qc = np.zeros((2, 3)) if current is None else as_joints(current)
    bt = mag * b
    q0 = qc.reshape(6).copy()
    q, iters = _run(pk, q0, q0, bt, x, max_iter)
    q = onto_limits(cfg, q)
    B, nB, err, ok, reason = _evaluate(cfg, q, b, mag, x)
    if not ok and restarts:
        # every start is run and the feasible solution nearest to the current joints
        # kept: the first to succeed can be a far local minimum (from random current
        # poses at 80 mT, 1 of the 2 restarted solves of 300 had a later start 0.43
        # nearer in the range-weighted norm)
        cost = math.inf
        for qs in _starts(cfg, bt, x):
            q2, it2 = _run(pk, q0, qs.reshape(6), bt, x, max_iter)
            q2 = onto_limits(cfg, q2)
            iters += it2
            r2 = _evaluate(cfg, q2, b, mag, x)
            c2 = float(np.sum(pk.w2 * (q2.reshape(6) - q0) ** 2))
            if r2[3]:
                if c2 < cost:
                    q, (B, nB, err, ok, reason), cost = q2, r2, c2
            elif not ok and r2[2] < err and clearance(cfg, q2).ok(cfg)[0]:
                q, (B, nB, err, ok, reason) = q2, r2
    res = IKResult(
        joints=q,
        success=bool(ok),
        reason=reason,
        field_T=B,
        direction_error_rad=float(err),
        magnitude_T=nB,
        nearest_feasible_direction=None,
        iterations=iters,
        solve_time_s=time.perf_counter() - t0,
        direction=b,
        point_m=x,
        magnitude_target_T=mag,
    )
    if not ok and nearest_direction:
        res = with_nearest_direction(cfg, res, qc, max_iter, t0)
    return res


def with_nearest_direction(
    cfg: SuiteConfig,
    res: IKResult,
    current: np.ndarray | dict | None = None,
    max_iter: int = 60,
    t0: float | None = None,
) -> IKResult:
    """``res`` (a failed :func:`solve` from ``current``) with its nearest feasible
    direction searched (what ``solve(..., nearest_direction=True)`` does), without solving
    the request again."""
    if res.success:
        return res
    t0 = time.perf_counter() - res.solve_time_s if t0 is None else t0
    q0 = (np.zeros((2, 3)) if current is None else as_joints(current)).reshape(6).copy()
    b, mag, x = res.direction, res.magnitude_target_T, res.point_m
    nfd, extra = _nearest_direction(cfg, packed(cfg), q0, res.joints, b, mag, x, max_iter)
    return replace(
        res,
        nearest_feasible_direction=nfd,
        iterations=res.iterations + extra,
        solve_time_s=time.perf_counter() - t0,
    )


def _starts(cfg: SuiteConfig, bt: np.ndarray, x: np.ndarray) -> list[np.ndarray]:
    g = dipole_guess(cfg, bt, x)
    out = [g]
    # the same with each theta turned half a revolution where the limits allow:
    # the dipole guess's mirror solutions
    for k in range(2):
        alt = g.copy()
        alt[k, 1] = alt[k, 1] - math.copysign(math.pi, alt[k, 1])
        alt[k, 2] = -alt[k, 2]
        out.append(alt)
    return out


def _feasible_at(cfg, pk, q0, qs, d, mag, x, max_iter):
    q, it = _run(pk, q0, qs.reshape(6), mag * d, x, max_iter)
    ok = _evaluate(cfg, q, d, mag, x)[3]
    return ok, q, it


def _reproducible(cfg, q0, d, mag, x) -> bool:
    """Whether :func:`solve` from ``q0`` (the caller's current joints) reaches ``d``: a
    direction offered as feasible must be one the user can then ask for."""
    return solve(cfg, d, mag, x, current=q0.reshape(2, 3), nearest_direction=False).success


def _nearest_direction(cfg, pk, q0, q_best, b, mag, x, max_iter):
    """Search cones of growing half-angle (2, 5, 10, 20, 35, 60, 90 deg; 8 azimuths) about
    ``b`` for a direction reachable at ``mag``, warm-started from the best iterate; in the
    first cone with a hit, refine every azimuth that hit by bisection on the angle (6
    halvings: better than 1/64 of the ring step) and offer the nearest of them.  (The
    first hit alone, refined, was up to 22 deg farther: 58.4 against 36.6 deg for
    (0.2, 1, 0.1) at 100 mT, tests/twin/test_ik.py.)"""
    iters = 0
    e1 = np.cross(b, [1.0, 0.0, 0.0] if abs(b[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(b, e1)

    def toward(angle, az):
        return math.cos(angle) * b + math.sin(angle) * (math.cos(az) * e1 + math.sin(az) * e2)

    def reachable(d, qs):  # (ok, joints, iterations)
        ok, q, it = _feasible_at(cfg, pk, q0, qs.reshape(6), d, mag, x, max_iter)
        return bool(ok and _reproducible(cfg, q0, d, mag, x)), q, it

    prev = 0.0
    for ang_deg in (2.0, 5.0, 10.0, 20.0, 35.0, 60.0, 90.0):
        a = math.radians(ang_deg)
        hits = []
        for az in np.linspace(0.0, 2 * math.pi, 8, endpoint=False):
            ok, q, it = reachable(toward(a, az), q_best)
            iters += it
            if ok:
                hits.append((float(az), q))
        if not hits:
            prev = a
            continue
        best = None  # (angle, azimuth) of the nearest hit refined so far
        for az, q in hits:
            lo, hi = prev, a
            for _ in range(6):
                mid = 0.5 * (lo + hi)
                ok, q2, it = reachable(toward(mid, az), q)
                iters += it
                if ok:
                    hi, q = mid, q2
                else:
                    lo = mid
            if best is None or hi < best[0]:
                best = (hi, az)
        assert best is not None
        d = toward(*best)
        return d / np.linalg.norm(d), iters
    return None, iters


# --- the peer and the benchmark ---------------------------------------------------------


def solve_peer(
    cfg: SuiteConfig,
    direction,
    magnitude_T: float | None = None,
    point_m=None,
    current: np.ndarray | dict | None = None,
) -> IKResult:
    """The same problem solved plainly: scipy SLSQP (numerical gradients) over magpylib's
    object interface (``Cuboid.move``/``getB`` per evaluation); the benchmark's peer."""
    import magpylib as magpy
    from scipy.optimize import minimize

    from twin.magnetics import to_magpylib

    t0 = time.perf_counter()
    b, mag, x = _check_inputs(cfg, direction, magnitude_T, point_m)
    pk = packed(cfg)
    qc = np.zeros((2, 3)) if current is None else as_joints(current)
    q0 = qc.reshape(6)
    w2 = pk.w2

    def field(v):
        objs = to_magpylib(magnets(cfg, v.reshape(2, 3)))
        return magpy.getB(objs, x, sumup=True)

    def eq(v):
        return (field(v) - mag * b) / mag

    def ineq(v):
        A = np.empty((30, 6))
        g = np.empty(30)
        _constraints(v, pk.base_pos, pk.base_rot, pk.d3, pk.L1, pk.lb, pk.ub, pk.zp,
                     pk.env_n, pk.env_r, pk.corners, A, g)  # fmt: skip
        return g[12:]

    res = minimize(
        lambda v: 0.5 * float(np.sum(w2 * (v - q0) ** 2)),
        q0,
        jac=lambda v: w2 * (v - q0),
        method="SLSQP",
        bounds=list(zip(pk.lb, pk.ub, strict=True)),
        constraints=[{"type": "eq", "fun": eq}, {"type": "ineq", "fun": ineq}],
        options={"maxiter": 200, "ftol": 1e-12},
    )
    q = res.x.reshape(2, 3)
    B, nB, err, ok, reason = _evaluate(cfg, q, b, mag, x)
    return IKResult(q, bool(ok), reason, B, float(err), nB, None, int(res.nit),
                    time.perf_counter() - t0, b, x, mag)  # fmt: skip


def random_directions(n: int, seed: int) -> np.ndarray:
    """``n`` directions uniform on the sphere, shape (n, 3), seeded."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _rotate_toward(d: np.ndarray, angle: float, rng: np.random.Generator) -> np.ndarray:
    e = rng.normal(size=3)
    e -= (e @ d) * d
    e /= np.linalg.norm(e)
    return math.cos(angle) * d + math.sin(angle) * e


def bench_ik(cfg: SuiteConfig | None = None, n: int = 200, n_peer: int = 20, seed: int = 4) -> dict:
    """Timings of the IK (issue 4 item 2) beside the scipy + magpylib-object peer.

    Warm: from a solution for direction d, solve for d turned by 1 deg.  Cold: from home.
    Returns a dict of medians and 99th percentiles (s), success counts and the ratio of
    the peer's median cold time to ours.
    """
    from twin.config import DEFAULT_SUITE, load_suite

    cfg = load_suite(DEFAULT_SUITE) if cfg is None else cfg
    rng = np.random.default_rng(seed + 1)  # not the stream of the directions themselves
    dirs = random_directions(n, seed)
    solve(cfg, dirs[0])  # compile
    cold, warm, sols = [], [], []
    ok_cold = ok_warm = 0
    for d in dirs:
        r = solve(cfg, d)
        cold.append(r.solve_time_s)
        ok_cold += r.success
        sols.append(r)
    for d, r in zip(dirs, sols, strict=True):
        d2 = _rotate_toward(d, math.radians(1.0), rng)
        rw = solve(cfg, d2, current=r.joints)
        warm.append(rw.solve_time_s)
        ok_warm += rw.success
    peer_cold, peer_warm = [], []
    ok_peer = 0
    for d, r in zip(dirs[:n_peer], sols[:n_peer], strict=True):
        p = solve_peer(cfg, d)
        peer_cold.append(p.solve_time_s)
        ok_peer += p.success
        d2 = _rotate_toward(d, math.radians(1.0), rng)
        peer_warm.append(solve_peer(cfg, d2, current=r.joints).solve_time_s)
    c, w = np.array(cold), np.array(warm)
    pc, pw = np.array(peer_cold), np.array(peer_warm)
    return {
        "name": "ik",
        "n": n,
        "warm_median_s": float(np.median(w)),
        "warm_p99_s": float(np.percentile(w, 99)),
        "cold_median_s": float(np.median(c)),
        "cold_p99_s": float(np.percentile(c, 99)),
        "success_cold": int(ok_cold),
        "success_warm": int(ok_warm),
        "peer": "scipy.optimize SLSQP + magpylib object getB",
        "peer_n": n_peer,
        "peer_warm_median_s": float(np.median(pw)),
        "peer_cold_median_s": float(np.median(pc)),
        "peer_success_cold": int(ok_peer),
        "ratio_warm_median": float(np.median(pw) / np.median(w)),
        "ratio_cold_median": float(np.median(pc) / np.median(c)),
        "targets": {"warm_median_s": 0.002, "warm_p99_s": 0.005, "cold_p99_s": 0.05},
    }


# numba's cache tracks this file only; kinematics and field are compiled into the SQP
invalidate_on_change(__name__, [_kinematics.__file__, _magnetics.__file__])
