"""H-infinity mixed-sensitivity design of the joint loop C(s), Sec. IV eq. (12).

A design tool, not runtime code: it needs python-control and slycot (GPL-2.0, the
optional ``design`` extra), imported lazily.  It synthesizes C(s) from the weights in
``[controller.hinf]`` and reports the requirement checks of Sec. IV for the synthesized
controller and for the shipped C(s) of eq. (13) side by side::

    python -m servo.design --config configs/fixture.toml [--json]

Generalized plant (eq. (12))
----------------------------
Exogenous inputs w1 (reference, r = W1 w1) and w2 (disturbance at the plant input,
d = W2 w2, the d of eq. (11)); control input v; errors z1 = W3 e, z2 = W4 v; measurement
e = r - q with q = P (v + d).  Closed loop::

    [z1]   [ W3 S W1    -W3 P S W2 ] [w1]
    [z2] = [ W4 C S W1  -W4 T   W2 ] [w2]

(the paper prints W4 T S W1 in the lower right; the transfer from d to v is -T, so the
weight there is W4 T W2).  W1, W2 are constants; W3 = g3 w3/(s + w3) is a first-order
low-pass (|S| small in the tracking band); W4 = g4 (s + eps)/(s + w4) a first-order
high-pass (control effort costly above w4, before the 54 Hz cable mode), with the zero
shifted off s = 0 like the plant, because hinfsyn refuses imaginary-axis zeros.  The plant
is 1/(s + eps)^2 (hinfsyn refuses poles on the imaginary axis; reference NOTES).

The synthesized controller has the order of the generalized plant (4) and, with a cheap
control weight, one very fast pole; that pole is removed exactly below 1e5 rad/s
(:func:`reduce_fast_modes`), leaving order 3 (the kernel runs third-order filters), and
the result is checked on the true 1/s^2.
"""

from __future__ import annotations

import argparse
import cmath
import json
import math
import sys
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from servo import linear, paramdoc
from servo.config import FixtureConfig, HinfWeights, LinearLoop
from servo.pvt import Planner

SLYCOT_MISSING = (
    "the H-infinity design needs python-control and slycot (GPL-2.0, optional): "
    "pip install -e '.[design]'"
)


def _control() -> Any:
    """python-control with slycot, or a RuntimeError saying how to install them."""
    try:
        import control
        import slycot  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError(f"{SLYCOT_MISSING} ({exc})") from None
    return control


@dataclass(frozen=True)
class StepMetrics:
    """Step figures as CONTRACT.md defines them (y_f: mean of the last 10 %).

    Attributes
    ----------
    rise_time_s : float
        10 % to 90 % of the way from y0 to y_f.
    settling_time_s : float
        From the step until |y - y_f| stays within 1 % of |y_f - y0|.
    overshoot_pct : float
        Peak beyond y_f, percent of |y_f - y0|.
    steady_state_error : float
        |r_final - y_f|, rad.
    """

    rise_time_s: float
    settling_time_s: float
    overshoot_pct: float
    steady_state_error: float


def step_metrics(t: np.ndarray, y: np.ndarray, r_final: float) -> StepMetrics:
    """CONTRACT.md step metrics of a response ``y`` at times ``t`` (step at t[0])."""
    n = y.size
    yf = float(np.mean(y[int(0.9 * n) :]))
    y0 = float(y[0])
    span = yf - y0
    x = (y - y0) / span
    i10 = int(np.argmax(x >= 0.1))
    i90 = int(np.argmax(x >= 0.9))
    out = np.nonzero(np.abs(y - yf) > 0.01 * abs(span))[0]
    ts = float(t[out[-1] + 1] - t[0]) if out.size and out[-1] + 1 < n else 0.0
    return StepMetrics(
        rise_time_s=float(t[i90] - t[i10]),
        settling_time_s=ts,
        overshoot_pct=float(max(0.0, 100.0 * (np.max(x) - 1.0))),
        steady_state_error=abs(r_final - yf),
    )


@dataclass(frozen=True)
class ControllerChecks:
    """Requirement checks of Sec. IV for one C(s) on 1/s^2.

    Attributes
    ----------
    gain, zeros, poles : root-locus form of C(s) (rad/s); zeros/poles as [re, im] pairs.
    analysis : linear.LoopAnalysis
        Margins, bandwidth, max |P S| over 0-0.5 Hz against -56 dB.
    step : StepMetrics
        Raw step of ``step_amplitude`` rad through the sampled loop, no feedforward.
    step_feedforward : StepMetrics
        The same step shaped by the planner (PVT, acceleration feedforward, eq. (10)).
    meets_time_specs : bool
        Shaped step: rise <= 100 ms and settling <= 300 ms (requirements (i), (ii)).
    cable_mode_hz : float
        The fixture's cable mode (full model at home, :func:`servo.paramdoc.cable_mode_hz`).
    cable_loop_gain_db, cable_phase_deg : float
        |P C| on 1/s^2 and the phase of C at the cable mode: the gain sets how hard the
        loop drives the mode, a lagging phase takes damping from it (docs/servo.md).
    """

    gain: float
    zeros: list[list[float]]
    poles: list[list[float]]
    analysis: linear.LoopAnalysis
    step: StepMetrics
    step_feedforward: StepMetrics
    meets_time_specs: bool
    cable_mode_hz: float
    cable_loop_gain_db: float
    cable_phase_deg: float


@dataclass(frozen=True)
class DesignReport:
    """The synthesized controller next to the shipped one.

    Attributes
    ----------
    gamma : float
        Achieved H-infinity norm of eq. (12).
    full_order : int
        States of the synthesized controller before reduction.
    synthesized : ControllerChecks
        The synthesized controller with its fast modes removed (:func:`reduce_fast_modes`).
    shipped : ControllerChecks
        C(s) of ``[controller.ctc.phi]`` (eq. (13)).
    weights : dict
        The weights used.
    """

    gamma: float
    full_order: int
    synthesized: ControllerChecks
    shipped: ControllerChecks
    weights: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self), default=_jsonable))


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return str(x)


def generalized_plant(w: HinfWeights) -> Any:
    """State-space generalized plant of eq. (12): inputs (w1, w2, v), outputs (z1, z2, e)."""
    ct = _control()
    eps = w.plant_pole_shift_rad_s
    P = ct.tf([1.0], [1.0, 2 * eps, eps * eps], inputs="pu", outputs="q", name="P")
    W3 = ct.tf(
        [w.W3_gain * w.W3_corner_rad_s],
        [1.0, w.W3_corner_rad_s],
        inputs="e",
        outputs="z1",
        name="W3",
    )
    W4 = ct.tf(
        [w.W4_gain, w.W4_gain * eps], [1.0, w.W4_corner_rad_s], inputs="v", outputs="z2", name="W4"
    )
    W1 = ct.tf(w.W1, 1, inputs="w1", outputs="r", name="W1")
    W2 = ct.tf(w.W2, 1, inputs="w2", outputs="d", name="W2")
    se = ct.summing_junction(inputs=["r", "-q"], output="e", name="sum_e")
    su = ct.summing_junction(inputs=["v", "d"], output="pu", name="sum_u")
    return ct.interconnect(
        [ct.ss(P), ct.ss(W3), ct.ss(W4), ct.ss(W1), ct.ss(W2), se, su],
        inplist=["w1", "w2", "v"],
        outlist=["z1", "z2", "e"],
    )


def synthesize(w: HinfWeights) -> tuple[Any, float]:
    """hinfsyn on eq. (12); returns (K, gamma) with K the full-order state-space controller."""
    ct = _control()
    K, _, gamma, _ = ct.hinfsyn(generalized_plant(w), 1, 1)
    return K, float(gamma)


def reduce_fast_modes(
    gain: float, zeros: np.ndarray, poles: np.ndarray, fast_rad_s: float = 1e5
) -> tuple[float, np.ndarray, np.ndarray]:
    """Drop poles and zeros faster than ``fast_rad_s``, keeping C(s) unchanged below them.

    Notes
    -----
    For |s| << |p|, 1/(s - p) ~ -1/p and (s - z) ~ -z: the gain absorbs those factors.
    A cheap control weight W4 leaves one pole near -1e12 rad/s in the hinfsyn solution;
    this removes it exactly in the band that matters (balanced truncation removed the
    W3 pole instead and lost the low-frequency gain).
    """
    fz = np.abs(zeros) > fast_rad_s
    fp = np.abs(poles) > fast_rad_s
    g = gain * np.prod(-zeros[fz]) / np.prod(-poles[fp])
    return float(np.real(g)), zeros[~fz], poles[~fp]


def _eval_extended(K: Any, s0: complex) -> complex:
    """K(s0) = C (s0 I - A)^-1 B + D in extended precision (Gaussian elimination).

    With a cheap control weight, hinfsyn's realization has entries near 1e14 that cancel;
    float64 evaluation then loses several percent (checked against 60-digit mpmath).
    """
    A = np.asarray(K.A, dtype=np.longdouble)
    n = A.shape[0]
    M = (-A).astype(np.clongdouble)
    M[np.diag_indices(n)] += np.clongdouble(s0)
    x = np.asarray(K.B, dtype=np.longdouble).astype(np.clongdouble)[:, 0].copy()
    for c in range(n):
        piv = c + int(np.argmax(np.abs(M[c:, c])))
        M[[c, piv]] = M[[piv, c]]
        x[[c, piv]] = x[[piv, c]]
        for r in range(c + 1, n):
            f = M[r, c] / M[c, c]
            M[r, c:] -= f * M[c, c:]
            x[r] -= f * x[c]
    for c in range(n - 1, -1, -1):
        x[c] = (x[c] - np.sum(M[c, c + 1 :] * x[c + 1 :])) / M[c, c]
    Cm = np.asarray(K.C, dtype=np.longdouble)[0]
    return complex(np.sum(Cm * x) + np.longdouble(np.asarray(K.D)[0, 0]))


def _zpk(ct: Any, K: Any) -> tuple[float, np.ndarray, np.ndarray]:
    z = np.asarray(ct.zeros(K))
    p = np.asarray(ct.poles(K))
    # root-locus gain from the value at a point away from every root
    s0 = 1j * 1.2345
    g = _eval_extended(K, s0) * np.prod(s0 - p) / np.prod(s0 - z)
    return float(g.real), z, p


def check_controller(
    gain: float,
    zeros: np.ndarray,
    poles: np.ndarray,
    cfg: FixtureConfig,
    step_amplitude: float = math.radians(3.0),
    duration_s: float = 1.0,
) -> ControllerChecks:
    """Sec. IV checks for C(s) = gain prod(s - z)/prod(s - p) on the fixture's Phi joint."""
    num, den = linear.zpk_to_tf(gain, zeros, poles)
    analysis = linear.analyze(num, den)
    Ts = cfg.servo.period_s
    filt = linear.matched_c2d(gain, zeros, poles, Ts)
    n = int(round(duration_s / Ts))
    t = np.arange(n) * Ts
    r = np.full(n, step_amplitude)
    r[0] = 0.0
    q, _ = linear.simulate_sampled_loop(filt, r, np.zeros(n), np.zeros(n), feedforward=False)
    raw = step_metrics(t, q, step_amplitude)
    planner = Planner.from_config(cfg.manipulator, cfg.servo, joints=("phi",))
    tr = planner.move([0.0], [step_amplitude])
    rr, rd, rdd = (x[:, 0] for x in tr.sample(t))
    qf, _ = linear.simulate_sampled_loop(filt, rr, rd, rdd, feedforward=True)
    shaped = step_metrics(t, qf, step_amplitude)

    f_cable = paramdoc.cable_mode_hz(cfg)[0]
    s_c = 2j * math.pi * f_cable
    C_c = complex(gain * np.prod(s_c - np.asarray(zeros)) / np.prod(s_c - np.asarray(poles)))

    def pairs(x: np.ndarray) -> list[list[float]]:
        return [[float(v.real), float(v.imag)] for v in np.sort_complex(np.asarray(x, complex))]

    return ControllerChecks(
        gain=float(gain),
        zeros=pairs(zeros),
        poles=pairs(poles),
        analysis=analysis,
        step=raw,
        step_feedforward=shaped,
        meets_time_specs=shaped.rise_time_s <= 0.1 and shaped.settling_time_s <= 0.3,
        cable_mode_hz=f_cable,
        cable_loop_gain_db=20 * math.log10(abs(C_c) / abs(s_c) ** 2),
        cable_phase_deg=math.degrees(cmath.phase(C_c)),
    )


def design(cfg: FixtureConfig) -> DesignReport:
    """Synthesize C(s) from ``cfg.controller.hinf`` and check it beside the shipped C(s)."""
    ct = _control()
    w = cfg.controller.hinf
    K, gamma = synthesize(w)
    g, z, p = reduce_fast_modes(*_zpk(ct, K))
    shipped: LinearLoop = cfg.controller.ctc.phi
    return DesignReport(
        gamma=gamma,
        full_order=int(K.nstates),
        synthesized=check_controller(g, z, p, cfg),
        shipped=check_controller(
            shipped.gain, np.array(shipped.zeros), np.array(shipped.poles), cfg
        ),
        weights=w.model_dump(),
    )


def _print_text(rep: DesignReport) -> None:
    rows = [
        ("max |PS| 0-0.5 Hz, dB (<= -56)", lambda c: c.analysis.ps_max_db),
        ("phase margin, deg", lambda c: c.analysis.margins.phase_margin_deg),
        ("  at, Hz", lambda c: c.analysis.margins.gain_crossover_hz),
        ("gain margin (upper)", lambda c: c.analysis.margins.gain_margin),
        ("  at, Hz", lambda c: c.analysis.margins.phase_crossover_hz),
        ("gain margin (lower)", lambda c: c.analysis.margins.lower_gain_margin),
        ("bandwidth of T, Hz", lambda c: c.analysis.bandwidth_hz),
        ("raw 3 deg step: rise, ms", lambda c: 1e3 * c.step.rise_time_s),
        ("  settling 1 %, ms", lambda c: 1e3 * c.step.settling_time_s),
        ("  overshoot, %", lambda c: c.step.overshoot_pct),
        ("shaped step + FF: rise, ms (<= 100)", lambda c: 1e3 * c.step_feedforward.rise_time_s),
        ("  settling 1 %, ms (<= 300)", lambda c: 1e3 * c.step_feedforward.settling_time_s),
        ("|PC| at the cable mode, dB", lambda c: c.cable_loop_gain_db),
        ("  phase of C there, deg", lambda c: c.cable_phase_deg),
    ]
    print(f"gamma = {rep.gamma:.4g}, synthesized order {rep.full_order}, fast modes removed")
    print(f"cable mode {rep.shipped.cable_mode_hz:.2f} Hz")
    print(f"{'':40s} {'synthesized':>12s} {'shipped (13)':>12s}")
    for name, f in rows:
        print(f"{name:40s} {f(rep.synthesized):12.4g} {f(rep.shipped):12.4g}")
    s = rep.synthesized
    print(f"synthesized C(s): gain {s.gain:.6g}, zeros {s.zeros}, poles {s.poles}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m servo.design", description="H-infinity design of C(s), Sec. IV eq. (12)"
    )
    ap.add_argument("--config", default="configs/fixture.toml", help="fixture TOML")
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    args = ap.parse_args(argv)
    from servo.config import load_fixture
    from servo.sources import ConfigError

    try:
        cfg = load_fixture(args.config)
    except (ConfigError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        rep = design(cfg)
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(rep.to_json()))
    else:
        _print_text(rep)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
