"""Eqs. (4)-(7) and eq. (9) re-derived with sympy from the Lagrangian of eqs. (1)-(3).

The kinematics are written here from scratch, independently of ``servo.dynamics``:

* base frame: z along the pod axis toward the patient, world up ``(0, cos g, -sin g)``
  with g the pod tilt gamma;
* magnet centre ``R_z(theta) R_y(phi) (0, 0, -d3) + (0, 0, zeta - L1)``, magnet
  orientation ``R = R_z(theta) R_y(phi)``, body angular velocity ``vee(R^T dR/dt)``;
* yoke: on the axis at ``zeta - L1 - d1``, turning with theta about z; other components
  at ``zeta - L1 - d1 - d2``, translating only;
* drive train: Zeta motor ``lambda_1 = N_Z P zeta``, leadscrew ``lambda_2 = P zeta``
  (P in rad/m); Theta motor ``beta_1 = N_T1 N_T2 theta``, first reducer output
  ``beta_2 = N_T2 theta``; Phi motor, absolute, ``alpha_1 = N_P alpha + (1 - N_P) theta``
  (its reducer case turns with Theta, Sec. I); drum ``alpha``;
* cable: ``U_s = k (phi r_phi - (alpha - theta) r_alpha)^2 / 2`` (eq. (2));
* generalized forces by virtual work of the motor torques on their own shaft angles:
  ``T_Z d(lambda_1) + T_T d(beta_1) + T_P d(alpha_1)``.

Expected values come from this derivation (sympy), never from ``servo.dynamics``; the
numeric kernels are evaluated at seeded random states and random parameters and must
agree to ``rtol = 1e-9``.  Where the printed equations of Fig. 3 or the text of Sec. II
disagree with the derivation, the derivation wins; the tests named ``test_paper_*``
state each disagreement exactly (docs/model.md, "The paper's slips").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import sympy as sp

from servo import dynamics as dyn

SEED = 20240602
N_SAMPLES = 40
RTOL = 1e-9  # issue #2: the derivation and the numeric model agree to rtol 1e-9
# Absolute floor, relative to the largest entry of the compared array: several entries are
# exactly zero (e.g. M[0, 1]) and a rounding residue there has no relative size.
ATOL_REL = 1e-12

# Primary parameters in the order of the flat vector of servo.dynamics (its index names).
PRIMARY = (
    "MM", "MQ", "MOC", "IX", "IY", "IZ", "IQZ", "D1", "D2", "D3", "L1",
    "NZ", "PLS", "IZM", "IZR", "ILS",
    "NT1", "NT2", "ITM", "ITR1", "ITR2", "ITS",
    "NP", "IPM", "IPR", "IPS", "RPHI", "RALPHA", "KC",
    "GAMMA", "GRAV",
)  # fmt: skip


def _rz(a: sp.Expr) -> sp.Matrix:
    c, s = sp.cos(a), sp.sin(a)
    return sp.Matrix([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _ry(a: sp.Expr) -> sp.Matrix:
    c, s = sp.cos(a), sp.sin(a)
    return sp.Matrix([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _vee(w: sp.Matrix) -> sp.Matrix:
    return sp.Matrix([w[2, 1], w[0, 2], w[1, 0]])


def _euler_lagrange(T: sp.Expr, U: sp.Expr, q, qd):
    """Mass matrix and bias (everything of d/dt dL/dqd - dL/dq but M qdd)."""
    n = len(q)
    M = sp.Matrix(n, n, lambda i, j: sp.diff(T, qd[i], qd[j]))
    bias = sp.Matrix(
        [
            sum(sp.diff(T, qd[i], q[j]) * qd[j] for j in range(n))
            - sp.diff(T, q[i])
            + sp.diff(U, q[i])
            for i in range(n)
        ]
    )
    return M, bias


@dataclass
class Derivation:
    sym: dict[str, sp.Symbol]
    q: tuple
    qd: tuple
    qdd: tuple
    u: tuple
    T: sp.Expr
    Ug: sp.Expr
    Us: sp.Expr
    M: sp.Matrix
    bias: sp.Matrix
    Q: sp.Matrix  # generalized forces of the motor torques, full model
    qr: tuple
    qdr: tuple
    Mr: sp.Matrix
    biasr: sp.Matrix
    Qr: sp.Matrix
    alpha_qss: sp.Expr  # quasi-steady drum angle theta + (r_phi / r_alpha) phi
    f: dict[str, Any]  # lambdified numeric functions


def derive() -> Derivation:
    """The Lagrangian derivation of eqs. (4)-(7) and of the reduced model of eq. (9)."""
    s = {name: sp.Symbol(name, real=True) for name in PRIMARY}
    prm = [s[n] for n in PRIMARY]
    zeta, theta, phi, alpha = q = sp.symbols("zeta theta phi alpha", real=True)
    qd = sp.symbols("zeta_d theta_d phi_d alpha_d", real=True)
    qdd = sp.symbols("zeta_dd theta_dd phi_dd alpha_dd", real=True)
    u = sp.symbols("T_Z T_T T_P", real=True)
    t = sp.Symbol("t", real=True)
    MM, MQ, MOC = s["MM"], s["MQ"], s["MOC"]
    d1, d2, d3, L1 = s["D1"], s["D2"], s["D3"], s["L1"]
    g, gam = s["GRAV"], s["GAMMA"]

    # Positions in the base frame and the world-up vector.
    ez = sp.Matrix([0, 0, 1])
    up = sp.Matrix([0, sp.cos(gam), -sp.sin(gam)])
    R = _rz(theta) * _ry(phi)
    r_m = R * sp.Matrix([0, 0, -d3]) + (zeta - L1) * ez
    r_q = (zeta - L1 - d1) * ez
    r_oc = (zeta - L1 - d1 - d2) * ez

    # Velocities: differentiate along a path q(t), then replace dq/dt by qd.
    path = {qi: sp.Function(f"{qi}_t")(t) for qi in q}
    back = {sp.diff(path[qi], t): qdi for qi, qdi in zip(q, qd, strict=True)}
    back.update({path[qi]: qi for qi in q})

    def ddt(expr):
        return sp.diff(expr.subs(path), t).subs(back)

    v_m = ddt(r_m)
    w_m = _vee(R.T * ddt(R))  # magnet angular velocity in its body frame
    w_q = sp.Matrix([0, 0, qd[1]])  # the yoke turns with theta about z
    I_M = sp.diag(s["IX"], s["IY"], s["IZ"])
    I_Q = sp.diag(0, 0, s["IQZ"])  # only I^Q_z enters: the yoke turns about z alone

    # Drive-train shaft angles (linear in q) and their rates.
    lam1 = s["NZ"] * s["PLS"] * zeta
    lam2 = s["PLS"] * zeta
    beta1 = s["NT1"] * s["NT2"] * theta
    beta2 = s["NT2"] * theta
    alpha1 = s["NP"] * alpha + (1 - s["NP"]) * theta
    rate = {qi: qdi for qi, qdi in zip(q, qd, strict=True)}

    def d(expr):
        return sum(sp.diff(expr, qi) * rate[qi] for qi in q)

    half = sp.Rational(1, 2)
    T = half * (
        (MQ + MOC) * qd[0] ** 2
        + d(lam1) ** 2 * (s["IZM"] + s["IZR"])
        + d(lam2) ** 2 * s["ILS"]
        + MM * (v_m.T * v_m)[0]
        + d(beta1) ** 2 * (s["ITM"] + s["ITR1"])
        + d(beta2) ** 2 * s["ITR2"]
        + qd[1] ** 2 * s["ITS"]
        + d(alpha1) ** 2 * (s["IPM"] + s["IPR"])
        + qd[3] ** 2 * s["IPS"]
        + (w_q.T * I_Q * w_q)[0]
        + (w_m.T * I_M * w_m)[0]
    )
    T = sp.expand(sp.trigsimp(sp.expand(T)))
    Ug = g * (MM * (r_m.T * up)[0] + MQ * (r_q.T * up)[0] + MOC * (r_oc.T * up)[0])
    stretch = phi * s["RPHI"] - (alpha - theta) * s["RALPHA"]
    Us = half * s["KC"] * stretch**2
    M, bias = _euler_lagrange(T, Ug + Us, q, qd)
    W = u[0] * lam1 + u[1] * beta1 + u[2] * alpha1  # virtual work of the motor torques
    Q = sp.Matrix([sp.diff(W, qi) for qi in q])

    # Reduced model: the cable rigid, alpha = theta + (r_phi / r_alpha) phi (Sec. II).
    qr, qdr = q[:3], qd[:3]
    a_qss = theta + s["RPHI"] / s["RALPHA"] * phi
    ad_qss = qd[1] + s["RPHI"] / s["RALPHA"] * qd[2]
    sub = {alpha: a_qss, qd[3]: ad_qss}
    Tr = sp.expand(T.subs(sub))
    Mr, biasr = _euler_lagrange(Tr, Ug.subs(sub) + Us.subs(sub), qr, qdr)
    Qr = sp.Matrix([sp.diff(W.subs(sub), qi) for qi in qr])

    f = {
        "M": sp.lambdify([q, prm], M, "numpy"),
        "bias": sp.lambdify([q, qd, prm], bias, "numpy"),
        "B": sp.lambdify([prm], Q.jacobian(u), "numpy"),
        "energy": sp.lambdify([q, qd, prm], (T, Ug, Us), "numpy"),
        "Mr": sp.lambdify([qr, prm], Mr, "numpy"),
        "biasr": sp.lambdify([qr, qdr, prm], biasr, "numpy"),
        "Br": sp.lambdify([prm], Qr.jacobian(u), "numpy"),
    }
    return Derivation(s, q, qd, qdd, u, T, Ug, Us, M, bias, Q, qr, qdr, Mr, biasr, Qr, a_qss, f)


@pytest.fixture(scope="module")
def der() -> Derivation:
    return derive()


# --- random parameters and states ----------------------------------------------------------
def _random_p(rng: np.random.Generator) -> np.ndarray:
    """A flat parameter vector of servo.dynamics with every primary entry random."""

    def logu(lo, hi):
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))

    p = np.zeros(dyn.NPARAM)
    for name in ("MM", "MQ", "MOC"):
        p[getattr(dyn, name)] = logu(5.0, 800.0)
    for name in ("IX", "IY", "IZ", "IQZ", "ITS", "IPS", "ITR2"):
        p[getattr(dyn, name)] = logu(1e-2, 20.0)
    for name in ("IZM", "IZR", "ILS", "ITM", "ITR1", "IPM", "IPR"):
        p[getattr(dyn, name)] = logu(1e-5, 1e-2)
    for name in ("D1", "D2", "D3", "L1"):
        p[getattr(dyn, name)] = logu(0.01, 1.0)
    for name in ("NZ", "NT1", "NT2", "NP"):
        p[getattr(dyn, name)] = logu(1.5, 60.0)
    p[dyn.PLS] = logu(50.0, 3000.0)
    p[dyn.RPHI] = logu(0.05, 0.4)
    p[dyn.RALPHA] = logu(0.02, 0.15)
    p[dyn.KC] = logu(1e5, 1e8)
    p[dyn.GAMMA] = rng.uniform(-math.pi / 4, math.pi / 4)
    p[dyn.GRAV] = rng.uniform(9.0, 10.0)
    dyn.derive(p)
    return p


def _prm(p: np.ndarray) -> list[float]:
    return [float(p[getattr(dyn, n)]) for n in PRIMARY]


def _samples():
    """Seeded (p, q, qd) triples: random parameters, joints over +-pi, rates up to 3 rad/s."""
    rng = np.random.default_rng(SEED)
    out = []
    for _ in range(N_SAMPLES):
        p = _random_p(rng)
        q = np.array([rng.uniform(-0.3, 0.3), *rng.uniform(-math.pi, math.pi, 3)])
        qd = np.array([rng.uniform(-0.2, 0.2), *rng.uniform(-3.0, 3.0, 3)])
        out.append((p, q, qd))
    return out


SAMPLES = _samples()


def _close(actual, expected, what: str) -> None:
    expected = np.asarray(expected, dtype=float)
    atol = ATOL_REL * float(np.max(np.abs(expected)))
    np.testing.assert_allclose(actual, expected, rtol=RTOL, atol=atol, err_msg=what)


def _reduced_state(p, q, qd):
    return q[:3].copy(), qd[:3].copy()


# --- the full model, eqs. (4)-(7) ------------------------------------------------------
def test_mass_full_matches_derivation(der):
    """M(q) of eqs. (4)-(7): re-derived with sympy from eq. (3)."""
    out = np.empty((4, 4))
    for i, (p, q, _) in enumerate(SAMPLES):
        dyn.mass_full(q, p, out)
        _close(out, der.f["M"](q, _prm(p)), f"mass_full, sample {i}")


def test_bias_full_matches_derivation(der):
    """Coriolis/centrifugal + gravity (eq. (1)) + cable (eq. (2)) terms of eqs. (4)-(7)."""
    out = np.empty(4)
    for i, (p, q, qd) in enumerate(SAMPLES):
        dyn.bias_full(q, qd, p, out)
        _close(out, np.ravel(der.f["bias"](q, qd, _prm(p))), f"bias_full, sample {i}")


def test_motor_mapping_full_matches_virtual_work(der):
    """Generalized forces of [T_Z, T_T, T_P] in the full model are the transpose of the
    Jacobian of servo.dynamics.motor_angles (virtual work), and equal the derivation's."""
    m = np.empty(3)
    for i, (p, _, _) in enumerate(SAMPLES):
        jac = np.empty((3, 4))
        for j in range(4):  # motor_angles is linear in q: its columns are its unit images
            e = np.zeros(4)
            e[j] = 1.0
            dyn.motor_angles(e, p, m)
            jac[:, j] = m
        _close(jac.T, der.f["B"](_prm(p)), f"motor mapping, sample {i}")


def test_energy_full_matches_derivation(der):
    """T, U_g, U_s of eqs. (1)-(3) (energy_full) against the sympy energies."""
    for i, (p, q, qd) in enumerate(SAMPLES):
        T, ug, us = dyn.energy_full(q, qd, p)
        eT, eug, eus = der.f["energy"](q, qd, _prm(p))
        _close([T, ug, us], [eT, eug, eus], f"energy_full, sample {i}")


def test_accel_full_solves_the_derived_equations(der):
    """accel_full (block solve) returns M^-1 (B u - bias) of the derivation."""
    rng = np.random.default_rng(SEED + 1)
    for i, (p, q, qd) in enumerate(SAMPLES):
        u = rng.uniform(-20.0, 20.0, 3)
        ext = rng.uniform(-100.0, 100.0, 4)
        prm = _prm(p)
        rhs = der.f["B"](prm) @ u + ext - np.ravel(der.f["bias"](q, qd, prm))
        expected = np.linalg.solve(der.f["M"](q, prm), rhs)
        Bu = der.f["B"](prm) @ u
        _close(dyn.accel_full(q, qd, Bu + ext, p), expected, f"accel_full, sample {i}")


def test_pack_mechanism_at_the_fixture(der, fixture_cfg):
    """pack_mechanism maps every config field to its entry: the numeric model at the
    fixture's own parameters equals the derivation evaluated at the config values."""
    m = fixture_cfg.manipulator.mechanism
    p = dyn.pack_mechanism(m, fixture_cfg.base.gamma_rad)
    by_field = {
        "MM": m.M_M, "MQ": m.M_Q, "MOC": m.M_OC, "IX": m.I_M[0], "IY": m.I_M[1],
        "IZ": m.I_M[2], "IQZ": m.I_Qz, "D1": m.d1, "D2": m.d2, "D3": m.d3, "L1": m.L1,
        "NZ": m.N_Z, "PLS": m.P, "IZM": m.I_Z, "IZR": m.I_ZR, "ILS": m.I_LS,
        "NT1": m.N_T1, "NT2": m.N_T2, "ITM": m.I_T, "ITR1": m.I_TR1, "ITR2": m.I_TR2,
        "ITS": m.I_TS, "NP": m.N_P, "IPM": m.I_P, "IPR": m.I_PR, "IPS": m.I_PS,
        "RPHI": m.r_phi, "RALPHA": m.r_alpha, "KC": m.k,
        "GAMMA": fixture_cfg.base.gamma_rad, "GRAV": dyn.G_STANDARD,
    }  # fmt: skip
    prm = [float(by_field[n]) for n in PRIMARY]
    np.testing.assert_array_equal(_prm(p), prm)
    q = np.array([0.0, 0.3, -0.4, 0.35])
    qd = np.array([0.0, 0.5, -0.7, 0.2])
    out = np.empty((4, 4))
    dyn.mass_full(q, p, out)
    _close(out, der.f["M"](q, prm), "mass_full at the fixture")
    b = np.empty(4)
    dyn.bias_full(q, qd, p, b)
    _close(b, np.ravel(der.f["bias"](q, qd, prm)), "bias_full at the fixture")


# --- the reduced model, eq. (9) --------------------------------------------------------
def test_cable_energy_vanishes_at_the_quasi_steady_state(der):
    """Sec. II: alpha = theta + (r_phi / r_alpha) phi is the k -> infinity limit; there
    the stretch of eq. (2), hence U_s and the cable force, is identically zero."""
    assert sp.simplify(der.Us.subs(der.q[3], der.alpha_qss)) == 0


def test_mass_reduced_matches_derivation(der):
    out = np.empty((3, 3))
    for i, (p, q, qd) in enumerate(SAMPLES):
        qr, _ = _reduced_state(p, q, qd)
        dyn.mass_reduced(qr, p, out)
        _close(out, der.f["Mr"](qr, _prm(p)), f"mass_reduced, sample {i}")


def test_bias_reduced_matches_derivation(der):
    out = np.empty(3)
    for i, (p, q, qd) in enumerate(SAMPLES):
        qr, qdr = _reduced_state(p, q, qd)
        dyn.bias_reduced(qr, qdr, p, out)
        _close(out, np.ravel(der.f["biasr"](qr, qdr, _prm(p))), f"bias_reduced, sample {i}")


def test_b_matrix_matches_derivation(der):
    """B of eq. (9) by virtual work through alpha = theta + rho phi; B u and B^-1 f."""
    rng = np.random.default_rng(SEED + 2)
    out = np.empty(3)
    back = np.empty(3)
    for i, (p, _, _) in enumerate(SAMPLES):
        B = np.asarray(der.f["Br"](_prm(p)), dtype=float)
        _close(dyn.b_matrix(p), B, f"b_matrix, sample {i}")
        u = rng.uniform(-20.0, 20.0, 3)
        dyn.motor_gen_force_reduced(u, p, out)
        _close(out, B @ u, f"motor_gen_force_reduced, sample {i}")
        dyn.motor_from_gen_force_reduced(out, p, back)
        _close(back, u, f"motor_from_gen_force_reduced, sample {i}")


def test_accel_reduced_solves_the_derived_equations(der):
    rng = np.random.default_rng(SEED + 3)
    for i, (p, q, qd) in enumerate(SAMPLES):
        qr, qdr = _reduced_state(p, q, qd)
        f = rng.uniform(-500.0, 500.0, 3)
        prm = _prm(p)
        expected = np.linalg.solve(der.f["Mr"](qr, prm), f - np.ravel(der.f["biasr"](qr, qdr, prm)))
        _close(dyn.accel_reduced(qr, qdr, f, p), expected, f"accel_reduced, sample {i}")


def test_paper_route_through_eq8_gives_the_same_reduced_model(der):
    """Sec. II eliminates k e by eq. (8) (solved from eq. (7)) in eqs. (5) and (6) and
    then sets alpha = theta + rho phi.  That is theta-eq + alpha-eq and
    phi-eq + rho alpha-eq of the full model; it equals the constrained Lagrangian."""
    q, qd, qdd = der.q, der.qd, der.qdd
    rho = der.sym["RPHI"] / der.sym["RALPHA"]
    full = der.M * sp.Matrix(qdd) + der.bias - der.Q
    sub = {
        q[3]: der.alpha_qss,
        qd[3]: qd[1] + rho * qd[2],
        qdd[3]: qdd[1] + rho * qdd[2],
    }
    paper = sp.Matrix([full[0], full[1] + full[3], full[2] + rho * full[3]]).subs(sub)
    lagrange = der.Mr * sp.Matrix(qdd[:3]) + der.biasr - der.Qr
    for i in range(3):
        assert sp.simplify(sp.expand(paper[i] - lagrange[i])) == 0, i


def test_motor_and_joint_coordinates_invert(der):
    """joints_from_motors inverts motor_angles on the quasi-steady drum angle, and with
    the Phi motor held a Theta turn moves Phi by -1/(N_P rho) of it (Sec. I: "Theta
    rotation also results in Phi rotation in an amount divided by the Phi gear ratio")."""
    m = np.empty(3)
    back = np.empty(3)
    for i, (p, q, _) in enumerate(SAMPLES):
        qf = np.array([q[0], q[1], q[2], q[1] + p[dyn.RHO] * q[2]])
        dyn.motor_angles(qf, p, m)
        dyn.joints_from_motors(m, p, back)
        _close(back, qf[:3], f"joints_from_motors, sample {i}")
        m2 = m.copy()
        m2[1] += p[dyn.NT] * 0.1  # theta +0.1 rad, Phi motor held
        dyn.joints_from_motors(m2, p, back)
        np.testing.assert_allclose(
            back[2] - qf[2], -0.1 / (p[dyn.NP] * p[dyn.RHO]), rtol=1e-9, err_msg=f"sample {i}"
        )


# --- the paper's printed forms (Fig. 3) against the derivation --------------------------
def _printed(der):
    """Eqs. (4)-(7) exactly as Fig. 3 prints them: (left-hand side, motor torques on the
    right-hand side); the magnetic terms F_Mzeta, T_Mtheta, T_Mphi are external and left out."""
    s = der.sym
    z, th, ph, al = der.q
    zd, thd, phd, ald = der.qd
    zdd, thdd, phdd, aldd = der.qdd
    TZ, TT, TP = der.u
    MM, d3, g = s["MM"], s["D3"], s["GRAV"]
    sph, cph, sg, cg = sp.sin(ph), sp.cos(ph), sp.sin(s["GAMMA"]), sp.cos(s["GAMMA"])
    Ix, Iy, Iz = s["IX"], s["IY"], s["IZ"]
    NP, IPP = s["NP"], s["IPM"] + s["IPR"]
    e = ph * s["RPHI"] + s["RALPHA"] * (th - al)
    kc = s["KC"]
    lhs4 = (
        (
            MM + s["MQ"] + s["MOC"]
            + s["NZ"] ** 2 * s["PLS"] ** 2 * (s["IZM"] + s["IZR"]) + s["PLS"] ** 2 * s["ILS"]
        ) * zdd
        + MM * d3 * sph * phdd + MM * d3 * cph * phd**2
        - (MM + s["MQ"] + s["MOC"]) * g * sg
    )  # fmt: skip
    lhs5 = (
        (
            MM * d3**2 * sph**2 + s["NT1"] ** 2 * s["NT2"] ** 2 * (s["ITM"] + s["ITR1"])
            + s["NT2"] ** 2 * s["ITR2"] + s["ITS"] + sph**2 * Ix + cph**2 * Iz + s["IQZ"]
            + IPP * (NP - 1) ** 2
        ) * thdd
        + NP * (1 - NP) * IPP * aldd
        + 2 * (MM * d3**2 + Ix - Iz) * sph * cph * thd * phd
        + kc * s["RALPHA"] * e
        - MM * g * d3 * sph * cg * sp.cos(th)
    )  # fmt: skip
    lhs6 = (
        MM * d3 * sph * zdd + (MM * d3**2 + Iy) * phdd
        - cph * sph * (MM * d3**2 + Ix - Iz) * thd**2
        + kc * s["RPHI"] * e
        - MM * g * d3 * (sph * sg + sp.sin(th) * cph * cg)
    )  # fmt: skip
    lhs7 = (NP**2 * IPP + s["IPS"]) * aldd + NP * IPP * (1 - NP) * thdd - kc * s["RALPHA"] * e
    rhs = [s["NZ"] * s["PLS"] * TZ, TT + (1 - NP) * TP, 0, NP * TP]
    return [lhs4, lhs5, lhs6, lhs7], rhs


def test_paper_left_hand_sides_hold(der):
    """The left-hand sides of eqs. (4)-(7) as printed agree with the derivation exactly
    (inertia, Coriolis/centrifugal, gravity with the tilt gamma, cable)."""
    lhs, _ = _printed(der)
    derived = der.M * sp.Matrix(der.qdd) + der.bias
    for i in range(4):
        assert sp.simplify(sp.expand(derived[i] - lhs[i])) == 0, f"eq. ({i + 4})"


def test_paper_eq5_theta_motor_torque_lacks_the_gear_ratio(der):
    """Slip: eq. (5) prints T_T on the right; virtual work on beta_1 = N_T1 N_T2 theta
    gives N_T1 N_T2 T_T, the same ratio its inertia term N_T1^2 N_T2^2 (I_T + I_TR1)
    carries.  Every other motor term of Fig. 3 agrees with the derivation."""
    _, rhs = _printed(der)
    s = der.sym
    diff = [sp.expand(der.Q[i] - rhs[i]) for i in range(4)]
    assert diff[0] == 0 and diff[2] == 0 and diff[3] == 0
    assert sp.expand(diff[1] - (s["NT1"] * s["NT2"] - 1) * der.u[1]) == 0


def test_paper_theta_coupling_sign(der):
    """Slip: the text writes T_theta = (N_P - 1) T_1; eq. (5) and the derivation give
    (1 - N_P) T_P on theta (alpha_1 = N_P alpha + (1 - N_P) theta).  With N_P > 1 the
    Phi motor torque drives theta backwards; the text's sign is that of the reaction on
    the reducer case."""
    s = der.sym
    coeff = sp.expand(der.Q[1]).coeff(der.u[2])
    assert sp.expand(coeff - (1 - s["NP"])) == 0
    assert sp.expand(coeff - (s["NP"] - 1)) != 0


def test_paper_eq2_plate_radius_is_r_phi(der):
    """Slip: the text under eq. (2) names r_theta; the radius multiplying phi is the
    magnet plate's r_phi: dU_s/dphi = k r_phi (phi r_phi + r_alpha (theta - alpha)),
    the cable term eq. (6) prints, and the quasi-steady state has r_phi / r_alpha."""
    s = der.sym
    z, th, ph, al = der.q
    e = ph * s["RPHI"] + s["RALPHA"] * (th - al)
    assert sp.expand(sp.diff(der.Us, ph) - s["KC"] * s["RPHI"] * e) == 0
    assert sp.expand(sp.diff(der.Us, al) + s["KC"] * s["RALPHA"] * e) == 0


def test_paper_eq4_uses_N_Z_and_P_in_rad_per_m(der, fixture_cfg):
    """Slips: the text names the Zeta reducer N_ZR, eq. (4) uses N_Z (same quantity; the
    config calls it N_Z); eq. (4)'s N_Z^2 P^2 (I_Z + I_ZR) + P^2 I_LS needs P in rad of
    leadscrew per m of zeta (lambda_2 = P zeta), not a pitch in m per turn.  The config's
    P is 2 pi / lead; the numeric Zeta motor angle is N_Z P zeta."""
    s = der.sym
    drive = sp.expand(der.M[0, 0] - (s["MM"] + s["MQ"] + s["MOC"]))
    expected = s["NZ"] ** 2 * s["PLS"] ** 2 * (s["IZM"] + s["IZR"]) + s["PLS"] ** 2 * s["ILS"]
    assert sp.expand(drive - expected) == 0
    mech = fixture_cfg.manipulator.mechanism
    assert "N_Z" in type(mech).model_fields and "N_ZR" not in type(mech).model_fields
    lead_m = 0.010  # configs/*.toml: "10 mm leadscrew lead, P = 2 pi / 0.010 rad/m"
    np.testing.assert_allclose(mech.P, 2 * math.pi / lead_m, rtol=1e-12)
    p = dyn.pack_mechanism(mech, 0.0)
    m = np.empty(3)
    dyn.motor_angles(np.array([0.01, 0.0, 0.0, 0.0]), p, m)
    np.testing.assert_allclose(m[0], mech.N_Z * 2 * math.pi, rtol=1e-12)  # 1 cm: N_Z turns
