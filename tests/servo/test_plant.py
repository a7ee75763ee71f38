"""Physics of the plant as simulated: energy, cable mode, compliance, singular perturbation.

Expected values come from the paper (Sec. III: 0.15 deg/N m compliance, cable resonance
54 Hz theoretical / about 50 Hz measured) and from the model's own conservation laws.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from servo.dynamics import (
    KC,
    NP,
    RHO,
    accel_full,
    accel_reduced,
    energy_full,
    motor_gen_force_reduced,
)
from servo.sim import simulator_for


def _free_sim(cfg, substeps: int):
    """A suite simulator in open loop with friction, inputs and external torques off."""
    sim = simulator_for(
        cfg, mode="torque", timing=cfg.servo.model_copy(update={"substeps": substeps})
    )
    sim.friction_on = 0
    return sim


def _energy(sim) -> tuple[float, float]:
    e = 0.0
    ke = 0.0
    for m in range(sim.n):
        T, ug, us = energy_full(sim.q[m], sim.qd[m], sim.mech[m])
        e += T + ug + us
        ke += T
    return e, ke


def _energy_drift(cfg, substeps: int, duration: float = 10.0) -> float:
    sim = _free_sim(cfg, substeps)
    rng = np.random.default_rng(7)
    # a free motion of both manipulators: joints moving and the cable mode excited
    sim.q[:, :3] = rng.uniform([-0.0, -0.5, -0.3], [0.1, 0.5, 0.3], size=(2, 3))
    sim.q[:, 3] = sim.q[:, 1] + sim.mech[:, RHO] * sim.q[:, 2] + 2e-4
    sim.qd[:, :3] = rng.uniform([-0.02, -0.3, -0.3], [0.02, 0.3, 0.3], size=(2, 3))
    sim.qd[:, 3] = sim.qd[:, 1] + sim.mech[:, RHO] * sim.qd[:, 2]
    sim.set_state(sim.q, sim.qd)
    e0, _ = _energy(sim)
    chunk = 400
    n_chunks = int(round(duration / (chunk * sim.period_s)))
    ref = np.zeros((chunk, 2, 3, 3))
    worst = 0.0
    peak_ke = 0.0
    for _ in range(n_chunks):
        sim.run(ref, log_every=0)
        e, ke = _energy(sim)
        worst = max(worst, abs(e - e0))
        peak_ke = max(peak_ke, ke)
    return worst / peak_ke


def test_energy_conserved_fine_step(suite_cfg):
    """|dE| < 1e-6 of the peak kinetic energy at a fine step: the equations are right.

    The model has no end stops, so the free motion is a pure conservative system."""
    assert _energy_drift(suite_cfg, substeps=20) < 1e-6


def test_energy_conserved_production_step(suite_cfg):
    """|dE| < 1e-3 of the peak kinetic energy at the production sub-step."""
    assert _energy_drift(suite_cfg, substeps=suite_cfg.servo.substeps) < 1e-3


def _linearized_frequencies(p: np.ndarray, q0: np.ndarray) -> np.ndarray:
    def f(x):
        return np.concatenate([x[4:], accel_full(x[:4], x[4:], np.zeros(4), p)])

    x0 = np.concatenate([q0, np.zeros(4)])
    A = np.zeros((8, 8))
    h = 1e-7
    for i in range(8):
        e = np.zeros(8)
        e[i] = h
        A[:, i] = (f(x0 + e) - f(x0 - e)) / (2 * h)
    return np.sort(np.abs(np.linalg.eigvals(A).imag)) / (2 * math.pi)


@pytest.mark.parametrize("name", ["fixture", "suite"])
def test_cable_mode_at_home(name, fixture_cfg, suite_cfg):
    """Paper Sec. III: theoretical 54 Hz, measured about 50 Hz; issue asks 50-58 Hz."""
    cfg = fixture_cfg if name == "fixture" else suite_cfg
    sim = simulator_for(cfg)
    p = sim.mech[0]
    q0 = np.zeros(4)
    # the uncontrolled full model at home (at rest, the cable at its static stretch)
    q0[3] = sim.q[0, 3]
    f = _linearized_frequencies(p, q0)
    assert 50.0 <= f.max() <= 58.0, f


def test_locked_load_compliance(fixture_cfg):
    """Paper Sec. III static test: magnet plate locked, Phi motor torque raised in small
    steps, motor-shaft angle measured: 0.15 deg/N m (within 5 %)."""
    sim = simulator_for(fixture_cfg, mode="torque")
    sim.lock(0, [1, 2])  # theta and the magnet plate (phi) immobilized
    # increased in 0.5 N m steps, as the paper did; regressed on the delivered torque
    # (the gain table is known from the gain test)
    steps = np.arange(0.0, 10.01, 0.5)
    tau_motor = []
    angles = []
    hold = int(0.3 / sim.period_s)
    for tau in steps:
        ref = np.zeros((hold, 1, 3, 3))
        ref[:, 0, 2, 0] = tau
        log = sim.run(ref)
        tau_motor.append(log.torque_motor_Nm[-1, 0, 2])  # delivered, after the gain table
        angles.append(log.position_motor[-50:, 0, 2].mean() * sim.motor_ratio(0)[2])
    tau_motor = np.array(tau_motor)
    angles = np.degrees(np.array(angles))
    # above breakaway; the load-dependent stiction of Phi (3.5 % of the transmitted
    # torque) makes the loading branch read about 2.5 % stiff
    sel = steps >= 3.0
    slope = np.polyfit(tau_motor[sel], angles[sel], 1)[0]
    assert slope == pytest.approx(0.15, rel=0.05)


@njit  # not cached: a test module's cache entry cannot be reloaded by module name
def _rk4_reduced(q, qd, u, p, h, n):
    g = np.empty(3)
    out_q = np.empty((n, 3))
    for k in range(n):
        motor_gen_force_reduced(u, p, g)
        a1 = accel_reduced(q, qd, g, p)
        q2 = q + 0.5 * h * qd
        v2 = qd + 0.5 * h * a1
        a2 = accel_reduced(q2, v2, g, p)
        q3 = q + 0.5 * h * v2
        v3 = qd + 0.5 * h * a2
        a3 = accel_reduced(q3, v3, g, p)
        q4 = q + h * v3
        v4 = qd + h * a3
        a4 = accel_reduced(q4, v4, g, p)
        q = q + h / 6.0 * (qd + 2 * v2 + 2 * v3 + v4)
        qd = qd + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        out_q[k] = q
    return out_q


def test_singular_perturbation_convergence(suite_cfg):
    """As k grows the full model's trajectories converge to the reduced model's (Sec. II)."""
    duration = 0.3
    errors = []
    for factor in (1.0, 10.0, 100.0):
        substeps = int(20 * math.sqrt(factor))
        sim = simulator_for(
            suite_cfg,
            mode="torque",
            timing=suite_cfg.servo.model_copy(update={"substeps": substeps}),
        )
        sim.friction_on = 0
        sim.mech[:, KC] *= factor
        # start rigid: the drum at alpha = theta + rho phi, at rest
        sim.set_state(np.zeros((2, 4)), np.zeros((2, 4)))
        n = int(duration / sim.period_s)
        ref = np.zeros((n, 2, 3, 3))
        # motor torques, N m: a motion that stays within the velocity limits (a faster
        # one would trip the drives' encoder-jump detector)
        ref[:, :, :, 0] = [0.2, 2.0, 3.0]
        log = sim.run(ref)
        p = sim.mech[0]
        u = log.torque_motor_Nm[0, 0, :].copy()  # delivered (gain table applied)
        h = sim.period_s / substeps
        red_end = _rk4_reduced(np.zeros(3), np.zeros(3), u, p, h, n * substeps)
        # the log holds the load at the start of each tick (when the encoders are read)
        red = np.vstack([np.zeros((1, 3)), red_end[substeps - 1 :: substeps][:-1]])
        errors.append(np.abs(log.position_load[:, 0, :] - red).max())
    assert errors[1] < errors[0] and errors[2] < errors[1]
    assert errors[2] < 0.02 * errors[0], errors
    assert sim.mech[0, NP] > 1.0


def test_the_amplifier_inverse_delivers_the_desired_torque(fixture_cfg, suite_cfg):
    """Sec. III's table is delivered / commanded torque at the commanded torque; the
    controller's command for a desired torque x is the u with u ratio(u) = x, exactly
    (the ratio looked up at x missed by up to 0.5 % on the 5-10 N·m slope)."""
    from scipy.optimize import brentq

    from servo import kernel as K
    from servo.sim import JOINTS as K_JOINTS
    from servo.sim import simulator_for

    for cfg in (fixture_cfg, suite_cfg):
        sim = simulator_for(cfg, mode="ctc")
        motor = sim.motor[0]
        for j in range(3):
            assert motor[j, K.M_NTAB] >= 2  # every motor has its table (Sec. III)
            peak = motor[j, K.M_PEAK]
            for x in np.linspace(0.0, 1.5 * peak, 301):
                u = K.amp_inverse(x, motor, j, K.M_CTAB_R)
                delivered = u * K._table(u, motor, j, K.M_CTAB_R)
                assert delivered == pytest.approx(x, rel=1e-12, abs=1e-12), (j, x, u)
            # the same as a root finder on the table as configured (numpy's interp)
            t = np.asarray(cfg.manipulator.joints[K_JOINTS[j]].motor.gain_table_torque_Nm)
            r = np.asarray(cfg.manipulator.joints[K_JOINTS[j]].motor.gain_table_ratio)
            for x in (1.0, 4.9, 6.0, 8.7):
                root = brentq(lambda u: u * np.interp(u, t, r) - x, 0.0, 2.0 * x)  # noqa: B023
                assert K.amp_inverse(x, motor, j, K.M_CTAB_R) == pytest.approx(root, rel=1e-9)


def test_the_kernels_accelerations_are_the_models_matrices_solved(suite_cfg):
    """servo.kernel._accel (the model's scalars, block solves, locked coordinates held)
    against mass_full and bias_full solved by numpy, free and with each lock pattern the
    twin uses (the fixture's absent zeta, a locked load)."""
    from servo.dynamics import bias_full, mass_full
    from servo.kernel import _accel

    sim = simulator_for(suite_cfg, mode="torque")
    p = sim.mech[0]
    rng = np.random.default_rng(21)
    M, b, out = np.empty((4, 4)), np.empty(4), np.empty(4)
    for locked in ([0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 1, 1], [1, 1, 1, 1]):
        lk = np.array(locked, dtype=np.int64)
        free = np.flatnonzero(lk == 0)
        for _ in range(20):
            q = rng.uniform([-0.1, -3.0, -1.2, -3.0], [0.2, 3.0, 1.2, 3.0])
            qd = rng.uniform(-2.0, 2.0, 4)
            Q = rng.normal(0.0, 50.0, 4)
            trig = (math.sin(q[2]), math.cos(q[2]), math.sin(q[1]), math.cos(q[1]))
            _accel(q, qd, Q, p, lk, *trig, out)
            mass_full(q, p, M)
            bias_full(q, qd, p, b)
            want = np.zeros(4)
            if free.size:
                want[free] = np.linalg.solve(M[np.ix_(free, free)], (Q - b)[free])
            np.testing.assert_allclose(out, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())


def test_the_rk4_stages_trig_increments_are_sin_and_cos():
    """servo.kernel._trig_step (sin, cos of an RK4 stage from the step's start by the
    angle-sum formula and the increment's series) against math.sin and math.cos: to
    rounding within TRIG_STEP_MAX, and math itself past it."""
    from servo.kernel import TRIG_STEP_MAX, _trig_step

    step = njit(_trig_step.py_func)
    rng = np.random.default_rng(5)
    worst = 0.0
    for x0 in rng.uniform(-7.0, 7.0, 200):
        s0, c0 = math.sin(x0), math.cos(x0)
        for d in (*rng.uniform(-TRIG_STEP_MAX, TRIG_STEP_MAX, 20), TRIG_STEP_MAX, 0.0):
            s, c = step(x0, s0, c0, x0 + d)
            worst = max(worst, abs(s - math.sin(x0 + d)), abs(c - math.cos(x0 + d)))
        s, c = step(x0, s0, c0, x0 + 0.5)  # a jump: math's own
        assert (s, c) == (math.sin(x0 + 0.5), math.cos(x0 + 0.5))
    assert worst < 4e-16
