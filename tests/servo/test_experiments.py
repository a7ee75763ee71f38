"""Issue #3 "What it must show", on the twin: the experiments and their metrics.

Spec values are the paper's requirements of Sec. IV (i)-(iv); metric definitions are
CONTRACT.md's.  Runs are a few simulated seconds each (the kernel is cached by numba).
Every requirement is asserted at the spec value, never loosened.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from servo.experiments import (
    ExperimentError,
    linearize_closed_loop,
    run_experiment,
    sine_metrics,
    step_metrics,
    torque_hf_rms,
)

DEG = math.pi / 180.0
FS = 2000.0  # paper Sec. V: 0.5 ms servo period


# --- metrics on signals of known shape ----------------------------------------------------
def test_step_metrics_first_order():
    """y = 1 - exp(-t/tau): rise 10-90 % = tau ln 9, 1 % settling = tau ln 100 (analytic)."""
    tau = 0.05
    t = np.arange(0, 2.0, 1 / FS)
    y = 1 - np.exp(-t / tau)
    m = step_metrics(t, np.ones_like(t), y, np.zeros_like(t), FS)
    assert m.rise_time_s == pytest.approx(tau * math.log(9), abs=1.5 / FS)
    # y_f is the mean of the last 10 %, 1 within 1e-16: the band is around it
    assert m.settling_time_s == pytest.approx(tau * math.log(100), abs=1.5 / FS)
    assert m.overshoot_pct == pytest.approx(0.0, abs=1e-9)
    assert m.steady_state_error == pytest.approx(0.0, abs=1e-12)


def test_step_metrics_from_initial_value_and_overshoot():
    """y_0 != 0 (as after stiction) and a 20 % overshoot of a second-order response."""
    t = np.arange(0, 3.0, 1 / FS)
    zeta = -math.log(0.2) / math.sqrt(math.pi**2 + math.log(0.2) ** 2)  # 20 % overshoot
    wn = 30.0
    wd = wn * math.sqrt(1 - zeta**2)
    s = 1 - np.exp(-zeta * wn * t) * (
        np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t)
    )
    y = 0.5 + 0.1 * s
    m = step_metrics(t, np.full_like(t, 0.6), y, np.zeros_like(t), FS)
    assert m.overshoot_pct == pytest.approx(20.0, rel=1e-3)


def test_torque_hf_rms_passes_high_and_stops_low():
    """Butterworth 4th order at 20 Hz: a 100 Hz sine keeps its RMS (1/sqrt 2), 1 Hz is gone."""
    t = np.arange(0, 4.0, 1 / FS)
    hi = np.sin(2 * math.pi * 100 * t)
    lo = 5 * np.sin(2 * math.pi * 1 * t)
    sl = slice(int(FS), int(3 * FS))
    assert torque_hf_rms(hi + lo, FS, sl) == pytest.approx(1 / math.sqrt(2), rel=1e-3)
    assert torque_hf_rms(lo, FS, sl) < 1e-3


def test_sine_metrics_after_first_cycle():
    t = np.arange(0, 6.0, 1 / FS)
    r = np.sin(math.pi * t)
    y = r.copy()
    y[t < 2.0] += 0.5  # the first cycle is not counted
    y[t >= 2.0] += 0.01 * np.sin(7 * t[t >= 2.0])
    m = sine_metrics(t, r, y, np.zeros_like(t), FS, 0.5)
    assert m.rise_time_s is None and m.settling_time_s is None and m.overshoot_pct is None
    assert m.max_tracking_error == pytest.approx(0.01, rel=1e-3)


# --- the fixture at 36 psi ---------------------------------------------------------------
def test_phi_step_3deg(fixture_cfg):
    """Requirements (i)-(iii) on a 3 deg Phi step (paper Fig. 8: rise 30 ms, settle 70 ms)."""
    r = run_experiment(fixture_cfg, kind="step", joint="phi", amplitude=3 * DEG)
    m = r.metrics
    assert m.rise_time_s is not None and m.rise_time_s <= 0.100
    assert m.settling_time_s is not None and m.settling_time_s <= 0.300
    assert m.steady_state_error <= 0.75 * DEG
    d = r.to_dict()
    assert set(d) == {
        "kind",
        "config",
        "manipulator",
        "joint",
        "controller",
        "unit",
        "sample_rate_hz",
        "metrics",
        "samples",
    }
    assert set(d["samples"]) == {
        "t_s",
        "reference",
        "reference_planned",
        "position_load",
        "position_motor",
        "torque_command_Nm",
        "torque_motor_Nm",
    }
    assert d["samples"]["t_s"][0] == 0.0 and d["unit"] == "rad"
    # the planner shapes the step within Phi's acceleration limit (config: 12 rad/s^2)
    acc = np.diff(r.reference_planned, 2) * FS**2
    assert np.max(np.abs(acc)) <= 12.0 * (1 + 1e-6)


def test_theta_sine_90deg(fixture_cfg):
    """Requirement (iv): Theta 90 deg at 0.5 Hz, max error after the first cycle <= 0.375 deg."""
    r = run_experiment(
        fixture_cfg, kind="sine", joint="theta", amplitude=90 * DEG, frequency=0.5, cycles=2
    )
    assert r.metrics.max_tracking_error <= 0.375 * DEG


def test_phi_sine_60deg(fixture_cfg):
    """Requirement (iv): Phi 60 deg at 0.5 Hz, max error after the first cycle <= 0.75 deg."""
    r = run_experiment(
        fixture_cfg, kind="sine", joint="phi", amplitude=60 * DEG, frequency=0.5, cycles=2
    )
    assert r.metrics.max_tracking_error <= 0.75 * DEG


def test_boundary_layer_stable(fixture_cfg):
    """Sec. II: the closed loop with the full model (cable) is stable at several poses."""
    for pose in ([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.5, -0.8]):
        lin = linearize_closed_loop(fixture_cfg, np.array([pose]), substeps=4)
        assert lin.spectral_radius < 1.0, pose


def test_boundary_layer_cable_mode(fixture_cfg):
    """The linearization finds the cable mode near the paper's 54 Hz (Sec. III), and a
    cable damping ratio of 2 % makes the loop stable (the sensitivity the docs report)."""
    q = np.array([[0.0, 0.0, 0.0]])
    lin = linearize_closed_loop(fixture_cfg, q, substeps=4)
    assert 50.0 <= lin.cable_mode_hz <= 60.0
    # without its damper the cable mode is destabilized by the loop's lag at 54 Hz
    assert not linearize_closed_loop(fixture_cfg, q, substeps=4, cable_damping_ratio=0.0).stable
    assert linearize_closed_loop(fixture_cfg, q, substeps=4, cable_damping_ratio=0.02).stable


# --- the PID baseline (issue #3 item 3) ------------------------------------------------------
def test_default_pid_is_a_grid_point_that_meets_the_spec(fixture_cfg):
    """The config's Phi PID (the grid's best, docs/img/pid_grid_phi.txt) meets (i)-(iv)
    stably: the 60 deg sine within 0.75 deg, the 3 deg step within 100 / 300 ms, 0.75 deg."""
    from servo import pid_search as ps

    g = fixture_cfg.controller.pid.phi
    assert (g.kp, g.ki, g.kd) in ps.grid()
    c = ps.evaluate((fixture_cfg, "phi", g.kp, g.ki, g.kd))
    assert c.stable and c.meets_sine and c.meets_step


def test_a_pd_holds_the_piston_on_its_error_alone(fixture_cfg):
    """A PD (ki = 0) has no integrator to preload: after the 3 deg step it holds the
    piston's torque by its error, e_motor = u_hold / kp (the static holding torque of the
    rigid model, independent of the run), not with a hidden bias at the start pose."""
    from servo import experiments as ex
    from servo import pid_search as ps
    from servo.sim import simulator_for

    kp = 1600.0
    c = ps.with_pid(fixture_cfg, "phi", kp, 0.0, 10.0)
    res = run_experiment(c, kind="step", joint="phi", amplitude=3 * DEG, controller="pid")
    q = np.zeros((1, 3))
    q[0, 2] = 3 * DEG
    sim = simulator_for(c, mode="pid", joints=q)
    u_hold = ex._static_motor_torques(sim, 0)[2]
    e_motor = res.reference[-200:] - res.position_motor[-200:]
    assert abs(u_hold) > 5.0  # the piston at 36 psi: most of the rated 9.55 N m
    # friction holds part of it once the motor sticks: within the stiction band
    stiction = 0.15 * fixture_cfg.manipulator.joints["phi"].motor.rated_torque_Nm
    assert abs(np.mean(e_motor) * kp - u_hold) <= stiction


@pytest.mark.xfail(
    strict=True,
    reason="twin: the best PID's torque_hf_rms is 0.42x the CTC's, not >= 5x: 91 % of the "
    "CTC's comes within 60 ms of the velocity reversals, from the 60 % Coulomb compensation "
    "switching sign over its 1 rad/s boundary layer; its C(s) also lags at the 55 Hz cable "
    "mode (closed-loop damping 1.5 %) where the PID's derivative damps it (7.0 %); the "
    "20-bit noiseless encoders give the derivative nothing to chatter on; with 10-bit "
    "encoders the finding holds (5.5x, test_coarse_encoders_reproduce_the_papers_finding; "
    "docs/servo.md)",
)
def test_paper_smoothness_finding(fixture_cfg):
    from servo import pid_search as ps

    g = fixture_cfg.controller.pid.phi
    pid = ps.evaluate((fixture_cfg, "phi", g.kp, g.ki, g.kd))
    ctc = ps._sine(fixture_cfg, "phi", "ctc").metrics
    assert pid.torque_hf_rms_Nm >= ps.SMOOTHNESS_FACTOR * ctc.torque_hf_rms_Nm


def test_with_encoders_changes_the_encoders_only(fixture_cfg):
    from servo import pid_search as ps

    c = ps.with_encoders(fixture_cfg, bits=12, noise_counts=3.0)
    assert c.servo.encoder_noise_counts == 3.0
    for name in ("zeta", "theta", "phi"):
        assert c.manipulator.joints[name].motor.encoder_bits == 12
        before = fixture_cfg.manipulator.joints[name].motor.model_dump()
        after = c.manipulator.joints[name].motor.model_dump()
        assert {k for k in before if before[k] != after[k]} <= {"encoder_bits"}
    assert fixture_cfg.manipulator.joints["phi"].motor.encoder_bits == 20  # a copy
    assert c.controller == fixture_cfg.controller and c.air_piston == fixture_cfg.air_piston
    assert ps.with_encoders(fixture_cfg) == fixture_cfg


def test_pid_search_cli_refuses_bad_encoders_in_one_line(capsys, fixture_path):
    from servo import pid_search as ps

    f = str(fixture_path)
    for argv, name in (
        ([f, "phi", "--encoder-bits", "4"], "--encoder-bits"),
        ([f, "phi", "--encoder-noise-counts", "nan"], "--encoder-noise"),
        ([f, "elbow"], "joint"),
        (["no/such.toml"], "no/such.toml"),
    ):
        with pytest.raises(SystemExit) as e:
            ps.main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and name in err, argv


def test_coarse_encoders_reproduce_the_papers_finding(fixture_cfg):
    """The paper lays Fig. 11's chatter on "measurement noise and drive train compliance".
    With the configs' 20-bit encoders the twin's PIDs are smooth (the xfail above); with
    10 bits per motor revolution (still 0.012 deg of Phi a count, 1/60 of the spec) every
    PID that meets the spec chatters on the counts through its gains, at least 5x the
    CTC (measured 5.48x: docs/img/pid_encoder_sweep_phi.txt), while the CTC still meets it."""
    from servo import pid_search as ps

    r = ps.search(ps.with_encoders(fixture_cfg, bits=10), joint="phi", workers=1)
    assert r.ctc_meets_spec and r.meeting_spec  # PIDs do meet the spec: on smoothness
    assert r.holds and r.smoothness_ratio >= ps.SMOOTHNESS_FACTOR


# --- the suite -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def suite_surrogate(suite_cfg):
    """The other manipulator's magnetic torque, as ``mns experiment`` wires it (item 5)."""
    import functools

    from twin.magnetics import magnetic_surrogate

    return functools.partial(magnetic_surrogate, suite_cfg)


@pytest.mark.parametrize("manipulator", ["left", "right"])
def test_suite_steps(suite_cfg, suite_surrogate, manipulator):
    """(i)-(iii) per joint on the suite: 3 deg Theta and Phi, 5 mm Zeta (ss error <= 0.375 mm),
    with the magnetic surrogate acting."""
    for joint, a, sse in (
        ("phi", 3 * DEG, 0.75 * DEG),
        ("theta", 3 * DEG, 0.375 * DEG),
        ("zeta", 0.005, 0.375e-3),
    ):
        m = run_experiment(
            suite_cfg,
            kind="step",
            joint=joint,
            amplitude=a,
            manipulator=manipulator,
            duration=0.6,
            surrogate=suite_surrogate,
        ).metrics
        assert m.steady_state_error <= sse, joint
        assert m.settling_time_s is not None and m.settling_time_s <= 0.300, joint
        assert m.rise_time_s is not None and m.rise_time_s <= 0.100, joint


@pytest.mark.parametrize("manipulator", ["left", "right"])
def test_suite_sines(suite_cfg, suite_surrogate, manipulator):
    """(iv) on the suite with the magnetic surrogate: Theta 90 deg <= 0.375 deg, Phi 60 deg
    <= 0.75 deg at 0.5 Hz (2 cycles: the metric is after the first)."""
    for joint, a, spec in (("theta", 90 * DEG, 0.375 * DEG), ("phi", 60 * DEG, 0.75 * DEG)):
        m = run_experiment(
            suite_cfg,
            kind="sine",
            joint=joint,
            amplitude=a,
            frequency=0.5,
            cycles=2,
            manipulator=manipulator,
            surrogate=suite_surrogate,
        ).metrics
        assert m.max_tracking_error <= spec, joint


# --- arguments -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw",
    [
        {"joint": "zeta", "amplitude": 0.005},  # the fixture has no zeta
        {"joint": "phi", "amplitude": 90 * DEG},  # beyond the soft limits
        {"joint": "phi", "amplitude": 3 * DEG, "manipulator": "right"},
        {"joint": "phi", "amplitude": 3 * DEG, "move_time": 0.01},  # faster than the limits
        {"joint": "phi", "amplitude": 80 * DEG, "kind": "sine", "frequency": 0.5},
    ],
)
def test_bad_arguments(fixture_cfg, kw):
    with pytest.raises(ExperimentError):
        run_experiment(fixture_cfg, **kw)
