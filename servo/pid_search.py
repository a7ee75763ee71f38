"""The PID grid search of issue #3, item 3: can a PID track the Phi sine stably at 36 psi?

The paper (Sec. V) could not tune a PID that met the spec and stayed stable on the
fixture at 36 psi.  :func:`search` runs the parallel PID of the kernel (derivative
filtered at 1 ms, integrator clamped) over the grid :data:`KP`, :data:`KI_OVER_KP`,
:data:`KD` on the Phi sine of requirement (iv) (60 deg, 0.5 Hz, 3 cycles) and reports,
for every gain set, whether it is stable and whether it meets the tracking spec
(max error after the first cycle <= 0.75 deg), with its ``torque_hf_rms_Nm``.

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
#: Derivative gains, N·m s per rad.
KD: tuple[float, ...] = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0)
#: Derivative filter time constant, s (issue #3: 1 ms).
DERIVATIVE_FILTER_S = 1.0e-3
#: Tracking spec on Phi, rad: requirement (iv) = (iii), 0.75 deg.
SPEC_RAD = math.radians(0.75)
#: The sine of requirement (iv) on Phi.
AMPLITUDE_RAD = math.radians(60.0)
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
    """

    kp: float
    ki: float
    kd: float
    spectral_radius: float
    bounded: bool
    max_tracking_error: float | None
    torque_hf_rms_Nm: float | None

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0 and self.bounded

    @property
    def meets_spec(self) -> bool:
        e = self.max_tracking_error
        return self.stable and e is not None and e <= SPEC_RAD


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
        return self.ctc_stable and e is not None and e <= SPEC_RAD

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


def _bounded(res) -> bool:
    e = np.abs(res.reference - res.position_load)
    if not np.all(np.isfinite(e)) or np.max(e) > DIVERGED_RAD:
        return False
    t, T = res.t_s, 1.0 / FREQUENCY_HZ
    second = e[(t >= T) & (t < 2 * T)]
    last = e[t >= t[-1] - T]
    return bool(np.max(last) <= 1.5 * np.max(second) + 1e-6)


def evaluate(args: tuple) -> PIDCandidate:
    """Run one gain set (a picklable task for the process pool)."""
    cfg, joint, kp, ki, kd = args
    c = with_pid(cfg, joint, kp, ki, kd)
    q0 = np.zeros((len(cfg.manipulator_names), 3))
    lin = linearize_closed_loop(c, q0, controller="pid", substeps=4)
    res = run_experiment(
        c,
        kind="sine",
        joint=joint,
        amplitude=AMPLITUDE_RAD,
        frequency=FREQUENCY_HZ,
        cycles=CYCLES,
        controller="pid",
    )
    return PIDCandidate(
        kp,
        ki,
        kd,
        lin.spectral_radius,
        _bounded(res),
        res.metrics.max_tracking_error,
        res.metrics.torque_hf_rms_Nm,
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
    gains = grid() if gains is None else list(gains)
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
    ctc = run_experiment(
        cfg,
        kind="sine",
        joint=joint,
        amplitude=AMPLITUDE_RAD,
        frequency=FREQUENCY_HZ,
        cycles=CYCLES,
        controller="ctc",
    )
    q0 = np.zeros((len(cfg.manipulator_names), 3))
    ctc_lin = linearize_closed_loop(cfg, q0, controller="ctc", substeps=4)
    return PIDSearchResult(
        candidates=tuple(out),
        ctc_max_tracking_error=ctc.metrics.max_tracking_error,
        ctc_torque_hf_rms_Nm=ctc.metrics.torque_hf_rms_Nm,
        ctc_stable=ctc_lin.stable and _bounded(ctc),
    )


def report(res: PIDSearchResult) -> str:
    """A plain-text table of the search (degrees and N·m)."""
    lines = ["kp      ki       kd    rho      bounded  max_err_deg  torque_hf_Nm  stable  spec"]
    for c in res.candidates:
        e = "n/a" if c.max_tracking_error is None else f"{math.degrees(c.max_tracking_error):.3f}"
        h = "n/a" if c.torque_hf_rms_Nm is None else f"{c.torque_hf_rms_Nm:.4f}"
        lines.append(
            f"{c.kp:<7g} {c.ki:<8g} {c.kd:<5g} {c.spectral_radius:.5f}  "
            f"{c.bounded!s:<8} {e:<12} {h:<13} {c.stable!s:<7} {c.meets_spec}"
        )
    ce = res.ctc_max_tracking_error
    lines.append(
        f"CTC: stable {res.ctc_stable}, max error "
        f"{'n/a' if ce is None else f'{math.degrees(ce):.3f}'} deg, torque_hf_rms "
        f"{res.ctc_torque_hf_rms_Nm}"
    )
    b = res.best
    lines.append(
        f"stable: {len(res.stable)} of {len(res.candidates)}; meeting the spec: "
        f"{len(res.meeting_spec)}; ratio {res.smoothness_ratio}; holds: {res.holds}"
    )
    if b is not None:
        lines.append(f"best: kp={b.kp:g} ki={b.ki:g} kd={b.kd:g}")
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover - a tool: python -m servo.pid_search
    import sys

    from twin.config import load_config

    path = sys.argv[1] if len(sys.argv) > 1 else "configs/fixture.toml"
    r = search(load_config(path), progress=lambda k, n: print(f"{k}/{n}", file=sys.stderr))
    print(report(r))
