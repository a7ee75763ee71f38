"""The field of both magnets, the force and torque between them, and the joint torques.

Three levels, as magpylib has them:

* raw numba kernels (``*_kernel``), no checks: the exact field of a homogeneously
  magnetized cuboid (the surface-charge closed form magpylib's
  ``magnet_cuboid_Bfield`` evaluates, ported line by line), its gradient, the field of
  both magnets at a point and its Jacobian with respect to the six joints, and the force
  and torque between the magnets by surface-charge quadrature;
* checked functions over a :class:`~twin.config.SuiteConfig` and joints of shape (2, 3):
  :func:`magnets`, :func:`field_at`, :func:`force_torque`, :func:`joint_torques`,
  :func:`magnetic_surrogate`, :func:`field_contour`;
* magpylib objects (:func:`to_magpylib`) for the references the tests compare with.

Every magnet is one uniformly magnetized cuboid (``cfg.magnet``); its frame is the
paper's Fig. 1 frame at the magnet centre, turned into the world by
:func:`twin.kinematics.magnet_poses`.  Joint order per manipulator: zeta, theta, phi;
``q_all`` is (left zeta, theta, phi, right zeta, theta, phi).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from servo.numba_cache import invalidate_on_change
from servo.sources import ConfigError
from twin import kinematics as _kinematics
from twin.config import MANIPULATORS, SuiteConfig
from twin.kinematics import Geometry, as_joints, geometry, pose_jacobian_kernel, pose_kernel

MU0 = 4e-7 * math.pi * 1.00000000055  # CODATA 2018 mu_0, as scipy.constants.mu_0
FOUR_PI = 4.0 * math.pi


def _check_cuboid(cfg: SuiteConfig) -> None:
    if cfg.magnet.shape != "cuboid":
        raise ConfigError(
            f"magnet.shape must be 'cuboid' for the twin's field kernels; got {cfg.magnet.shape!r}"
        )


# --- raw kernels ------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _at2(y, x):
    return math.atan2(y, x)


@njit(cache=True, nogil=True)
def cuboid_b_kernel(x0, y0, z0, a2, b2, c2, jx, jy, jz):
    """B (T) at local point (x0, y0, z0) of a cuboid with sides (a2, b2, c2) centred at
    the origin, axes along the sides, polarization (jx, jy, jz) T.

    A port of magpylib 6.3 ``magnet_cuboid_Bfield`` (Yang 1990, Camacho 2013) for one
    observer, with the same mapping to the bottom quadrant that avoids indeterminate
    forms.  Not valid on an edge or corner (returns whatever the formula gives).
    """
    a, b, c = a2 / 2.0, b2 / 2.0, c2 / 2.0
    x, y, z = x0, y0, z0
    s00 = s01 = s02 = s10 = s11 = s12 = s20 = s21 = s22 = 1.0
    if x < 0:
        x = -x
        s01, s02, s10, s20 = -s01, -s02, -s10, -s20
    if y > 0:
        y = -y
        s01, s10, s12, s21 = -s01, -s10, -s12, -s21
    if z > 0:
        z = -z
        s02, s12, s20, s21 = -s02, -s12, -s20, -s21
    xma, xpa = x - a, x + a
    ymb, ypb = y - b, y + b
    zmc, zpc = z - c, z + c
    xma2, xpa2 = xma * xma, xpa * xpa
    ymb2, ypb2 = ymb * ymb, ypb * ypb
    zmc2, zpc2 = zmc * zmc, zpc * zpc
    mmm = math.sqrt(xma2 + ymb2 + zmc2)
    pmp = math.sqrt(xpa2 + ymb2 + zpc2)
    pmm = math.sqrt(xpa2 + ymb2 + zmc2)
    mmp = math.sqrt(xma2 + ymb2 + zpc2)
    mpm = math.sqrt(xma2 + ypb2 + zmc2)
    ppp = math.sqrt(xpa2 + ypb2 + zpc2)
    ppm = math.sqrt(xpa2 + ypb2 + zmc2)
    mpp = math.sqrt(xma2 + ypb2 + zpc2)

    ff2x = math.log((xma + mmm) * (xpa + ppm) * (xpa + pmp) * (xma + mpp)) - math.log(
        (xpa + pmm) * (xma + mpm) * (xma + mmp) * (xpa + ppp)
    )
    ff2y = math.log((-ymb + mmm) * (-ypb + ppm) * (-ymb + pmp) * (-ypb + mpp)) - math.log(
        (-ymb + pmm) * (-ypb + mpm) * (ymb - mmp) * (ypb - ppp)
    )
    ff2z = math.log((-zmc + mmm) * (-zmc + ppm) * (-zpc + pmp) * (-zpc + mpp)) - math.log(
        (-zmc + pmm) * (zmc - mpm) * (-zpc + mmp) * (zpc - ppp)
    )
    ff1x = (
        _at2(ymb * zmc, xma * mmm)
        - _at2(ymb * zmc, xpa * pmm)
        - _at2(ypb * zmc, xma * mpm)
        + _at2(ypb * zmc, xpa * ppm)
        - _at2(ymb * zpc, xma * mmp)
        + _at2(ymb * zpc, xpa * pmp)
        + _at2(ypb * zpc, xma * mpp)
        - _at2(ypb * zpc, xpa * ppp)
    )
    ff1y = (
        _at2(xma * zmc, ymb * mmm)
        - _at2(xpa * zmc, ymb * pmm)
        - _at2(xma * zmc, ypb * mpm)
        + _at2(xpa * zmc, ypb * ppm)
        - _at2(xma * zpc, ymb * mmp)
        + _at2(xpa * zpc, ymb * pmp)
        + _at2(xma * zpc, ypb * mpp)
        - _at2(xpa * zpc, ypb * ppp)
    )
    ff1z = (
        _at2(xma * ymb, zmc * mmm)
        - _at2(xpa * ymb, zmc * pmm)
        - _at2(xma * ypb, zmc * mpm)
        + _at2(xpa * ypb, zmc * ppm)
        - _at2(xma * ymb, zpc * mmp)
        + _at2(xpa * ymb, zpc * pmp)
        + _at2(xma * ypb, zpc * mpp)
        - _at2(xpa * ypb, zpc * ppp)
    )
    bx = jx * ff1x * s00 + jy * ff2z * s10 + jz * ff2y * s20
    by = jx * ff2z * s01 + jy * ff1y * s11 - jz * ff2x * s21
    bz = jx * ff2y * s02 - jy * ff2x * s12 + jz * ff1z * s22
    return bx / FOUR_PI, by / FOUR_PI, bz / FOUR_PI


@njit(cache=True, nogil=True)
def magnet_b_kernel(obs, p, R, dim, pol, out):
    """Add to ``out`` (3,) the world field (T) at ``obs`` (3,) of one cuboid at centre
    ``p`` (3,) with rotation ``R`` (3, 3) (magnet frame to world)."""
    dx, dy, dz = obs[0] - p[0], obs[1] - p[1], obs[2] - p[2]
    lx = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
    ly = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
    lz = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
    bx, by, bz = cuboid_b_kernel(lx, ly, lz, dim[0], dim[1], dim[2], pol[0], pol[1], pol[2])
    for i in range(3):
        out[i] += R[i, 0] * bx + R[i, 1] * by + R[i, 2] * bz


@njit(cache=True, nogil=True)
def magnet_b_grad_kernel(obs, p, R, dim, pol, B, G, h):
    """World field ``B`` (3,) and gradient ``G`` (3, 3), ``G[i, j] = dB_i/dx_j`` (T/m),
    of one cuboid at ``obs``; the gradient by central differences of step ``h`` (m),
    error O(h^2 / r^2) relative."""
    for i in range(3):
        B[i] = 0.0
    magnet_b_kernel(obs, p, R, dim, pol, B)
    tp = np.empty(3)
    bp = np.empty(3)
    bm = np.empty(3)
    for j in range(3):
        for i in range(3):
            tp[i] = obs[i]
            bp[i] = 0.0
            bm[i] = 0.0
        tp[j] = obs[j] + h
        magnet_b_kernel(tp, p, R, dim, pol, bp)
        tp[j] = obs[j] - h
        magnet_b_kernel(tp, p, R, dim, pol, bm)
        for i in range(3):
            G[i, j] = (bp[i] - bm[i]) / (2.0 * h)


@njit(cache=True, nogil=True)
def field_and_jacobian_kernel(q, obs, base_pos, base_rot, d3, L1, dim, pol, B, JB, P, RR, h):
    """Field of both magnets at ``obs`` and its Jacobian over the six joints.

    Parameters
    ----------
    q : ndarray, shape (2, 3)
        Joints (zeta, theta, phi) of left and right.
    obs : ndarray, shape (3,)
        Observer, m.
    B : ndarray, shape (3,)
        Output: field, T.
    JB : ndarray, shape (3, 6)
        Output: dB/dq_all (T per m or rad).
    P, RR : ndarray, shape (2, 3) and (2, 3, 3)
        Output: magnet centres and rotations.

    Notes
    -----
    With ``x_loc = R^T (x - p)`` and ``B = R B_loc(x_loc)``, a joint rate with linear
    velocity ``v`` of the centre and angular velocity ``w`` gives
    ``dB = w x B_k - G_k (w x (x - p) + v)``, ``G_k`` the world gradient of magnet k.
    """
    Bk = np.empty(3)
    G = np.empty((3, 3))
    Jv = np.empty((3, 3))
    Jw = np.empty((3, 3))
    for i in range(3):
        B[i] = 0.0
    for k in range(2):
        pose_kernel(q[k], base_pos[k], base_rot[k], d3, L1, P[k], RR[k])
        pose_jacobian_kernel(q[k], base_rot[k], d3, Jv, Jw)
        magnet_b_grad_kernel(obs, P[k], RR[k], dim, pol, Bk, G, h)
        rx, ry, rz = obs[0] - P[k, 0], obs[1] - P[k, 1], obs[2] - P[k, 2]
        for i in range(3):
            B[i] += Bk[i]
        for j in range(3):
            wx, wy, wz = Jw[0, j], Jw[1, j], Jw[2, j]
            ux = wy * rz - wz * ry + Jv[0, j]
            uy = wz * rx - wx * rz + Jv[1, j]
            uz = wx * ry - wy * rx + Jv[2, j]
            c0 = wy * Bk[2] - wz * Bk[1]
            c1 = wz * Bk[0] - wx * Bk[2]
            c2 = wx * Bk[1] - wy * Bk[0]
            JB[0, 3 * k + j] = c0 - (G[0, 0] * ux + G[0, 1] * uy + G[0, 2] * uz)
            JB[1, 3 * k + j] = c1 - (G[1, 0] * ux + G[1, 1] * uy + G[1, 2] * uz)
            JB[2, 3 * k + j] = c2 - (G[2, 0] * ux + G[2, 1] * uy + G[2, 2] * uz)


@njit(cache=True, nogil=True)
def field_points_kernel(P, RR, dim, pol, pts, out):
    """Field (T) of both magnets (centres ``P`` (2, 3), rotations ``RR`` (2, 3, 3)) at
    ``pts`` (N, 3) into ``out`` (N, 3)."""
    for n in range(pts.shape[0]):
        for i in range(3):
            out[n, i] = 0.0
        for k in range(2):
            magnet_b_kernel(pts[n], P[k], RR[k], dim, pol, out[n])


def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [-1, 1]."""
    x, w = np.polynomial.legendre.leggauss(n)
    return x, w


@njit(cache=True, nogil=True)
def force_torque_kernel(pT, RT, pS, RS, dim, pol, gx, gw, F, T):
    """Force ``F`` (N) and torque ``T`` (N·m, about the target's centre) on the target
    cuboid (``pT``, ``RT``) in the field of the source cuboid (``pS``, ``RS``).

    Notes
    -----
    The target is its surface charge ``sigma = J.n / mu0`` (A/m) on each face; outside
    the source ``B = mu0 H``, so ``dF = (J.n / mu0) B_S dA`` and
    ``T = sum (r - pT) x dF``.  For a field that is curl-free in the target (the
    source outside it) the charge and current models give the same total force and
    torque.  Each face is integrated by an n x n Gauss-Legendre rule (``gx``, ``gw``).
    """
    for i in range(3):
        F[i] = 0.0
        T[i] = 0.0
    half = np.empty(3)
    for i in range(3):
        half[i] = dim[i] / 2.0
    pt = np.empty(3)
    bs = np.empty(3)
    ng = gx.shape[0]
    for ax in range(3):  # face normal along local axis ax
        if pol[ax] == 0.0:
            continue
        u = (ax + 1) % 3
        v = (ax + 2) % 3
        jac = half[u] * half[v]
        for sgn in (-1.0, 1.0):
            sigma = sgn * pol[ax] / MU0
            for iu in range(ng):
                for iv in range(ng):
                    loc0 = 0.0
                    loc1 = 0.0
                    loc2 = 0.0
                    lu = gx[iu] * half[u]
                    lv = gx[iv] * half[v]
                    la = sgn * half[ax]
                    if ax == 0:
                        loc0, loc1, loc2 = la, lu, lv
                    elif ax == 1:
                        loc0, loc1, loc2 = lv, la, lu
                    else:
                        loc0, loc1, loc2 = lu, lv, la
                    for i in range(3):
                        pt[i] = pT[i] + RT[i, 0] * loc0 + RT[i, 1] * loc1 + RT[i, 2] * loc2
                        bs[i] = 0.0
                    magnet_b_kernel(pt, pS, RS, dim, pol, bs)
                    wgt = sigma * gw[iu] * gw[iv] * jac
                    fx, fy, fz = wgt * bs[0], wgt * bs[1], wgt * bs[2]
                    F[0] += fx
                    F[1] += fy
                    F[2] += fz
                    rx, ry, rz = pt[0] - pT[0], pt[1] - pT[1], pt[2] - pT[2]
                    T[0] += ry * fz - rz * fy
                    T[1] += rz * fx - rx * fz
                    T[2] += rx * fy - ry * fx


@njit(cache=True, nogil=True)
def joint_torques_kernel(q, base_pos, base_rot, d3, L1, dim, pol, gx, gw, out):
    """Generalized magnetic forces ``out`` (2, 3) on (zeta N, theta N·m, phi N·m) of both
    manipulators at joints ``q`` (2, 3), by virtual work: ``T_j = F . dp/dq_j + tau . w_j``
    with the force on each magnet's centre and the torque about it.

    One quadrature, on the right magnet; the left's force and torque follow from the
    balance of the pair (the magnets are each other's only sources): ``F_L = -F_R`` and
    ``tau_L = -tau_R - (p_R - p_L) x F_R`` about their centres.  The second quadrature it
    replaces agreed with that to its own error (test_magnetics: the forces to 1e-8, the
    moments to 1e-6 of the force scale, at 6 points)."""
    P = np.empty((2, 3))
    RR = np.empty((2, 3, 3))
    for k in range(2):
        pose_kernel(q[k], base_pos[k], base_rot[k], d3, L1, P[k], RR[k])
    F = np.empty((2, 3))
    T = np.empty((2, 3))
    force_torque_kernel(P[1], RR[1], P[0], RR[0], dim, pol, gx, gw, F[1], T[1])
    dx, dy, dz = P[1, 0] - P[0, 0], P[1, 1] - P[0, 1], P[1, 2] - P[0, 2]
    fx, fy, fz = F[1, 0], F[1, 1], F[1, 2]
    F[0, 0], F[0, 1], F[0, 2] = -fx, -fy, -fz
    T[0, 0] = -T[1, 0] - (dy * fz - dz * fy)
    T[0, 1] = -T[1, 1] - (dz * fx - dx * fz)
    T[0, 2] = -T[1, 2] - (dx * fy - dy * fx)
    Jv = np.empty((3, 3))
    Jw = np.empty((3, 3))
    for k in range(2):
        pose_jacobian_kernel(q[k], base_rot[k], d3, Jv, Jw)
        for j in range(3):
            out[k, j] = (
                F[k, 0] * Jv[0, j]
                + F[k, 1] * Jv[1, j]
                + F[k, 2] * Jv[2, j]
                + T[k, 0] * Jw[0, j]
                + T[k, 1] * Jw[1, j]
                + T[k, 2] * Jw[2, j]
            )


# --- checked functions ------------------------------------------------------------------
@dataclass(frozen=True)
class MagnetArrays:
    """The magnet's shape as arrays for the kernels: sides ``dim`` (3,) m and
    polarization ``pol`` (3,) T in the magnet frame."""

    dim: np.ndarray
    pol: np.ndarray


def magnet_arrays(cfg: SuiteConfig) -> MagnetArrays:
    """Kernel arrays of ``cfg.magnet``; raises ConfigError for a shape the kernels lack."""
    _check_cuboid(cfg)
    return MagnetArrays(
        np.array(cfg.magnet.dimension_m, dtype=float),
        np.array(cfg.magnet.polarization_T, dtype=float),
    )


def magnets(cfg: SuiteConfig, joints: np.ndarray | dict) -> list[dict]:
    """The uniformly magnetized primitives of both magnets at ``joints`` (CONTRACT.md).

    Returns
    -------
    list of dict
        One entry per primitive: ``manipulator``, ``shape``, ``dimension_m``,
        ``polarization_T`` (magnet frame), ``position_m`` and ``rotation`` (magnet frame
        to world, row-major), all plain lists, in magpylib's conventions.
    """
    q = as_joints(joints)
    g = geometry(cfg)
    out = []
    for k, name in enumerate(MANIPULATORS):
        p = np.empty(3)
        R = np.empty((3, 3))
        pose_kernel(q[k], g.base_pos[k], g.base_rot[k], g.d3, g.L1, p, R)
        out.append(
            {
                "manipulator": name,
                "shape": cfg.magnet.shape,
                "dimension_m": [float(x) for x in cfg.magnet.dimension_m],
                "polarization_T": [float(x) for x in cfg.magnet.polarization_T],
                "position_m": p.tolist(),
                "rotation": R.tolist(),
            }
        )
    return out


def to_magpylib(primitives: list[dict]) -> list:
    """magpylib objects for a CONTRACT ``magnets`` list (the tests' reference)."""
    import magpylib as magpy
    from scipy.spatial.transform import Rotation

    objs = []
    for m in primitives:
        rot = Rotation.from_matrix(np.array(m["rotation"]))
        o: magpy.magnet.Cuboid | magpy.magnet.Cylinder
        if m["shape"] == "cuboid":
            o = magpy.magnet.Cuboid(
                dimension=m["dimension_m"],
                polarization=m["polarization_T"],
                position=m["position_m"],
                orientation=rot,
            )
        else:
            o = magpy.magnet.Cylinder(
                dimension=m["dimension_m"],
                polarization=m["polarization_T"],
                position=m["position_m"],
                orientation=rot,
            )
        objs.append(o)
    return objs


def field_from_primitives(primitives: list[dict], points: np.ndarray) -> np.ndarray:
    """Field (T) of a CONTRACT ``magnets`` list at ``points`` (N, 3) through magpylib's
    functional interface (``magpylib.func``); shape (N, 3)."""
    from magpylib.func import cuboid_field, cylinder_field
    from scipy.spatial.transform import Rotation

    pts = np.atleast_2d(np.asarray(points, dtype=float))
    B = np.zeros_like(pts)
    for m in primitives:
        n = len(pts)
        rot = Rotation.from_matrix(np.repeat(np.array(m["rotation"])[None], n, axis=0))
        fn = cuboid_field if m["shape"] == "cuboid" else cylinder_field
        B += fn(
            "B",
            observers=pts,
            dimensions=np.repeat(np.array(m["dimension_m"])[None], n, axis=0),
            polarizations=np.repeat(np.array(m["polarization_T"])[None], n, axis=0),
            positions=np.repeat(np.array(m["position_m"])[None], n, axis=0),
            orientations=rot,
            squeeze=False,
        ).reshape(n, 3)
    return B


#: geometry and magnet arrays per config object (the config held, so its id stays its own)
_FIELD_ARRAYS: dict[int, tuple[SuiteConfig, Geometry, MagnetArrays]] = {}


def kernel_arrays(cfg: SuiteConfig) -> tuple[Geometry, MagnetArrays]:
    """:func:`geometry` and :func:`magnet_arrays` of ``cfg``, made once per config object
    (``twin.ik.packed`` builds on them): rebuilt on every call they were a third of
    ``field_at``'s time, which a field plan calls about 70 times."""
    hit = _FIELD_ARRAYS.get(id(cfg))
    if hit is not None and hit[0] is cfg:
        return hit[1], hit[2]
    g, ma = geometry(cfg), magnet_arrays(cfg)
    _FIELD_ARRAYS[id(cfg)] = (cfg, g, ma)
    return g, ma


def field_at(cfg: SuiteConfig, joints: np.ndarray | dict, points: np.ndarray) -> np.ndarray:
    """Field (T) of both magnets at ``points`` (3,) or (N, 3), same shape out."""
    q = as_joints(joints)
    pts = np.asarray(points, dtype=float)
    flat = np.ascontiguousarray(np.atleast_2d(pts))
    if flat.ndim != 2 or flat.shape[1] != 3:
        raise ValueError(f"points must have shape (3,) or (N, 3); got {pts.shape}")
    g, ma = kernel_arrays(cfg)
    P = np.empty((2, 3))
    RR = np.empty((2, 3, 3))
    for k in range(2):
        pose_kernel(q[k], g.base_pos[k], g.base_rot[k], g.d3, g.L1, P[k], RR[k])
    out = np.empty_like(flat)
    field_points_kernel(P, RR, ma.dim, ma.pol, flat, out)
    return out.reshape(pts.shape)


def field_jacobian(
    cfg: SuiteConfig, joints: np.ndarray | dict, point: np.ndarray, h: float = 1e-5
) -> tuple[np.ndarray, np.ndarray]:
    """Field ``B`` (3,) at ``point`` and its Jacobian ``dB/dq_all`` (3, 6), T per m or rad."""
    q = as_joints(joints)
    g = geometry(cfg)
    ma = magnet_arrays(cfg)
    B = np.empty(3)
    JB = np.empty((3, 6))
    field_and_jacobian_kernel(
        q, np.asarray(point, dtype=float), g.base_pos, g.base_rot, g.d3, g.L1,
        ma.dim, ma.pol, B, JB, np.empty((2, 3)), np.empty((2, 3, 3)), h,
    )  # fmt: skip
    return B, JB


DEFAULT_QUADRATURE = 6  # Gauss points per face side; see docs/magnetics.md for convergence


@dataclass(frozen=True)
class ForceTorque:
    """Force (N) on each magnet and torque (N·m) about its centre, rows left, right.

    Attributes
    ----------
    force_N : ndarray, shape (2, 3)
    torque_Nm : ndarray, shape (2, 3)
    """

    force_N: np.ndarray
    torque_Nm: np.ndarray


def force_torque(
    cfg: SuiteConfig, joints: np.ndarray | dict, n_quad: int = DEFAULT_QUADRATURE
) -> ForceTorque:
    """Force and torque of each magnet in the other's field (surface-charge quadrature)."""
    q = as_joints(joints)
    g = geometry(cfg)
    ma = magnet_arrays(cfg)
    gx, gw = gauss_legendre(n_quad)
    P = np.empty((2, 3))
    RR = np.empty((2, 3, 3))
    for k in range(2):
        pose_kernel(q[k], g.base_pos[k], g.base_rot[k], g.d3, g.L1, P[k], RR[k])
    F = np.empty((2, 3))
    T = np.empty((2, 3))
    for k in range(2):
        s = 1 - k
        force_torque_kernel(P[k], RR[k], P[s], RR[s], ma.dim, ma.pol, gx, gw, F[k], T[k])
    return ForceTorque(F, T)


def joint_torques(
    cfg: SuiteConfig, joints: np.ndarray | dict, n_quad: int = DEFAULT_QUADRATURE
) -> np.ndarray:
    """Magnetic generalized forces T_m(q) of both manipulators, shape (2, 3):
    (zeta N, theta N·m, phi N·m) per row (left, right), positive in the joint's sense."""
    q = as_joints(joints)
    g = geometry(cfg)
    ma = magnet_arrays(cfg)
    gx, gw = gauss_legendre(n_quad)
    out = np.empty((2, 3))
    joint_torques_kernel(q, g.base_pos, g.base_rot, g.d3, g.L1, ma.dim, ma.pol, gx, gw, out)
    return out


@njit(cache=True, nogil=True)
def _surrogate_kernel(q, base_pos, base_rot, d3, L1, dim, pol, gx, gw, steps, T0, J):
    joint_torques_kernel(q, base_pos, base_rot, d3, L1, dim, pol, gx, gw, T0)
    qp = q.copy()
    tp = np.empty((2, 3))
    for c in range(6):
        k, j = c // 3, c % 3
        h = steps[j]
        qp[k, j] = q[k, j] + h
        joint_torques_kernel(qp, base_pos, base_rot, d3, L1, dim, pol, gx, gw, tp)
        qp[k, j] = q[k, j]
        for a in range(2):
            for b in range(3):
                J[a, b, c] = (tp[a, b] - T0[a, b]) / h


#: forward-difference steps of the surrogate's Jacobian (m, rad, rad): 7 evaluations of
#: the model, not the 13 of central differences.  The model is smooth in the joints (a
#: fixed quadrature), so the step can be small: against central differences at 1e-4 it is
#: about half as far off as central differences at 1e-3 (the steps before), e.g. 0.0044
#: against 0.0086 (N/m, N·m/rad; entries up to 1445) over 30 random poses at 3 Gauss
#: points (docs/benchmarks.md); tests/twin/test_magnetics.py checks 4 poses to 0.01.
SURROGATE_STEPS = np.array([1e-6, 1e-6, 1e-6])


def magnetic_surrogate(
    cfg: SuiteConfig, joints_all: np.ndarray, n_quad: int = DEFAULT_QUADRATURE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First-order surrogate of the magnetic joint torques for the compiled servo loop.

    Parameters
    ----------
    cfg : SuiteConfig
    joints_all : ndarray, shape (2, 3)
        Linearization point: (zeta m, theta rad, phi rad) of left and right.

    Returns
    -------
    T0 : ndarray, shape (2, 3)
        T_m at the linearization point (zeta N, theta N·m, phi N·m).
    q_lin : ndarray, shape (6,)
        The linearization point flattened: left (zeta, theta, phi), right (...).
    J : ndarray, shape (2, 3, 6)
        ``J[k, j, c] = dT_m[k, j] / dq_all[c]``.

    Notes
    -----
    ``T_m(q) ~= T0 + J @ (q_all - q_lin)``; ``J`` by forward differences of the full
    quadrature model (steps :data:`SURROGATE_STEPS`).  Cost about 0.7 ms (7 evaluations at the
    default 6 Gauss points, and the set-up of their arrays);
    its error over one planner period of motion is in docs/magnetics.md.
    """
    q = as_joints(joints_all)
    g = geometry(cfg)
    ma = magnet_arrays(cfg)
    gx, gw = gauss_legendre(n_quad)
    T0 = np.empty((2, 3))
    J = np.empty((2, 3, 6))
    _surrogate_kernel(q, g.base_pos, g.base_rot, g.d3, g.L1, ma.dim, ma.pol, gx, gw,
                      SURROGATE_STEPS, T0, J)  # fmt: skip
    return T0, q.reshape(6).copy(), J


def motor_torques(cfg: SuiteConfig, joint_torque: np.ndarray) -> np.ndarray:
    """Joint generalized forces (2, 3) referred to the motor shafts (N·m), the static
    share each motor carries: zeta F/(N_Z P), theta T/(N_T1 N_T2), phi T/(N_P r_phi/r_alpha).

    The Theta motor also sees (1 - N_P) T_P through the Phi case coupling (eq. (5)); this
    function reports the direct share only.
    """
    m = cfg.manipulator.mechanism
    ratio = np.array([m.N_Z * m.P, m.N_T1 * m.N_T2, m.N_P * m.r_phi / m.r_alpha])
    return np.asarray(joint_torque) / ratio


# --- the 0.5 mT contour -----------------------------------------------------------------
@dataclass(frozen=True)
class FieldContour:
    """Lines where |B| equals ``level_T`` in three planes through the target.

    Attributes
    ----------
    level_T : float
    planes : dict[str, list[ndarray]]
        ``"xy"``, ``"xz"``, ``"yz"``: polylines, each of shape (K, 3), world m.
    max_distance_m : float
        Farthest point of any line from the target, m: the extent in these three planes
        through the target, not of the surface in 3D, which reaches further where its
        farthest lobe lies off them (for the (1, 1, 1) 80 mT pose: 3.16 m in the planes,
        3.28 m over 20 000 directions; review, 2026-12-20).
    """

    level_T: float
    planes: dict
    max_distance_m: float


def field_contour(
    cfg: SuiteConfig,
    joints: np.ndarray | dict,
    level_T: float | None = None,
    half_extent_m: float = 4.0,
    n: int = 201,
) -> FieldContour:
    """The |B| = ``level_T`` contour (default ``cfg.safety.pacemaker_line_T``) in the
    planes z = 0, y = 0, x = 0 through the target, on an n x n grid of
    ``2 half_extent_m`` side, by contourpy's marching squares."""
    import contourpy

    level = float(cfg.safety.pacemaker_line_T if level_T is None else level_T)
    c0 = np.array(cfg.target.point_m, dtype=float)
    s = np.linspace(-half_extent_m, half_extent_m, n)
    U, V = np.meshgrid(s, s)
    planes: dict[str, list[np.ndarray]] = {}
    far = 0.0
    for name, (iu, iv) in {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}.items():
        pts = np.zeros((n * n, 3))
        pts[:, iu] = U.ravel()
        pts[:, iv] = V.ravel()
        pts += c0
        mag = np.linalg.norm(field_at(cfg, joints, pts), axis=1).reshape(n, n)
        gen = contourpy.contour_generator(s, s, mag)
        lines = []
        for ln in gen.lines(level):
            ln = np.asarray(ln)
            p3 = np.zeros((len(ln), 3))
            p3[:, iu] = ln[:, 0]
            p3[:, iv] = ln[:, 1]
            p3 += c0
            lines.append(p3)
            far = max(far, float(np.max(np.linalg.norm(p3 - c0, axis=1))))
        planes[name] = lines
    return FieldContour(level, planes, far)


# numba's cache tracks this file only; the kinematics are compiled into the field kernels
invalidate_on_change(__name__, [_kinematics.__file__])
