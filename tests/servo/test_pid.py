"""The PID baseline law (servo.pid) against independent references.

References: python-control discrete transfer functions (forced_response) for the linear
regime; the continuous law U = (kp + ki/s + kd s/(tau s + 1)) E at low frequency.
"""

from __future__ import annotations

import math

import control as ct  # the test reference (test extra)
import numpy as np
import pytest

from servo.config import PIDGains
from servo.pid import PIDState, pid_coefficients, pid_run, pid_step

TS = 0.0005  # paper Sec. V
GAINS = PIDGains(kp=600.0, ki=3000.0, kd=10.0, derivative_filter_s=1e-3, integrator_limit_Nm=9.0)


def test_coefficients():
    c = pid_coefficients(GAINS, TS)
    assert c.alpha == pytest.approx(math.exp(-0.5), rel=1e-15)
    assert c.kd_gain == pytest.approx(10.0 * (1 - math.exp(-0.5)) / TS, rel=1e-15)
    assert c.ki_Ts == pytest.approx(3000.0 * TS, rel=1e-15)


def test_linear_regime_matches_python_control():
    # U(z)/E(z) = kp + ki Ts z/(z - 1) + kd (1 - alpha)/Ts (z - 1)/(z - alpha)
    c = pid_coefficients(GAINS, TS)
    z = ct.tf([1.0, 0.0], [1.0], TS)
    K = c.kp + c.ki_Ts * z / (z - 1) + c.kd_gain * (z - 1) / (z - c.alpha)
    rng = np.random.default_rng(7)
    e = 1e-4 * np.cumsum(rng.normal(size=400))  # small: the integrator stays inside its clamp
    u, st = pid_run(c, e)
    assert abs(st.integral) < c.integrator_limit_Nm
    _, u_ref = ct.forced_response(ct.ss(K), U=e)
    np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-9)


def test_low_frequency_response_matches_continuous_law():
    # at 2 Hz (far below 1/(2 pi tau) = 159 Hz and Nyquist 1 kHz) the discrete law follows
    # kp + ki/s + kd s/(tau s + 1) within 0.5 % in magnitude
    c = pid_coefficients(GAINS, TS)
    w = 2 * math.pi * 2.0
    zz = np.exp(1j * w * TS)
    kd_z = c.kp + c.ki_Ts * zz / (zz - 1) + c.kd_gain * (zz - 1) / (zz - c.alpha)
    s = 1j * w
    k_s = GAINS.kp + GAINS.ki / s + GAINS.kd * s / (GAINS.derivative_filter_s * s + 1)
    assert abs(kd_z) == pytest.approx(abs(k_s), rel=5e-3)


def test_integrator_clamp_anti_windup():
    c = pid_coefficients(GAINS, TS)
    u, st = pid_run(c, np.full(20000, 1.0))  # 10 s of 1 rad error: ki Ts e sums to 30 N m
    assert st.integral == pytest.approx(GAINS.integrator_limit_Nm)
    # after the error flips, the integral leaves the clamp at once (no wound-up store)
    u1, st1 = pid_step(c, st, -1.0)
    assert st1.integral == pytest.approx(GAINS.integrator_limit_Nm - c.ki_Ts)
    assert u[-1] == pytest.approx(c.kp + GAINS.integrator_limit_Nm, rel=1e-9)


def test_state_defaults_zero():
    assert PIDState() == PIDState(0.0, 0.0, 0.0)
