"""C(s) of eq. (13), its pole-zero matched C(z) and the loop checks of Sec. IV.

Independent references: python-control 0.10 (``c2d(..., method="matched")``,
``stability_margins``, ``bandwidth``, ``feedback``) and the coefficients in the reference
NOTES (/work/shared/reference/NOTES.md).
"""

from __future__ import annotations

import math
from pathlib import Path

import control as ct  # the test reference (test extra)
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from servo import linear
from servo.config import LinearLoop, load_fixture

ROOT = Path(__file__).resolve().parents[2]
TS = 0.0005  # paper Sec. V: 0.5 ms


@pytest.fixture(scope="module")
def cfg():
    return load_fixture(ROOT / "configs" / "fixture.toml")


@pytest.fixture(scope="module")
def phi_loop(cfg) -> LinearLoop:
    return cfg.controller.ctc.phi


def _ct_tf(loop: LinearLoop):
    s = ct.tf("s")
    c = ct.tf(loop.gain, 1)
    for z in loop.zeros:
        c = c * (s - z)
    for p in loop.poles:
        c = c / (s - p)
    return c


def test_shipped_loop_is_eq13(phi_loop):
    # paper eq. (13)
    num, den = linear.loop_tf(phi_loop)
    np.testing.assert_allclose(num, 2.6e6 * np.poly([-10.04, -10.04]), rtol=1e-12)
    np.testing.assert_allclose(den, np.poly([-301.0, -200.1, -2.507]), rtol=1e-12)


def test_matched_c2d_against_notes_coefficients(cfg, phi_loop):
    # reference NOTES: (1153.5465 z^2 - 2295.5404 z + 1142.0228) /
    #                  (z^3 - 2.763817 z^2 + 2.541231 z - 0.777397)
    assert cfg.servo.period_s == TS
    f = linear.discretize(phi_loop, cfg.servo.period_s)
    assert f.b.shape == (4,) and f.a.shape == (4,)
    np.testing.assert_allclose(f.b, [0.0, 1153.5465, -2295.5404, 1142.0228], rtol=0, atol=5e-5)
    np.testing.assert_allclose(f.a, [1.0, -2.763817, 2.541231, -0.777397], rtol=0, atol=5e-7)


def test_matched_c2d_against_python_control(phi_loop):
    ref = ct.c2d(_ct_tf(phi_loop), TS, method="matched")
    f = linear.discretize(phi_loop, TS)
    num, den = ref.num[0][0], ref.den[0][0]
    np.testing.assert_allclose(f.b[1:], num, rtol=1e-10)
    np.testing.assert_allclose(f.a, den, rtol=1e-10)
    assert f.dcgain() == pytest.approx(float(ct.dcgain(_ct_tf(phi_loop))), rel=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    gain=st.floats(1e-2, 1e7),
    zeros=st.lists(st.floats(-2000.0, -0.05), min_size=0, max_size=3),
    poles=st.lists(st.floats(-3000.0, -0.05), min_size=3, max_size=3),
    Ts=st.sampled_from([1e-4, 5e-4, 1e-3]),
)
def test_matched_c2d_random_loops_against_python_control(gain, zeros, poles, Ts):
    # python-control c2d(..., "matched") on random real, stable, proper third-order loops
    loop = LinearLoop(gain=gain, zeros=zeros, poles=poles)
    ref = ct.c2d(_ct_tf(loop), Ts, method="matched")
    f = linear.discretize(loop, Ts)
    num, den = np.atleast_1d(ref.num[0][0]), ref.den[0][0]
    # ct.tf may not strip leading zeros the same way; compare in powers of z^-1
    np.testing.assert_allclose(f.a, den, rtol=1e-9, atol=1e-12)
    b_ref = np.zeros(4)
    b_ref[4 - num.size :] = num
    scale = np.max(np.abs(b_ref))
    np.testing.assert_allclose(f.b, b_ref, rtol=1e-8, atol=1e-10 * scale)


def test_zero_at_origin_is_finite_and_low_frequency_consistent():
    # python-control gives NaN here; our rule maps s -> (z - 1)/Ts: check C(z) ~ C(s)
    # at a frequency far below the pole (1 Hz vs 159 Hz): within 1 % in magnitude.
    f = linear.matched_c2d(2.0, [0.0], [-1000.0], TS)
    assert np.all(np.isfinite(f.b))
    w = 2 * math.pi * 1.0
    c_s = linear.freqresp([2.0, 0.0], [1.0, 1000.0], w)
    assert abs(f.freqresp(w)) == pytest.approx(abs(c_s), rel=1e-2)


def test_df2t_equals_lfilter(phi_loop):
    rng = np.random.default_rng(3)
    e = rng.normal(size=500) * 1e-3
    f = linear.discretize(phi_loop, TS)
    np.testing.assert_allclose(
        linear.df2t_filter(f, e), lfilter(f.b, f.a, e), rtol=1e-9, atol=1e-12
    )


def test_margins_of_shipped_loop_against_python_control(phi_loop):
    # reference NOTES: phase margin 46.8 deg at 7.0 Hz, gain margin 9.9 (conditionally stable)
    a = linear.analyze_loop(phi_loop)
    m = a.margins
    gm, pm, _, wpc, wgc, _ = ct.stability_margins(
        _ct_tf(phi_loop) / ct.tf("s") ** 2, returnall=True
    )
    assert m.closed_loop_stable
    assert m.phase_margin_deg == pytest.approx(float(np.min(pm)), abs=1e-6)
    assert m.gain_crossover_hz * 2 * math.pi == pytest.approx(float(wgc[0]), rel=1e-6)
    assert m.gain_margin == pytest.approx(float(np.max(gm)), rel=1e-6)
    assert m.lower_gain_margin == pytest.approx(float(np.min(gm)), rel=1e-6)
    assert sorted([m.lower_phase_crossover_hz, m.phase_crossover_hz]) == pytest.approx(
        sorted(np.asarray(wpc) / (2 * math.pi)), rel=1e-6
    )
    assert m.phase_margin_deg == pytest.approx(46.8, abs=0.05)
    assert m.gain_crossover_hz == pytest.approx(7.0, abs=0.05)
    assert m.gain_margin == pytest.approx(9.9, abs=0.05)


def test_bandwidth_against_python_control(phi_loop):
    # reference NOTES: about 12.6 Hz; python-control bandwidth() of feedback(P C, 1)
    a = linear.analyze_loop(phi_loop)
    T = ct.feedback(_ct_tf(phi_loop) / ct.tf("s") ** 2, 1)
    assert a.bandwidth_hz * 2 * math.pi == pytest.approx(float(ct.bandwidth(T)), rel=1e-4)
    assert a.bandwidth_hz == pytest.approx(12.6, abs=0.05)


def test_ps_bound_of_shipped_loop(phi_loop):
    # paper Sec. IV: |P S| <= -56 dB over 0-0.5 Hz; reference NOTES: -61.4 dB
    a = linear.analyze_loop(phi_loop)
    assert a.ps_ok
    assert a.ps_max_db <= -56.0
    assert a.ps_max_db == pytest.approx(-61.4, abs=0.05)
    # independent: python-control frequency response of P S on a fine grid
    s = ct.tf("s")
    P = 1 / s**2
    PS = ct.minreal(P / (1 + P * _ct_tf(phi_loop)), verbose=False)
    w = np.linspace(1e-3, 2 * math.pi * 0.5, 4001)
    ref_db = 20 * np.log10(np.max(np.abs(PS(1j * w))))
    assert a.ps_max_db == pytest.approx(ref_db, abs=1e-3)


def test_every_shipped_joint_loop_meets_ps_bound(cfg):
    for name in ("zeta", "theta", "phi"):
        assert linear.analyze_loop(getattr(cfg.controller.ctc, name)).ps_ok, name


def test_sampled_loop_step_matches_python_control_discrete_loop(phi_loop):
    # Independent reference: python-control feedback of c2d(1/s^2, zoh) with C(z)
    f = linear.discretize(phi_loop, TS)
    n = 2000
    r = np.full(n, 1.0)
    q, _ = linear.simulate_sampled_loop(f, r, np.zeros(n), np.zeros(n), feedforward=False)
    Pd = ct.c2d(ct.tf([1.0], [1.0, 0.0, 0.0]), TS, method="zoh")
    Cd = ct.tf(f.b[1:], f.a, TS)
    T = ct.feedback(ct.ss(Pd) * ct.ss(Cd), 1)  # state space: tf products near z = 1 lose digits
    _, y = ct.forced_response(T, U=r)
    np.testing.assert_allclose(q, y, atol=1e-9)


def test_matched_c2d_rejects_unstable_pole():
    with pytest.raises(ValueError, match="left half plane"):
        linear.matched_c2d(1.0, [], [-1.0, 0.0, -2.0], TS)


def test_zpk_to_tf_takes_roots_paired_only_to_rounding():
    """A synthesized controller's roots pair only to rounding (slycot's C(s): zeros
    -6.598 +- 6.261j, gain 3.9e3): np.poly then leaves imaginary parts of 1e-9 on
    coefficients of 1e7, which np.real_if_close's absolute test kept complex."""
    a = -6.59788634 + 6.26057808j
    z = np.array([-300.0, a, np.conj(a) * (1 + 4e-16)])  # paired to rounding, not exactly
    assert np.max(np.abs(np.real_if_close(3933.36 * np.poly(z)).imag)) > 0  # the old test
    num, den = linear.zpk_to_tf(3933.36, z, [-3.14159, -110.8 + 84.2j, -110.8 - 84.2j])
    assert num.dtype == float and den.dtype == float
    np.testing.assert_allclose(np.sort_complex(np.roots(num)), np.sort_complex(z), rtol=1e-9)
    with pytest.raises(ValueError, match="conjugate pairs"):
        linear.zpk_to_tf(1.0, [-1.0 + 1.0j], [-2.0])
