"""The PID grid search of issue #3, item 3: can a PID track the Phi sine stably at 36 psi?

The paper (Sec. V) could not tune a PID that met the spec and stayed stable on the
fixture at 36 psi.  :func:`search` runs the parallel PID of the kernel (derivative
filtered at 1 ms, integrator clamped) over the grid :data:`KP`, :data:`KI_OVER_KP`,
:data:`KD` on the Phi sine of requirement (iv) (60 deg, 0.5 Hz, 3 cycles) and reports,
for every gain set, whether it is stable and whether it meets the spec, with its
``torque_hf_rms_Nm``.  Meeting the spec means all of Sec. IV's requirements that a joint
controller answers for, not the sine alone: (iv) max error after the first cycle <= 0.75
deg (Theta 90 deg: 0.375 deg), and on the planner-shaped 3 deg step of the experiments
(i) rise 10-90 % <= 100 ms, (ii) 1 % settling <= 300 ms, (iii) steady-state error <= 0.75
deg (Theta 0.375 deg).  A PID that tracks the sine but rings or creeps after a step does
not count.

Stability is judged twice: the sampled closed loop linearized with the full model
(cable included) about the start pose (:func:`servo.experiments.linearize_closed_loop`,
spectral radius < 1), and the nonlinear run staying bounded (no error above
:data:`DIVERGED_RAD` and no growth of the error from the second to the last cycle).

The claim holds if no gain set meets the spec stably, or if the smallest
``torque_hf_rms_Nm`` among those that do is at least :data:`SMOOTHNESS_FACTOR` times the
computed-torque loop's on the same run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from servo.experiments import linearize_closed_loop, run_experiment

#: Proportional gains, motor N·m per rad of Phi error.
KP: tuple[float, ...] = (200.0, 400.0, 800.0, 1600.0, 3200.0, 6400.0)
#: Integral gains as multiples of kp, 1/s.
KI_OVER_KP: tuple[float, ...] = (0.0, 5.0, 20.0)
#: Derivative gains, N·m s per rad.  With Phi's 12 kg m^2 (magnet plus drum and motor
#: through the 30:1 drive) a motor N·m per rad gives 2.5 rad/s^2 of Phi: kp = 800 puts
#: the PD crossover near the CTC's 7 Hz, 1600 near 10 Hz, 6400 near 20 Hz, and
#: kd = 2 zeta w_c / 2.5 is 25, 35, 70 for zeta = 0.7; 160 over-damps the fastest.
KD: tuple[float, ...] = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0, 160.0)
#: Derivative filter time constant, s (issue #3: 1 ms).
DERIVATIVE_FILTER_S = 1.0e-3
#: Tracking spec on Phi, rad: requirement (iv) = (iii), 0.75 deg.
SPEC_RAD = math.radians(0.75)
#: The sine of requirement (iv) on Phi.
AMPLITUDE_RAD = math.radians(60.0)
#: Per joint: (sine amplitude, spec) of requirements (iii), (iv), rad (paper Sec. IV).
JOINT_SPECS: dict[str, tuple[float, float]] = {
    "phi": (math.radians(60.0), math.radians(0.75)),
    "theta": (math.radians(90.0), math.radians(0.375)),
    "zeta": (0.0, 0.375e-3),  # no sine in (iv) for zeta: the step alone, 0.375 mm
}
#: The step of requirements (i)-(iii): 3 deg (issue #3 item 1), planner-shaped.
STEP_RAD = math.radians(3.0)
#: Per joint step (m or rad): zeta 5 mm (issue #3 item 5).
STEP_SIZES: dict[str, float] = {"phi": STEP_RAD, "theta": STEP_RAD, "zeta": 5.0e-3}
#: Zeta's grid (motor N·m per m, N·m s per m; the suite's zeta moves 300 kg through a
#: screw, so its gains per metre are larger): kp x KI_OVER_KP x ZETA_KD.
ZETA_KP: tuple[float, ...] = (1000.0, 2000.0, 4000.0, 8000.0, 16000.0, 32000.0)
ZETA_KD: tuple[float, ...] = (0.0, 15.0, 30.0, 60.0, 120.0, 240.0)
#: Requirements (i) and (ii), s.
RISE_MAX_S = 0.100
SETTLING_MAX_S = 0.300
FREQUENCY_HZ = 0.5
CYCLES = 3
#: An error above this (rad) counts as diverged.
DIVERGED_RAD = math.radians(10.0)
#: Issue #3: the claim needs the best PID's torque_hf_rms >= 5 x the CTC's.
SMOOTHNESS_FACTOR = 5.0


@dataclass(frozen=True)
class PIDCandidate:
    """One gain set of the grid and what it did on the Phi sine.

    Attributes
    ----------
    kp, ki, kd : float
        N·m/rad, N·m/(rad s), N·m s/rad (motor torque per Phi error).
    spectral_radius : float
        Of the linearized sampled closed loop (< 1 stable).
    bounded : bool
        The nonlinear run stayed bounded and did not grow.
    max_tracking_error : float or None
        rad, after the first cycle.
    torque_hf_rms_Nm : float or None
    step_rise_s, step_settling_s, step_error : float or None
        The 3 deg step: rise 10-90 %, 1 % settling (s), steady-state error (rad).
    spec_rad : float
        The joint's tracking and steady-state spec, rad (requirements (iii), (iv)).
    """

    kp: float
    ki: float
    kd: float
    spectral_radius: float
    bounded: bool
    max_tracking_error: float | None
    torque_hf_rms_Nm: float | None
    step_rise_s: float | None = None
    step_settling_s: float | None = None
    step_error: float | None = None
    spec_rad: float = SPEC_RAD
    sine_amplitude: float = AMPLITUDE_RAD

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0 and self.bounded

    @property
    def meets_sine(self) -> bool:
        """Requirement (iv); True for a joint without a sine (zeta) once stable."""
        if self.sine_amplitude == 0.0:
            return self.stable
        e = self.max_tracking_error
        return self.stable and e is not None and e <= self.spec_rad

    @property
    def meets_step(self) -> bool:
        r, t, e = self.step_rise_s, self.step_settling_s, self.step_error
        return (
            r is not None
            and t is not None
            and e is not None
            and r <= RISE_MAX_S
            and t <= SETTLING_MAX_S
            and e <= self.spec_rad
        )

    @property
    def meets_spec(self) -> bool:
        return self.meets_sine and self.meets_step


@dataclass(frozen=True)
class PIDSearchResult:
    """The grid, the computed-torque reference and the verdict."""

    candidates: tuple[PIDCandidate, ...]
    ctc_max_tracking_error: float | None
    ctc_torque_hf_rms_Nm: float | None
    ctc_stable: bool

    @property
    def stable(self) -> tuple[PIDCandidate, ...]:
        return tuple(c for c in self.candidates if c.stable)

    @property
    def meeting_spec(self) -> tuple[PIDCandidate, ...]:
        return tuple(c for c in self.candidates if c.meets_spec)

    @property
    def best(self) -> PIDCandidate | None:
        """Smallest torque_hf_rms among those meeting the spec; if none does, the stable
        one with the smallest tracking error; None if none is stable."""
        ok = self.meeting_spec
        if ok:
            return min(ok, key=lambda c: c.torque_hf_rms_Nm or math.inf)
        st = self.stable
        if st:
            return min(st, key=lambda c: c.max_tracking_error or math.inf)
        return None

    @property
    def smoothness_ratio(self) -> float | None:
        """min torque_hf_rms over the spec-meeting PIDs / the CTC's (None if none meets)."""
        ok = self.meeting_spec
        if not ok or not self.ctc_torque_hf_rms_Nm:
            return None
        return min(c.torque_hf_rms_Nm or math.inf for c in ok) / self.ctc_torque_hf_rms_Nm

    @property
    def ctc_meets_spec(self) -> bool:
        e = self.ctc_max_tracking_error
        return self.ctc_stable and e is not None and e <= self.spec_rad

    @property
    def spec_rad(self) -> float:
        return self.candidates[0].spec_rad if self.candidates else SPEC_RAD

    @property
    def holds(self) -> bool | None:
        """Issue #3 item 3: no PID meets the spec stably, or the best is >= 5x rougher
        than the CTC.  None when the CTC itself fails the run (nothing to compare with)."""
        if not self.ctc_meets_spec:
            return None
        r = self.smoothness_ratio
        return r is None or r >= SMOOTHNESS_FACTOR


def with_pid(cfg, joint: str, kp: float, ki: float, kd: float):
    """A copy of ``cfg`` with the PID gains of ``joint`` replaced (filter 1 ms)."""
    ctl = cfg.controller
    g = getattr(ctl.pid, joint).model_copy(
        update={"kp": kp, "ki": ki, "kd": kd, "derivative_filter_s": DERIVATIVE_FILTER_S}
    )
    pid = ctl.pid.model_copy(update={joint: g})
    return cfg.model_copy(update={"controller": ctl.model_copy(update={"pid": pid})})


def with_encoders(cfg, bits: int | None = None, noise_counts: float | None = None):
    """A copy of ``cfg`` whose motor encoders (every joint's) have ``bits`` per revolution
    and ``noise_counts`` rms of noise; None keeps the config's.  Validated as the config
    file would be (bits 8-32, noise >= 0)."""
    from servo.config import Motor, ServoTiming  # noqa: PLC0415

    update: dict = {}
    if noise_counts is not None:
        update["servo"] = ServoTiming.model_validate(
            {**cfg.servo.model_dump(), "encoder_noise_counts": noise_counts}
        )
    if bits is not None:
        man = cfg.manipulator
        joints = {}
        for name in ("zeta", "theta", "phi"):
            j = man.joints[name]
            motor = Motor.model_validate({**j.motor.model_dump(), "encoder_bits": bits})
            joints[name] = j.model_copy(update={"motor": motor})
        update["manipulator"] = man.model_copy(
            update={"joints": man.joints.model_copy(update=joints)}
        )
    return cfg.model_copy(update=update)


def _sine(cfg, joint: str, controller: str):
    return run_experiment(
        cfg,
        kind="sine",
        joint=joint,
        amplitude=JOINT_SPECS[joint][0],
        frequency=FREQUENCY_HZ,
        cycles=CYCLES,
        controller=controller,
    )


def _bounded(res) -> bool:
    """Finite, below DIVERGED_RAD after the first cycle, not growing from the second to
    the last cycle.  The first cycle is left out of the size test: the sine starts at its
    peak velocity (Theta 90 deg: 4.9 rad/s at t = 0), and even the CTC lags 12 deg there."""
    e = np.abs(res.reference - res.position_load)
    t, T = res.t_s, 1.0 / FREQUENCY_HZ
    if not np.all(np.isfinite(e)) or np.max(e[t >= T]) > DIVERGED_RAD:
        return False
    second = e[(t >= T) & (t < 2 * T)]
    last = e[t >= t[-1] - T]
    return bool(np.max(last) <= 1.5 * np.max(second) + 1e-6)


def evaluate(args: tuple) -> PIDCandidate:
    """Run one gain set (a picklable task for the process pool)."""
    cfg, joint, kp, ki, kd = args
    c = with_pid(cfg, joint, kp, ki, kd)
    q0 = np.zeros((len(cfg.manipulator_names), 3))
    lin = linearize_closed_loop(c, q0, controller="pid", substeps=4)
    amp, spec = JOINT_SPECS[joint]
    step = run_experiment(
        c, kind="step", joint=joint, amplitude=STEP_SIZES[joint], controller="pid"
    )
    sm = step.metrics
    if amp > 0.0:
        res = _sine(c, joint, "pid")
        bounded, err, hf = (
            _bounded(res),
            res.metrics.max_tracking_error,
            res.metrics.torque_hf_rms_Nm,
        )
    else:
        e = np.abs(step.reference - step.position_load)
        bounded = bool(np.all(np.isfinite(e)) and sm.settling_time_s is not None)
        err, hf = None, sm.torque_hf_rms_Nm
    return PIDCandidate(
        kp,
        ki,
        kd,
        lin.spectral_radius,
        bounded,
        err,
        hf,
        sm.rise_time_s,
        sm.settling_time_s,
        sm.steady_state_error,
        spec,
        amp,
    )


def grid(
    kp: Sequence[float] = KP, ki_over_kp: Sequence[float] = KI_OVER_KP, kd: Sequence[float] = KD
) -> list[tuple[float, float, float]]:
    """The (kp, ki, kd) triples of the grid."""
    return [(p, r * p, d) for p in kp for r in ki_over_kp for d in kd]


def search(
    cfg,
    joint: str = "phi",
    gains: Sequence[tuple[float, float, float]] | None = None,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> PIDSearchResult:
    """Run the grid on the sine of requirement (iv) and the CTC on the same run.

    Parameters
    ----------
    cfg : FixtureConfig or SuiteConfig
    joint : str
        ``"phi"`` (the issue's) or ``"theta"``.
    gains : sequence of (kp, ki, kd), optional
        Default :func:`grid`.
    workers : int
        Processes (1: in this process).
    progress : callable, optional
        Called with (done, total).
    """
    if gains is None:
        gains = grid(ZETA_KP, KI_OVER_KP, ZETA_KD) if joint == "zeta" else grid()
    gains = list(gains)
    tasks = [(cfg, joint, p, i, d) for p, i, d in gains]
    out: list[PIDCandidate] = []
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for k, c in enumerate(ex.map(evaluate, tasks)):
                out.append(c)
                if progress:
                    progress(k + 1, len(tasks))
    else:
        for k, t in enumerate(tasks):
            out.append(evaluate(t))
            if progress:
                progress(k + 1, len(tasks))
    if JOINT_SPECS[joint][0] > 0.0:
        ctc = _sine(cfg, joint, "ctc")
        ctc_ok = _bounded(ctc)
    else:
        ctc = run_experiment(
            cfg, kind="step", joint=joint, amplitude=STEP_SIZES[joint], controller="ctc"
        )
        ctc_ok = ctc.metrics.settling_time_s is not None
    q0 = np.zeros((len(cfg.manipulator_names), 3))
    ctc_lin = linearize_closed_loop(cfg, q0, controller="ctc", substeps=4)
    return PIDSearchResult(
        candidates=tuple(out),
        ctc_max_tracking_error=ctc.metrics.max_tracking_error,
        ctc_torque_hf_rms_Nm=ctc.metrics.torque_hf_rms_Nm,
        ctc_stable=ctc_lin.stable and ctc_ok,
    )


def report(res: PIDSearchResult) -> str:
    """A plain-text table of the search (degrees and N·m)."""
    zeta = bool(res.candidates) and res.candidates[0].sine_amplitude == 0.0
    unit, k = ("mm", 1e3) if zeta else ("deg", math.degrees(1.0))
    lines = [
        f"kp      ki       kd    rho      bounded  max_err_{unit}  torque_hf_Nm  "
        f"rise_ms  settle_ms  ss_err_{unit}  stable  sine   step   spec"
    ]

    def f(x: float | None, scale: float, fmt: str) -> str:
        return "n/a" if x is None else format(scale * x, fmt)

    for c in res.candidates:
        e = f(c.max_tracking_error, k, ".3f")
        h = f(c.torque_hf_rms_Nm, 1.0, ".4f")
        lines.append(
            f"{c.kp:<7g} {c.ki:<8g} {c.kd:<5g} {c.spectral_radius:.5f}  "
            f"{c.bounded!s:<8} {e:<12} {h:<13} {f(c.step_rise_s, 1e3, '.1f'):<8} "
            f"{f(c.step_settling_s, 1e3, '.1f'):<10} "
            f"{f(c.step_error, k, '.3f'):<11} "
            f"{c.stable!s:<7} {c.meets_sine!s:<6} {c.meets_step!s:<6} {c.meets_spec}"
        )
    ce = res.ctc_max_tracking_error
    lines.append(
        f"CTC: stable {res.ctc_stable}, max error "
        f"{'n/a' if ce is None else f'{k * ce:.3f}'} {unit}, torque_hf_rms "
        f"{res.ctc_torque_hf_rms_Nm}"
    )
    b = res.best
    lines.append(
        f"stable: {len(res.stable)} of {len(res.candidates)}; meeting the sine: "
        f"{sum(c.meets_sine for c in res.candidates)}; the step: "
        f"{sum(c.stable and c.meets_step for c in res.candidates)}; meeting the spec: "
        f"{len(res.meeting_spec)}; ratio {res.smoothness_ratio}; holds: {res.holds}"
    )
    if b is not None:
        lines.append(f"best: kp={b.kp:g} ki={b.ki:g} kd={b.kd:g}")
    return "\n".join(lines)


#: The encoder sweep of :func:`encoder_sensitivity`: bits per motor revolution (the
#: configs' 20 first), then encoder noise at the configs' resolution, counts rms.
SWEEP_BITS: tuple[int, ...] = (20, 16, 14, 13, 12, 11, 10)
SWEEP_NOISE_COUNTS: tuple[float, ...] = (1.0, 10.0, 100.0)


@dataclass(frozen=True)
class EncoderCase:
    """One row of the encoder sweep: the search's verdict with these encoders."""

    encoder_bits: int
    noise_counts: float
    result: PIDSearchResult


def encoder_sensitivity(
    cfg,
    joint: str = "phi",
    bits: Sequence[int] = SWEEP_BITS,
    noise_counts: Sequence[float] = SWEEP_NOISE_COUNTS,
    workers: int = 2,
    progress: Callable[[str], None] | None = None,
) -> list[EncoderCase]:
    """The search again with coarser or noisy motor encoders: the paper blames Fig. 11's
    chatter on "measurement noise and drive train compliance", and the fixture's encoder
    is not published (the configs assume 20 bits per revolution, issue #2).  Each bit
    count with the config's noise, then each noise level with the config's bits."""
    base_bits = cfg.manipulator.joints[joint].motor.encoder_bits
    base_noise = cfg.servo.encoder_noise_counts
    cases = [(b, base_noise) for b in bits] + [(base_bits, n) for n in noise_counts]
    out = []
    for b, n in cases:
        if progress:
            progress(f"encoder {b} bit, noise {n:g} counts")
        r = search(with_encoders(cfg, b, n), joint=joint, workers=workers)
        out.append(EncoderCase(b, n, r))
    return out


def sensitivity_report(cases: Sequence[EncoderCase]) -> str:
    """The sweep as a table: how many PIDs meet the spec, the best one's and the CTC's
    ``torque_hf_rms_Nm``, their ratio and whether item 3's claim holds."""
    lines = [
        "bits  noise_counts  meeting_spec  best_pid (kp/ki/kd)  pid_hf_Nm  ctc_hf_Nm  ratio  holds"
    ]
    for c in cases:
        r, b = c.result, c.result.best
        best = "none" if b is None else f"{b.kp:g}/{b.ki:g}/{b.kd:g}"
        ph = "n/a" if b is None or b.torque_hf_rms_Nm is None else f"{b.torque_hf_rms_Nm:.4f}"
        ch = "n/a" if r.ctc_torque_hf_rms_Nm is None else f"{r.ctc_torque_hf_rms_Nm:.4f}"
        ratio = "n/a" if r.smoothness_ratio is None else f"{r.smoothness_ratio:.2f}"
        lines.append(
            f"{c.encoder_bits:<5} {c.noise_counts:<13g} {len(r.meeting_spec):<13} "
            f"{best:<20} {ph:<10} {ch:<10} {ratio:<6} {r.holds}"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m servo.pid_search [CONFIG] [JOINT] [--encoder-bits N]
    [--encoder-noise-counts X] [--encoder-sweep]``: the grid's table, or the sweep's."""
    import argparse  # noqa: PLC0415
    import sys  # noqa: PLC0415

    from pydantic import ValidationError  # noqa: PLC0415

    from twin.config import load_config  # noqa: PLC0415

    class Parser(argparse.ArgumentParser):
        def error(self, message: str):  # one line, exit 2
            self.exit(2, f"pid_search: {message}\n")

    ap = Parser(prog="python -m servo.pid_search", description=main.__doc__)
    ap.add_argument("config", nargs="?", default="configs/fixture.toml")
    ap.add_argument("joint", nargs="?", default="phi", choices=sorted(JOINT_SPECS))
    ap.add_argument("--encoder-bits", type=int, help="every motor encoder's bits per rev")
    ap.add_argument("--encoder-noise-counts", type=float, help="encoder noise, counts rms")
    ap.add_argument(
        "--encoder-sweep",
        action="store_true",
        help=f"the search at {', '.join(map(str, SWEEP_BITS))} bits, then at noise "
        f"{', '.join(f'{n:g}' for n in SWEEP_NOISE_COUNTS)} counts rms (a table)",
    )
    a = ap.parse_args(argv)
    try:
        cfg = load_config(a.config)
    except (OSError, ValueError) as e:
        ap.error(f"{a.config}: {' '.join(x.strip() for x in str(e).splitlines()[:3])}")
    try:
        cfg = with_encoders(cfg, a.encoder_bits, a.encoder_noise_counts)
    except ValidationError as e:
        err = e.errors()[0]
        opt = "--encoder-bits" if err["loc"][-1] == "encoder_bits" else "--encoder-noise-counts"
        ap.error(f"{opt}: {err['msg']}; got {err['input']}")
    if a.encoder_sweep:
        cases = encoder_sensitivity(cfg, a.joint, progress=lambda m: print(m, file=sys.stderr))
        print(sensitivity_report(cases))
        return 0
    r = search(cfg, joint=a.joint, progress=lambda k, n: print(f"{k}/{n}", file=sys.stderr))
    print(report(r))
    return 0


if __name__ == "__main__":  # pragma: no cover - a tool: python -m servo.pid_search
    raise SystemExit(main())
