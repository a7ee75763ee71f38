"""Field, forces and joint torques against magpylib's object interface (the reference)."""

from __future__ import annotations

import magpylib as magpy
import numpy as np
import pytest
from scipy.constants import mu_0

from twin.config import DEFAULT_SUITE, load_suite
from twin.kinematics import pose_jacobians
from twin.magnetics import (
    field_at,
    field_contour,
    field_jacobian,
    force_torque,
    joint_torques,
    magnetic_surrogate,
    magnets,
    motor_torques,
    to_magpylib,
)


@pytest.fixture(scope="module")
def cfg():
    return load_suite(DEFAULT_SUITE)


def _random_q(rng):
    return rng.uniform([0, -np.pi, -1.0], [0.2, np.pi, 1.0], size=(2, 3))


def test_field_matches_magpylib_getB(cfg):
    rng = np.random.default_rng(10)
    for _ in range(10):
        q = _random_q(rng)
        pts = rng.uniform(-0.3, 0.3, size=(40, 3))
        ref = magpy.getB(to_magpylib(magnets(cfg, q)), pts, sumup=True)
        np.testing.assert_allclose(field_at(cfg, q, pts), ref, rtol=1e-10, atol=1e-14)


def test_field_jacobian_matches_finite_differences(cfg):
    rng = np.random.default_rng(11)
    q = _random_q(rng)
    x = np.array([0.03, -0.05, 0.02])
    B, J = field_jacobian(cfg, q, x)
    h = 1e-6
    for c in range(6):
        dq = np.zeros(6)
        dq[c] = h
        fd = (field_at(cfg, q + dq.reshape(2, 3), x) - field_at(cfg, q - dq.reshape(2, 3), x)) / (
            2 * h
        )
        np.testing.assert_allclose(J[:, c], fd, rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("seed", [None, 12, 13])
def test_force_torque_matches_getFT(cfg, seed):
    # issue 4 item 4: the magnet-magnet force at home within 2 % of magpylib's getFT
    q = np.zeros((2, 3)) if seed is None else _random_q(np.random.default_rng(seed))
    left, right = to_magpylib(magnets(cfg, q))
    F_ref, T_ref = magpy.getFT(left, right, meshing=(30, 30, 28))  # on right, about its centre
    ft = force_torque(cfg, q)
    scale = np.linalg.norm(F_ref)
    np.testing.assert_allclose(ft.force_N[1], F_ref, atol=1e-3 * scale)
    np.testing.assert_allclose(
        ft.torque_Nm[1], T_ref, atol=1e-3 * max(np.linalg.norm(T_ref), scale * 0.1)
    )
    # Newton's third law and the balance of moments
    np.testing.assert_allclose(ft.force_N[0], -ft.force_N[1], atol=1e-8 * scale)
    p = np.array([m["position_m"] for m in magnets(cfg, q)])
    tot = (
        ft.torque_Nm[0]
        + ft.torque_Nm[1]
        + np.cross(p[0], ft.force_N[0])
        + np.cross(p[1], ft.force_N[1])
    )
    np.testing.assert_allclose(tot, 0, atol=1e-6 * scale)


def test_home_force_and_motor_torques(cfg):
    # home: antiparallel moments side by side attract: each magnet pulled toward the other
    ft = force_torque(cfg, np.zeros((2, 3)))
    assert ft.force_N[0, 0] > 0 and ft.force_N[1, 0] < 0
    tm = joint_torques(cfg, np.zeros((2, 3)))
    # zeta is positive toward the patient, so attraction is a positive zeta force on both
    np.testing.assert_allclose(tm[:, 0], abs(ft.force_N[0, 0]), rtol=1e-12)
    rated = np.array(
        [cfg.manipulator.joints[j].motor.rated_torque_Nm for j in ("zeta", "theta", "phi")]
    )
    assert np.all(np.abs(motor_torques(cfg, tm)) < rated)


def _interaction_energy(cfg, q, target, n=6):
    """U = -(1/mu0) int_V J . B_other dV over the target magnet, by Gauss-Legendre in its
    volume with magpylib's getB: an independent route to the generalized forces."""
    prim = magnets(cfg, q)
    src = to_magpylib([prim[1 - target]])[0]
    t = prim[target]
    x, w = np.polynomial.legendre.leggauss(n)
    h = np.array(t["dimension_m"]) / 2
    g = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3) * h
    W = np.einsum("i,j,k->ijk", w, w, w).ravel() * np.prod(h)
    R = np.array(t["rotation"])
    pts = np.array(t["position_m"]) + g @ R.T
    J = R @ np.array(t["polarization_T"])
    return -float(np.sum(W * (src.getB(pts) @ J))) / mu_0


def test_joint_torques_are_minus_energy_gradient(cfg):
    rng = np.random.default_rng(14)
    for _ in range(3):
        q = _random_q(rng)
        tm = joint_torques(cfg, q)
        for k in range(2):
            for j, h in enumerate((1e-4, 1e-4, 1e-4)):
                dq = np.zeros((2, 3))
                dq[k, j] = h
                fd = -(
                    _interaction_energy(cfg, q + dq, k) - _interaction_energy(cfg, q - dq, k)
                ) / (2 * h)
                np.testing.assert_allclose(tm[k, j], fd, rtol=2e-3, atol=2e-3 * np.abs(tm).max())


def test_joint_torques_map_getFT_by_virtual_work(cfg):
    q = _random_q(np.random.default_rng(15))
    left, right = to_magpylib(magnets(cfg, q))
    Jv, Jw = pose_jacobians(cfg, q)
    tm = joint_torques(cfg, q)
    for k, (src, tgt) in enumerate(((right, left), (left, right))):
        F, T = magpy.getFT(src, tgt, meshing=(20, 20, 19))
        np.testing.assert_allclose(
            tm[k], F @ Jv[k] + T @ Jw[k], rtol=0, atol=2e-3 * np.abs(tm).max()
        )


def test_surrogate_first_order(cfg):
    q = _random_q(np.random.default_rng(16))
    T0, q_lin, J = magnetic_surrogate(cfg, q)
    np.testing.assert_allclose(T0, joint_torques(cfg, q), rtol=1e-12)
    np.testing.assert_allclose(q_lin, q.ravel())
    # a move of one planner period at full speed (20 ms x v_max): zeta 2 mm, theta 0.11 rad,
    # phi 0.072 rad; the first-order error is second order in that move
    dq = np.array([0.002, 0.11, 0.072, -0.002, -0.11, 0.072]) * 0.1
    exact = joint_torques(cfg, (q.ravel() + dq).reshape(2, 3))
    lin = T0 + J @ dq
    assert np.max(np.abs(lin - exact)) < 0.01 * np.abs(exact - T0).max() + 1e-3


def test_surrogate_jacobian_matches_central_differences(cfg):
    """The Jacobian's forward differences at 1e-6 (7 evaluations) against central
    differences at 1e-4 of the full model (second order, their own error far smaller):
    at random poses within 0.01 (N/m, N·m/rad) of entries up to about 1500."""
    rng = np.random.default_rng(21)
    for _ in range(4):
        q = _random_q(rng)
        _, _, J = magnetic_surrogate(cfg, q)
        ref = np.empty_like(J)
        for c in range(6):
            dq = np.zeros(6)
            dq[c] = 1e-4
            tp = joint_torques(cfg, (q.ravel() + dq).reshape(2, 3))
            tm = joint_torques(cfg, (q.ravel() - dq).reshape(2, 3))
            ref[:, :, c] = (tp - tm) / 2e-4
        assert np.abs(ref).max() > 10.0  # a real coupling at the pose
        np.testing.assert_allclose(J, ref, rtol=0, atol=0.01)


def test_contour_is_the_half_millitesla_line(cfg):
    q = np.array([[0.2, -1.5, -0.3], [0.2, -1.5, -0.3]])
    c = field_contour(cfg, q, half_extent_m=4.0, n=161)
    assert c.level_T == cfg.safety.pacemaker_line_T
    objs = to_magpylib(magnets(cfg, q))
    for name, lines in c.planes.items():
        assert lines, name
        pts = np.concatenate(lines)[::7]
        B = np.linalg.norm(magpy.getB(objs, pts, sumup=True), axis=1)
        # grid 0.05 m; |B| ~ r^-3 at r ~ 2 m: linear interpolation error well under 2 %
        np.testing.assert_allclose(B, 5e-4, rtol=0.02)
    assert 1.5 < c.max_distance_m < 4.0
