"""Equations of motion of one manipulator: the full model with cable stretch, eqs. (4)-(7),
and the reduced rigid model of eq. (9).

Raw kernels (numba, no checks) over a flat parameter vector ``p`` built by
:func:`pack_mechanism`; the index constants below name its entries.

Coordinates
-----------
Full model: ``q = [zeta, theta, phi, alpha]`` (m, rad, rad, rad), alpha the cable drum.
Reduced model: ``q = [zeta, theta, phi]``; the drum follows as
``alpha = theta + (r_phi / r_alpha) phi`` (the quasi-steady state of Sec. II).

Kinematics (consistent with eq. (1); see docs/model.md)
--------------------------------------------------------
In the base frame (z along the pod axis toward the patient, world up
``(0, cos gamma, -sin gamma)``), the magnet centre is at
``R_z(theta) R_y(phi) (0, 0, -d3) + (0, 0, zeta - L1)`` and the magnet's orientation is
``R_z(theta) R_y(phi)``; the yoke turns with theta only.  The Phi motor is fixed to the
carriage and its reducer case turns with Theta, so the absolute Phi motor angle is
``alpha_1 = N_P alpha + (1 - N_P) theta`` (the mechanical coupling of Sec. I) and its
torque does work on ``alpha_1``: generalized forces ``N_P T_P`` on alpha and
``(1 - N_P) T_P`` on theta, as eq. (5) prints (the text's ``T_theta = (N_P - 1) T_1``
is the reaction on the case, with the opposite sign convention).

Where the printed equations and the Lagrangian derivation disagree the derivation wins:
the Theta motor torque enters eq. (5) multiplied by ``N_T1 N_T2`` (the gear ratio its
inertia term carries); eq. (4) uses ``N_Z`` (the text's N_ZR) and ``P`` in rad/m.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from servo.config import Mechanism

# --- parameter vector ------------------------------------------------------------------
MM, MQ, MOC, IX, IY, IZ, IQZ, D1, D2, D3, L1 = range(11)
NZ, PLS, IZM, IZR, ILS = range(11, 16)
NT1, NT2, ITM, ITR1, ITR2, ITS = range(16, 22)
NP, IPM, IPR, IPS, RPHI, RALPHA, KC = range(22, 29)
GAMMA, GRAV = 29, 30
# derived entries
MZ = 31  # zeta generalized mass, eq. (4)
JT0 = 32  # constant part of the theta inertia, eq. (5) without the (N_P-1)^2 term
IPT = 33  # I_P + I_PR
JA = 34  # alpha inertia N_P^2 (I_P + I_PR) + I_PS, eq. (7)
RHO = 35  # r_phi / r_alpha
NT = 36  # N_T1 N_T2
NZP = 37  # N_Z P, zeta motor rad per m
SG = 38  # sin(gamma)
CG = 39  # cos(gamma)
CZETA = 40  # damping ratio of the cable mode
CDAMP = 41  # cable damper, N s/m on the stretch rate (derived from CZETA)
NPARAM = 42

G_STANDARD = 9.80665


def pack_mechanism(m: Mechanism, gamma: float, g: float = G_STANDARD) -> np.ndarray:
    """Flat parameter vector of the mechanism, shape (NPARAM,)."""
    p = np.zeros(NPARAM)
    p[MM], p[MQ], p[MOC] = m.M_M, m.M_Q, m.M_OC
    p[IX], p[IY], p[IZ] = m.I_M
    p[IQZ], p[D1], p[D2], p[D3], p[L1] = m.I_Qz, m.d1, m.d2, m.d3, m.L1
    p[NZ], p[PLS], p[IZM], p[IZR], p[ILS] = m.N_Z, m.P, m.I_Z, m.I_ZR, m.I_LS
    p[NT1], p[NT2], p[ITM], p[ITR1], p[ITR2], p[ITS] = (
        m.N_T1,
        m.N_T2,
        m.I_T,
        m.I_TR1,
        m.I_TR2,
        m.I_TS,
    )
    p[NP], p[IPM], p[IPR], p[IPS] = m.N_P, m.I_P, m.I_PR, m.I_PS
    p[RPHI], p[RALPHA], p[KC] = m.r_phi, m.r_alpha, m.k
    p[CZETA] = m.cable_damping_ratio
    p[GAMMA], p[GRAV] = gamma, g
    derive(p)
    return p


def derive(p: np.ndarray) -> None:
    """Fill the derived entries of ``p`` in place from the primary ones."""
    p[MZ] = (
        p[MM] + p[MQ] + p[MOC] + p[NZ] ** 2 * p[PLS] ** 2 * (p[IZM] + p[IZR]) + p[PLS] ** 2 * p[ILS]
    )
    p[NT] = p[NT1] * p[NT2]
    p[JT0] = p[NT] ** 2 * (p[ITM] + p[ITR1]) + p[NT2] ** 2 * p[ITR2] + p[ITS] + p[IQZ]
    p[IPT] = p[IPM] + p[IPR]
    p[JA] = p[NP] ** 2 * p[IPT] + p[IPS]
    p[RHO] = p[RPHI] / p[RALPHA]
    p[NZP] = p[NZ] * p[PLS]
    p[SG] = math.sin(p[GAMMA])
    p[CG] = math.cos(p[GAMMA])
    # a spring-damper between two inertias has zeta = c w / (2 k) (stretch coordinates);
    # w from the two-inertia estimate of the cable mode: motor side J_alpha at the drum,
    # load side the Phi inertia M_M d3^2 + I_y referred to the drum by rho^2
    j_load = (p[MM] * p[D3] ** 2 + p[IY]) / p[RHO] ** 2
    w_cable = math.sqrt(p[KC] * p[RALPHA] ** 2 * (1.0 / p[JA] + 1.0 / j_load))
    p[CDAMP] = 2.0 * p[CZETA] * p[KC] / w_cable


# --- full model ------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def mass_entries(q, p):
    """The nonzero entries of the mass matrix of eqs. (4)-(7):
    (M_zz, M_zp, M_tt, M_ta, M_pp, M_aa), M symmetric, its only couplings zeta-phi and
    theta-alpha.  As scalars, for the compiled loop (:func:`mass_full` is the matrix)."""
    return mass_entries_trig(math.sin(q[2]), math.cos(q[2]), p)


@njit(cache=True, nogil=True, inline="always")
def mass_entries_trig(s, c, p):
    """:func:`mass_entries` from s = sin(phi), c = cos(phi) (the compiled loop carries
    them through an RK4 step, :func:`servo.kernel._trig_step`)."""
    m_tt = (
        p[MM] * p[D3] ** 2 * s * s
        + p[JT0]
        + s * s * p[IX]
        + c * c * p[IZ]
        + p[IPT] * (p[NP] - 1.0) ** 2
    )
    return (
        p[MZ],
        p[MM] * p[D3] * s,
        m_tt,
        p[NP] * (1.0 - p[NP]) * p[IPT],
        p[MM] * p[D3] ** 2 + p[IY],
        p[JA],
    )


@njit(cache=True, nogil=True, inline="always")
def mass_full(q, p, out):
    """Mass matrix of eqs. (4)-(7); ``out`` shape (4, 4), filled in place.

    Its only couplings are zeta-phi and theta-alpha (:func:`mass_entries`).
    """
    m_zz, m_zp, m_tt, m_ta, m_pp, m_aa = mass_entries(q, p)
    out[:, :] = 0.0
    out[0, 0] = m_zz
    out[0, 2] = m_zp
    out[2, 0] = m_zp
    out[1, 1] = m_tt
    out[1, 3] = m_ta
    out[3, 1] = m_ta
    out[2, 2] = m_pp
    out[3, 3] = m_aa


@njit(cache=True, nogil=True, inline="always")
def spring_torque(q, p):
    """Cable torque at the drum, k r_alpha (phi r_phi + r_alpha (theta - alpha)), N·m."""
    return p[KC] * p[RALPHA] * (q[2] * p[RPHI] + p[RALPHA] * (q[1] - q[3]))


@njit(cache=True, nogil=True, inline="always")
def bias_terms(q, qd, p):
    """Coriolis, centrifugal, gravity and cable terms of eqs. (4)-(7) (left-hand side
    without M qdd) as four scalars, for the compiled loop (:func:`bias_full`)."""
    return bias_terms_trig(q, qd, p, math.sin(q[2]), math.cos(q[2]), math.sin(q[1]), math.cos(q[1]))


@njit(cache=True, nogil=True, inline="always")
def bias_terms_trig(q, qd, p, s, c, st, ct):
    """:func:`bias_terms` from s, c = sin, cos(phi) and st, ct = sin, cos(theta)."""
    sg = p[SG]
    cg = p[CG]
    g = p[GRAV]
    mdd = p[MM] * p[D3] ** 2 + p[IX] - p[IZ]
    ks = spring_torque(q, p)
    return (
        p[MM] * p[D3] * c * qd[2] ** 2 - (p[MM] + p[MQ] + p[MOC]) * g * sg,
        2.0 * mdd * s * c * qd[1] * qd[2] + ks - p[MM] * g * p[D3] * s * cg * ct,
        -c * s * mdd * qd[1] ** 2 + ks * p[RHO] - p[MM] * g * p[D3] * (s * sg + st * c * cg),
        -ks,
    )


@njit(cache=True, nogil=True, inline="always")
def bias_full(q, qd, p, out):
    """Coriolis, centrifugal, gravity and cable terms of eqs. (4)-(7) (left-hand side
    without M qdd), shape (4,)."""
    out[0], out[1], out[2], out[3] = bias_terms(q, qd, p)


@njit(cache=True, nogil=True, inline="always")
def solve_full(M, rhs, out):
    """Solve M x = rhs for the block structure of :func:`mass_full` (two 2x2 blocks)."""
    det_a = M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0]
    out[0] = (M[2, 2] * rhs[0] - M[0, 2] * rhs[2]) / det_a
    out[2] = (M[0, 0] * rhs[2] - M[2, 0] * rhs[0]) / det_a
    det_b = M[1, 1] * M[3, 3] - M[1, 3] * M[3, 1]
    out[1] = (M[3, 3] * rhs[1] - M[1, 3] * rhs[3]) / det_b
    out[3] = (M[1, 1] * rhs[3] - M[3, 1] * rhs[1]) / det_b


@njit(cache=True, nogil=True)
def energy_full(q, qd, p):
    """Kinetic, gravitational and cable energy (T, U_g, U_s) of eqs. (1)-(3), J."""
    M = np.empty((4, 4))
    mass_full(q, p, M)
    T = 0.0
    for i in range(4):
        for j in range(4):
            T += 0.5 * qd[i] * M[i, j] * qd[j]
    s = math.sin(q[2])
    c = math.cos(q[2])
    sg = p[SG]
    cg = p[CG]
    g = p[GRAV]
    ug = (
        p[MM] * g * ((p[L1] - q[0] + p[D3] * c) * sg - p[D3] * s * math.sin(q[1]) * cg)
        + (p[MQ] * g * (p[L1] - q[0] + p[D1]) + p[MOC] * g * (p[L1] - q[0] + p[D1] + p[D2])) * sg
    )
    st = q[2] * p[RPHI] - (q[3] - q[1]) * p[RALPHA]
    us = 0.5 * p[KC] * st * st
    return T, ug, us


@njit(cache=True, nogil=True)
def accel_full(q, qd, gen_force, p):
    """qdd of the full model for generalized forces ``gen_force`` (shape (4,))."""
    M = np.empty((4, 4))
    b = np.empty(4)
    mass_full(q, p, M)
    bias_full(q, qd, p, b)
    rhs = gen_force - b
    out = np.empty(4)
    solve_full(M, rhs, out)
    return out


# --- reduced model ---------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def mass_reduced(q, p, out):
    """M(q) of eq. (9), shape (3, 3): the full model with alpha = theta + rho phi."""
    s = math.sin(q[2])
    c = math.cos(q[2])
    rho = p[RHO]
    m24 = p[NP] * (1.0 - p[NP]) * p[IPT]
    m22 = (
        p[MM] * p[D3] ** 2 * s * s
        + p[JT0]
        + s * s * p[IX]
        + c * c * p[IZ]
        + p[IPT] * (p[NP] - 1.0) ** 2
    )
    out[0, 0] = p[MZ]
    out[0, 1] = 0.0
    out[1, 0] = 0.0
    out[0, 2] = p[MM] * p[D3] * s
    out[2, 0] = out[0, 2]
    out[1, 1] = m22 + 2.0 * m24 + p[JA]
    out[1, 2] = rho * (m24 + p[JA])
    out[2, 1] = out[1, 2]
    out[2, 2] = p[MM] * p[D3] ** 2 + p[IY] + rho * rho * p[JA]


@njit(cache=True, nogil=True, inline="always")
def bias_reduced(q, qd, p, out):
    """C(q, qd) qd + k(q) of eq. (9) (gravity; the cable term vanishes), shape (3,)."""
    s = math.sin(q[2])
    c = math.cos(q[2])
    sg = p[SG]
    cg = p[CG]
    g = p[GRAV]
    mdd = p[MM] * p[D3] ** 2 + p[IX] - p[IZ]
    out[0] = p[MM] * p[D3] * c * qd[2] ** 2 - (p[MM] + p[MQ] + p[MOC]) * g * sg
    out[1] = 2.0 * mdd * s * c * qd[1] * qd[2] - p[MM] * g * p[D3] * s * cg * math.cos(q[1])
    out[2] = -c * s * mdd * qd[1] ** 2 - p[MM] * g * p[D3] * (s * sg + math.sin(q[1]) * c * cg)


@njit(cache=True, nogil=True, inline="always")
def solve3(A, b, out):
    """Solve a 3x3 system by Cramer's rule (A nonsingular)."""
    a00, a01, a02 = A[0, 0], A[0, 1], A[0, 2]
    a10, a11, a12 = A[1, 0], A[1, 1], A[1, 2]
    a20, a21, a22 = A[2, 0], A[2, 1], A[2, 2]
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    out[0] = (b[0] * c00 + a01 * (a12 * b[2] - b[1] * a22) + a02 * (b[1] * a21 - a11 * b[2])) / det
    out[1] = (a00 * (b[1] * a22 - a12 * b[2]) + b[0] * c01 + a02 * (a10 * b[2] - b[1] * a20)) / det
    out[2] = (a00 * (a11 * b[2] - b[1] * a21) + a01 * (b[1] * a20 - a10 * b[2]) + b[0] * c02) / det


@njit(cache=True, nogil=True, inline="always")
def motor_gen_force_reduced(u, p, out):
    """B u of eq. (9): reduced generalized forces of motor torques u = [T_Z, T_T, T_P].

    B = [[N_Z P, 0, 0], [0, N_T1 N_T2, 1], [0, 0, rho N_P]].
    """
    out[0] = p[NZP] * u[0]
    out[1] = p[NT] * u[1] + u[2]
    out[2] = p[RHO] * p[NP] * u[2]


@njit(cache=True, nogil=True, inline="always")
def motor_from_gen_force_reduced(f, p, out):
    """B^-1 f: motor torques that produce reduced generalized forces f."""
    out[2] = f[2] / (p[RHO] * p[NP])
    out[1] = (f[1] - out[2]) / p[NT]
    out[0] = f[0] / p[NZP]


def b_matrix(p: np.ndarray) -> np.ndarray:
    """The B matrix of eq. (9), shape (3, 3)."""
    return np.array([[p[NZP], 0.0, 0.0], [0.0, p[NT], 1.0], [0.0, 0.0, p[RHO] * p[NP]]])


@njit(cache=True, nogil=True)
def accel_reduced(q, qd, gen_force, p):
    """qdd of the reduced model for reduced generalized forces ``gen_force`` (shape (3,))."""
    M = np.empty((3, 3))
    b = np.empty(3)
    mass_reduced(q, p, M)
    bias_reduced(q, qd, p, b)
    out = np.empty(3)
    solve3(M, gen_force - b, out)
    return out


# --- motor coordinates -----------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def motor_angles(q, p, out):
    """Motor shaft angles (rad) from the full coordinates: zeta N_Z P, theta N_T1 N_T2,
    Phi alpha_1 = N_P alpha + (1 - N_P) theta."""
    out[0] = p[NZP] * q[0]
    out[1] = p[NT] * q[1]
    out[2] = p[NP] * q[3] + (1.0 - p[NP]) * q[1]


@njit(cache=True, nogil=True, inline="always")
def joints_from_motors(m, p, out):
    """Joint positions from motor angles under the stiff assumption (Sec. IV)."""
    out[0] = m[0] / p[NZP]
    out[1] = m[1] / p[NT]
    out[2] = (m[2] - out[1]) / (p[NP] * p[RHO])


@njit(cache=True, nogil=True, inline="always")
def friction_velocities(qd, p, out):
    """Velocities of the friction contacts, referred to each motor shaft (rad/s).

    Zeta and Theta: the motor shafts.  Phi: the reducer input relative to its case,
    ``N_P (alpha_dot - theta_dot)``, which is the Phi motor speed when Theta stands.
    """
    out[0] = p[NZP] * qd[0]
    out[1] = p[NT] * qd[1]
    out[2] = p[NP] * (qd[3] - qd[1])
