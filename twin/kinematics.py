"""Forward kinematics of the two manipulators: base pose and joints to magnet pose.

Frames (CONTRACT.md, docs/architecture.md)
-------------------------------------------
The base frame of a manipulator is ``R_base = R_y(yaw) R_x(gamma)`` about its origin
``base.position_m``; its z axis is the pod axis (toward the patient), y up at gamma = 0.
In the base frame the magnet centre is ``R_z(theta) R_y(phi) (0, 0, -d3) + (0, 0, zeta - L1)``
and the magnet's orientation is ``R_z(theta) R_y(phi)`` (the paper's Fig. 1; see
:mod:`servo.dynamics`).  So in the world

    p = p_base + R_base (R_z(theta) R_y(phi) (0, 0, -d3) + (0, 0, zeta - L1))
    R = R_base R_z(theta) R_y(phi)

Three levels, as magpylib has them: raw numba kernels over flat arrays (``*_kernel``),
checked functions over a :class:`~twin.config.SuiteConfig`, and :class:`MagnetPose`.

Joints are ``(zeta, theta, phi)`` per manipulator in m, rad, rad; both manipulators
together are an array of shape (2, 3), rows ``left``, ``right`` (:data:`MANIPULATORS`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from twin.config import MANIPULATORS, SuiteConfig

JOINTS = ("zeta", "theta", "phi")


# --- elementary rotations ---------------------------------------------------------------
def rot_x(a: float) -> np.ndarray:
    """Rotation by ``a`` rad about x, shape (3, 3)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Rotation by ``a`` rad about y, shape (3, 3)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation by ``a`` rad about z, shape (3, 3)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def base_rotation(yaw: float, gamma: float) -> np.ndarray:
    """``R_base = R_y(yaw) R_x(gamma)``: base frame to world, shape (3, 3)."""
    return rot_y(yaw) @ rot_x(gamma)


# --- packed geometry for the kernels ----------------------------------------------------
@dataclass(frozen=True)
class Geometry:
    """Both manipulators' kinematic constants as arrays for the kernels.

    Attributes
    ----------
    base_pos : ndarray, shape (2, 3)
        Base origins in the world, m.
    base_rot : ndarray, shape (2, 3, 3)
        ``R_base`` of each manipulator.
    d3, L1 : float
        Magnet centre offset behind the Phi pivot and the pivot's setback, m.
    """

    base_pos: np.ndarray
    base_rot: np.ndarray
    d3: float
    L1: float


def geometry(cfg: SuiteConfig) -> Geometry:
    """Pack the base poses and ``d3``, ``L1`` of ``cfg``."""
    pos = np.array([cfg.side(m).base.position_m for m in MANIPULATORS], dtype=float)
    rot = np.array(
        [base_rotation(cfg.side(m).base.yaw_rad, cfg.side(m).base.gamma_rad) for m in MANIPULATORS]
    )
    mech = cfg.manipulator.mechanism
    return Geometry(pos, rot, float(mech.d3), float(mech.L1))


@njit(cache=True, nogil=True)
def pose_kernel(q, base_pos, base_rot, d3, L1, p_out, R_out):
    """Magnet centre ``p_out`` (3,) and rotation ``R_out`` (3, 3) of one manipulator.

    ``q`` = (zeta, theta, phi); no checks.
    """
    ct, st = math.cos(q[1]), math.sin(q[1])
    cp, sp = math.cos(q[2]), math.sin(q[2])
    # R_z(theta) R_y(phi)
    l00, l01, l02 = ct * cp, -st, ct * sp
    l10, l11, l12 = st * cp, ct, st * sp
    l20, l21, l22 = -sp, 0.0, cp
    # centre in the base frame: L (0, 0, -d3) + (0, 0, zeta - L1)
    vx = -d3 * l02
    vy = -d3 * l12
    vz = -d3 * l22 + q[0] - L1
    for i in range(3):
        b0, b1, b2 = base_rot[i, 0], base_rot[i, 1], base_rot[i, 2]
        p_out[i] = base_pos[i] + b0 * vx + b1 * vy + b2 * vz
        R_out[i, 0] = b0 * l00 + b1 * l10 + b2 * l20
        R_out[i, 1] = b0 * l01 + b1 * l11 + b2 * l21
        R_out[i, 2] = b0 * l02 + b1 * l12 + b2 * l22


@njit(cache=True, nogil=True)
def pose_jacobian_kernel(q, base_rot, d3, Jv, Jw):
    """Linear ``Jv`` (3, 3) and angular ``Jw`` (3, 3) velocity Jacobians of the magnet centre.

    Column j is d p / d q_j (m per joint unit) and the world angular velocity per unit
    rate of q_j (rad per joint unit); joint order (zeta, theta, phi).
    """
    ct, st = math.cos(q[1]), math.sin(q[1])
    cp, sp = math.cos(q[2]), math.sin(q[2])
    # base-frame derivatives of c = R_z R_y (0,0,-d3) + (0,0,zeta-L1)
    # c = (-d3 ct sp, -d3 st sp, -d3 cp + zeta - L1)
    dz = (0.0, 0.0, 1.0)
    dth = (d3 * st * sp, -d3 * ct * sp, 0.0)
    dph = (-d3 * ct * cp, -d3 * st * cp, d3 * sp)
    wz = (0.0, 0.0, 0.0)
    wth = (0.0, 0.0, 1.0)  # about base z
    wph = (-st, ct, 0.0)  # R_z(theta) y
    for i in range(3):
        b0, b1, b2 = base_rot[i, 0], base_rot[i, 1], base_rot[i, 2]
        Jv[i, 0] = b0 * dz[0] + b1 * dz[1] + b2 * dz[2]
        Jv[i, 1] = b0 * dth[0] + b1 * dth[1] + b2 * dth[2]
        Jv[i, 2] = b0 * dph[0] + b1 * dph[1] + b2 * dph[2]
        Jw[i, 0] = b0 * wz[0] + b1 * wz[1] + b2 * wz[2]
        Jw[i, 1] = b0 * wth[0] + b1 * wth[1] + b2 * wth[2]
        Jw[i, 2] = b0 * wph[0] + b1 * wph[1] + b2 * wph[2]


@njit(cache=True, nogil=True)
def poses_batch_kernel(q, base_pos, base_rot, d3, L1, p_out, R_out):
    """Batched :func:`pose_kernel`: ``q`` (N, 2, 3) -> ``p_out`` (N, 2, 3), ``R_out``
    (N, 2, 3, 3)."""
    for n in range(q.shape[0]):
        for k in range(2):
            pose_kernel(q[n, k], base_pos[k], base_rot[k], d3, L1, p_out[n, k], R_out[n, k])


# --- checked functions ------------------------------------------------------------------
@dataclass(frozen=True)
class MagnetPose:
    """A magnet's pose in the world.

    Attributes
    ----------
    manipulator : str
        ``left`` or ``right``.
    position_m : ndarray, shape (3,)
        Magnet centre, m.
    rotation : ndarray, shape (3, 3)
        Turns the magnet frame into the world frame.
    """

    manipulator: str
    position_m: np.ndarray
    rotation: np.ndarray


def as_joints(joints: np.ndarray | dict) -> np.ndarray:
    """Joints of both manipulators as an array of shape (2, 3).

    Accepts an array-like of shape (2, 3) or the CONTRACT form
    ``{"left": {"zeta", "theta", "phi"}, "right": {...}}``.  Raises ``ValueError`` on a
    wrong shape or a non-finite value.
    """
    if isinstance(joints, dict):
        form = "{'left': {'zeta', 'theta', 'phi'}, 'right': {...}}"
        if set(joints) != set(MANIPULATORS):
            raise ValueError(f"joints must be {form}; got manipulators {sorted(map(str, joints))}")
        rows = []
        for m in MANIPULATORS:
            js = joints[m]
            if not isinstance(js, dict) or set(js) != set(JOINTS):
                got = sorted(map(str, js)) if isinstance(js, dict) else repr(js)
                raise ValueError(f"joints.{m} must have zeta, theta and phi; got {got}")
            for j in JOINTS:
                v = js[j]
                if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
                    raise ValueError(f"joints.{m}.{j} must be a number; got {v!r}")
            rows.append([float(js[j]) for j in JOINTS])
        q = np.array(rows)
    else:
        q = np.array(joints, dtype=float)
    if q.shape != (2, 3):
        raise ValueError(f"joints must have shape (2, 3); got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("joints must be finite")
    return q


def joints_dict(q: np.ndarray) -> dict[str, dict[str, float]]:
    """The CONTRACT form of joints ``q`` (2, 3)."""
    return {
        m: {j: float(q[k, i]) for i, j in enumerate(JOINTS)} for k, m in enumerate(MANIPULATORS)
    }


def home_joints(cfg: SuiteConfig) -> np.ndarray:
    """Home: all joints zero, shape (2, 3)."""
    return np.zeros((2, 3))


def magnet_poses(cfg: SuiteConfig, joints: np.ndarray | dict) -> list[MagnetPose]:
    """World poses of both magnets at ``joints`` (shape (2, 3) or the CONTRACT dict)."""
    q = as_joints(joints)
    g = geometry(cfg)
    out = []
    for k, name in enumerate(MANIPULATORS):
        p = np.empty(3)
        R = np.empty((3, 3))
        pose_kernel(q[k], g.base_pos[k], g.base_rot[k], g.d3, g.L1, p, R)
        out.append(MagnetPose(name, p, R))
    return out


def magnet_poses_batch(cfg: SuiteConfig, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched poses: ``joints`` (N, 2, 3) -> positions (N, 2, 3), rotations (N, 2, 3, 3)."""
    q = np.ascontiguousarray(joints, dtype=float)
    if q.ndim != 3 or q.shape[1:] != (2, 3):
        raise ValueError(f"joints must have shape (N, 2, 3); got {q.shape}")
    g = geometry(cfg)
    p = np.empty(q.shape)
    R = np.empty((q.shape[0], 2, 3, 3))
    poses_batch_kernel(q, g.base_pos, g.base_rot, g.d3, g.L1, p, R)
    return p, R


def pose_jacobians(cfg: SuiteConfig, joints: np.ndarray | dict) -> tuple[np.ndarray, np.ndarray]:
    """Velocity Jacobians of both magnets: ``Jv``, ``Jw`` of shape (2, 3, 3).

    ``Jv[k][:, j]`` is d p_k / d q_kj; ``Jw[k][:, j]`` the world angular velocity of
    magnet k per unit rate of its joint j.
    """
    q = as_joints(joints)
    g = geometry(cfg)
    Jv = np.empty((2, 3, 3))
    Jw = np.empty((2, 3, 3))
    for k in range(2):
        pose_jacobian_kernel(q[k], g.base_rot[k], g.d3, Jv[k], Jw[k])
    return Jv, Jw
