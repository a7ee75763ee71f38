"""Forward kinematics against an independent composition with scipy's Rotation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from twin.config import DEFAULT_SUITE, load_suite
from twin.kinematics import magnet_poses, magnet_poses_batch, pose_jacobians


@pytest.fixture(scope="module")
def cfg():
    return load_suite(DEFAULT_SUITE)


def _reference(cfg, q):
    """docs/architecture.md: p = p_b + R_b (R_z R_y (0,0,-d3) + (0,0,zeta-L1)), R = R_b R_z R_y,
    R_b = R_y(yaw) R_x(gamma), composed with scipy (intrinsic products of elementary turns)."""
    m = cfg.manipulator.mechanism
    out = []
    for k, name in enumerate(("left", "right")):
        b = cfg.side(name).base
        Rb = (
            Rotation.from_euler("y", b.yaw_rad) * Rotation.from_euler("x", b.gamma_rad)
        ).as_matrix()
        L = (Rotation.from_euler("z", q[k, 1]) * Rotation.from_euler("y", q[k, 2])).as_matrix()
        p = np.array(b.position_m) + Rb @ (L @ [0, 0, -m.d3] + [0, 0, q[k, 0] - m.L1])
        out.append((p, Rb @ L))
    return out


def test_home_matches_contract(cfg):
    # CONTRACT.md: left at -x, right at +x; magnet centre L1 + d3 = 0.68 m from the target
    left, right = magnet_poses(cfg, np.zeros((2, 3)))
    np.testing.assert_allclose(left.position_m, [-0.68, 0, 0], atol=1e-12)
    np.testing.assert_allclose(right.position_m, [0.68, 0, 0], atol=1e-12)
    # each base z (the face normal toward the patient) points at the target
    np.testing.assert_allclose(left.rotation[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(right.rotation[:, 2], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(left.rotation[:, 1], [0, 1, 0], atol=1e-12)  # y up


def test_random_poses_match_reference(cfg):
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.uniform([0, -np.pi, -1.0], [0.22, np.pi, 1.0], size=(2, 3))
        for pose, (p, R) in zip(magnet_poses(cfg, q), _reference(cfg, q), strict=True):
            np.testing.assert_allclose(pose.position_m, p, atol=1e-12)
            np.testing.assert_allclose(pose.rotation, R, atol=1e-12)


def test_batch_matches_single(cfg):
    rng = np.random.default_rng(2)
    Q = rng.uniform(-1, 1, size=(20, 2, 3))
    P, R = magnet_poses_batch(cfg, Q)
    for n in range(20):
        for k, pose in enumerate(magnet_poses(cfg, Q[n])):
            np.testing.assert_allclose(P[n, k], pose.position_m, atol=1e-14)
            np.testing.assert_allclose(R[n, k], pose.rotation, atol=1e-14)


def test_jacobians_match_finite_differences(cfg):
    rng = np.random.default_rng(3)
    q = rng.uniform([0, -np.pi, -1.0], [0.22, np.pi, 1.0], size=(2, 3))
    Jv, Jw = pose_jacobians(cfg, q)
    h = 1e-6
    for k in range(2):
        for j in range(3):
            dq = np.zeros((2, 3))
            dq[k, j] = h
            pp, pm = magnet_poses(cfg, q + dq)[k], magnet_poses(cfg, q - dq)[k]
            np.testing.assert_allclose(
                (pp.position_m - pm.position_m) / (2 * h), Jv[k][:, j], atol=1e-8
            )
            # angular velocity from dR R^T = [w]x
            W = (pp.rotation - pm.rotation) / (2 * h) @ magnet_poses(cfg, q)[k].rotation.T
            w = np.array([W[2, 1], W[0, 2], W[1, 0]])
            np.testing.assert_allclose(w, Jw[k][:, j], atol=1e-8)


def test_bad_joints_rejected(cfg):
    with pytest.raises(ValueError, match="shape"):
        magnet_poses(cfg, np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        magnet_poses(cfg, np.full((2, 3), np.nan))
