"""H-infinity design path of Sec. IV (servo.design); needs the optional slycot extra."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip(
    "slycot", reason="slycot (GPL-2.0) is the optional 'design' extra; not installed"
)
import control as ct  # in the test extra too

from servo import design, linear  # noqa: E402
from servo.config import load_fixture  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
CFG = load_fixture(ROOT / "configs" / "fixture.toml")


@pytest.fixture(scope="module")
def report():
    return design.design(CFG)


def test_generalized_plant_is_eq12():
    # closed loop of the generalized plant with a test controller equals the blocks of
    # eq. (12) computed by hand with python-control (d-column weighted by W2)
    w = CFG.controller.hinf
    Pg = design.generalized_plant(w)
    K = ct.ss(ct.tf([50.0, 100.0], [1.0, 30.0]))
    CL = Pg.lft(K)
    eps = w.plant_pole_shift_rad_s
    P = ct.tf([1.0], [1.0, 2 * eps, eps**2])
    W3 = ct.tf([w.W3_gain * w.W3_corner_rad_s], [1.0, w.W3_corner_rad_s])
    W4 = ct.tf([w.W4_gain, w.W4_gain * eps], [1.0, w.W4_corner_rad_s])
    C = ct.tf(K)
    S = 1 / (1 + P * C)
    blocks = [[W3 * S * w.W1, -W3 * P * S * w.W2], [W4 * C * S * w.W1, -W4 * P * C * S * w.W2]]
    for f in (0.1, 1.0, 10.0, 100.0):
        s = 2j * math.pi * f
        got = np.asarray(CL(s))
        for i in range(2):
            for j in range(2):
                assert got[i, j] == pytest.approx(complex(blocks[i][j](s)), rel=1e-8)


def test_synthesized_controller_stabilizes_the_double_integrator(report):
    assert math.isfinite(report.gamma) and report.gamma > 0
    assert report.synthesized.analysis.margins.closed_loop_stable
    assert len(report.synthesized.poles) <= 3  # fits the kernel's third-order filter


def test_synthesized_controller_meets_the_ps_requirement(report):
    # paper Sec. IV: |P S| <= -56 dB over 0-0.5 Hz on P = 1/s^2, from the config's weights
    syn = report.synthesized
    assert syn.analysis.ps_max_db <= -56.0
    assert syn.analysis.ps_ok
    # gamma < 1 makes it a guarantee of the weights: |P S| <= gamma / (|W3| W2) in the band
    assert report.gamma < 1.0
    w = CFG.controller.hinf
    num, den = linear.zpk_to_tf(
        syn.gain,
        np.array([complex(*z) for z in syn.zeros]),
        np.array([complex(*p) for p in syn.poles]),
    )
    f = np.linspace(0.01, 0.5, 50)
    s = 2j * np.pi * f
    L = linear.freqresp(num, den, 2 * np.pi * f) / s**2
    ps = np.abs(1 / s**2 / (1 + L))
    w3 = w.W3_gain * w.W3_corner_rad_s / np.abs(s + w.W3_corner_rad_s)
    assert np.all(ps <= report.gamma / (w3 * w.W2) * (1 + 1e-6))
    # margins a practitioner accepts (the shipped eq. (13): 46.8 deg, 9.9): >= 45 deg, >= 2
    m = syn.analysis.margins
    assert m.closed_loop_stable
    assert m.phase_margin_deg >= 45.0
    assert m.gain_margin >= 2.0
    assert syn.meets_time_specs  # req. (i), (ii) on the shaped step with feedforward


def test_fast_mode_removal_keeps_the_controller_below_1e3_rad_s():
    K, _ = design.synthesize(CFG.controller.hinf)
    g, z, p = design._zpk(ct, K)
    gr, zr, pr = design.reduce_fast_modes(g, z, p)
    w = np.logspace(-2, 3, 50)
    # full controller in product form (evaluating the state space with a 1e12 rad/s pole
    # loses every digit); the factors removed are the ones above 1e5 rad/s
    s = 1j * w[:, None]
    full = g * np.prod(s - z[None, :], axis=1) / np.prod(s - p[None, :], axis=1)
    num, den = linear.zpk_to_tf(gr, zr, pr)
    np.testing.assert_allclose(linear.freqresp(num, den, w), full, rtol=1e-5)


def test_shipped_checks_in_the_report(report):
    # reference NOTES: -61.4 dB, 46.8 deg at 7.0 Hz, gain margin 9.9, 12.6 Hz, raw step 33 %
    a = report.shipped.analysis
    assert a.ps_ok and a.ps_max_db == pytest.approx(-61.4, abs=0.05)
    assert a.margins.phase_margin_deg == pytest.approx(46.8, abs=0.05)
    assert a.margins.gain_margin == pytest.approx(9.9, abs=0.05)
    assert report.shipped.step.overshoot_pct == pytest.approx(33.0, abs=2.0)
    # requirements (i), (ii) on the planner-shaped step with acceleration feedforward
    assert report.shipped.meets_time_specs


def test_cli_json_is_one_object(capsys):
    assert design.main(["--config", str(ROOT / "configs" / "fixture.toml"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"gamma", "synthesized", "shipped", "weights"}


def test_cli_bad_config_exits_2(tmp_path, capsys):
    assert design.main(["--config", str(tmp_path / "missing.toml")]) == 2
