"""The paper's experiments of Sec. V on the twin: a shaped step and a tracked sine.

:func:`run_experiment` runs one joint of one manipulator through a step or a sinusoid on
the full plants (cable stretch, LuGre friction, amplifier table, quantized encoders) of
:mod:`servo.sim`, with every other joint (and, on the suite, the other manipulator)
holding its position, and returns an :class:`ExperimentResult` whose :meth:`to_dict` is
the JSON of CONTRACT.md (``mns experiment``).

The metrics are plain functions over arrays (:func:`step_metrics`, :func:`sine_metrics`,
:func:`torque_hf_rms`) so they can be checked on signals of known shape.

Timing
------
Before t = 0 the servo holds the start pose for ``settle_s`` (not reported), so the run
starts settled (a PID's integrator, where ki > 0, is preloaded with the static holding
torque, as a servo does on a bumpless enable; a PD has none and holds on its error).
The reported samples are at t = k Ts, k = 0..N, all taken at the same instant: the load
position, the motor encoder reading and the torque the controller computes from it (as
the kernel logs them).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy import signal

from servo import kernel as K
from servo.config import Joint
from servo.dynamics import NP, NT, NZP, bias_reduced, motor_from_gen_force_reduced
from servo.pvt import Planner
from servo.sim import JOINTS, SimLog, Simulator, simulator_for

Kind = Literal["step", "sine"]

#: Fraction of the run at its end over which y_f and the steady-state error are taken.
FINAL_FRACTION = 0.10
#: Settling band, fraction of |y_f - y_0| (CONTRACT.md: 1 %).
SETTLING_BAND = 0.01
#: High-pass of the torque-smoothness metric: 4th-order Butterworth at 20 Hz.
HF_CUTOFF_HZ = 20.0
HF_ORDER = 4
#: the shortest and longest run, simulated s: the metrics' zero-phase high-pass needs
#: more samples than its padding (15); ten minutes is past any experiment of Sec. V
MIN_RUN_S, MAX_RUN_S = 0.05, 600.0
#: Time the servo holds the start pose before t = 0 (not reported), s.
SETTLE_S = 0.5

#: A magnetic surrogate: joints of all manipulators (n, 3) -> (T0 (n, 3), q_lin (3 n,),
#: J (n, 3, 3 n)), refreshed every planner period (e.g. a partial of
#: ``twin.magnetics.magnetic_surrogate``).
Surrogate = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


class ExperimentError(ValueError):
    """Bad experiment arguments; the message is one line naming what was wrong."""


@dataclass(frozen=True)
class ExperimentMetrics:
    """The metrics of CONTRACT.md, in the joint's unit (rad or m) and s, N·m.

    A metric that does not apply (rise, settling and overshoot of a sine; a time the
    response never reaches) is ``None``.
    """

    rise_time_s: float | None
    settling_time_s: float | None
    overshoot_pct: float | None
    steady_state_error: float | None
    max_tracking_error: float | None
    torque_rms_Nm: float | None
    torque_hf_rms_Nm: float | None

    def to_dict(self) -> dict[str, float | None]:
        return {k: (None if v is None else float(v)) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class ExperimentResult:
    """One experiment: what was asked, its metrics and its samples.

    Attributes
    ----------
    kind, config, manipulator, joint, controller, unit : str
        As in the CONTRACT JSON; ``unit`` is ``"m"`` for zeta, ``"rad"`` otherwise.
    metrics : ExperimentMetrics
    t_s : ndarray, shape (N,)
        Time from the step instant (or the sine's start), s, at the sample rate.
    reference, reference_planned, position_load, position_motor : ndarray, shape (N,)
        Commanded position (the step itself / the sine), the planner's shaped reference
        the servo followed, the true joint position (cable stretch included), and the
        joint position from the motor encoder under the stiff assumption; m or rad.
    torque_command_Nm, torque_motor_Nm : ndarray, shape (N,)
        The controller's motor torque command and the torque the motor delivers, N·m.
    amplitude, frequency_hz, move_time_s, sample_rate_hz : float or None
        The experiment's parameters (SI) as run.
    """

    kind: str
    config: str
    manipulator: str
    joint: str
    controller: str
    unit: str
    metrics: ExperimentMetrics
    t_s: np.ndarray = field(repr=False)
    reference: np.ndarray = field(repr=False)
    reference_planned: np.ndarray = field(repr=False)
    position_load: np.ndarray = field(repr=False)
    position_motor: np.ndarray = field(repr=False)
    torque_command_Nm: np.ndarray = field(repr=False)
    torque_motor_Nm: np.ndarray = field(repr=False)
    amplitude: float = 0.0
    frequency_hz: float | None = None
    move_time_s: float | None = None
    sample_rate_hz: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of CONTRACT.md (``mns experiment --json``)."""
        return {
            "kind": self.kind,
            "config": self.config,
            "manipulator": self.manipulator,
            "joint": self.joint,
            "controller": self.controller,
            "unit": self.unit,
            # the rate of the samples as taken: the servo rate over a whole number, the
            # nearest to --sample-rate (300 Hz at 2 kHz is 2000 / 7 = 285.7 Hz)
            "sample_rate_hz": self.sample_rate_hz,
            "metrics": self.metrics.to_dict(),
            "samples": {
                "t_s": _floats(self.t_s),
                "reference": _floats(self.reference),
                "reference_planned": _floats(self.reference_planned),
                "position_load": _floats(self.position_load),
                "position_motor": _floats(self.position_motor),
                "torque_command_Nm": _floats(self.torque_command_Nm),
                "torque_motor_Nm": _floats(self.torque_motor_Nm),
            },
        }

    def to_json(self) -> str:
        """:meth:`to_dict` as one line of JSON (non-finite values become null)."""
        return json.dumps(self.to_dict(), allow_nan=False)


def _floats(x: np.ndarray) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in np.asarray(x, dtype=float)]


# --------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------
def _final_slice(n: int) -> slice:
    return slice(n - max(1, int(round(FINAL_FRACTION * n))), n)


def torque_hf_rms(torque: np.ndarray, fs: float, window: slice | None = None) -> float:
    """RMS of a torque after a zero-phase high-pass (CONTRACT.md ``torque_hf_rms_Nm``).

    Parameters
    ----------
    torque : ndarray, shape (N,)
        Delivered motor torque, N·m, sampled at ``fs``.
    fs : float
        Sample rate, Hz (above 2 x 20 Hz).
    window : slice, optional
        Samples the RMS is taken over (the whole record is filtered first, so the
        window's edges carry no filter start-up).

    Notes
    -----
    4th-order Butterworth high-pass at 20 Hz, applied forward and backward
    (``scipy.signal.sosfiltfilt``): zero phase, squared magnitude response.
    """
    sos = signal.butter(HF_ORDER, HF_CUTOFF_HZ, btype="highpass", fs=fs, output="sos")
    x = np.asarray(torque, dtype=float)
    hf = signal.sosfiltfilt(sos, x - x.mean())
    w = hf if window is None else hf[window]
    return float(np.sqrt(np.mean(w**2)))


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(x, dtype=float) ** 2)))


def step_metrics(
    t: np.ndarray,
    reference: np.ndarray,
    load: np.ndarray,
    torque: np.ndarray,
    fs: float,
    t_step: float = 0.0,
) -> ExperimentMetrics:
    """Metrics of a step response (CONTRACT.md).

    Parameters
    ----------
    t : ndarray, shape (N,)
        Time, s; ``t[0]`` is at or before the step instant ``t_step``.
    reference : ndarray, shape (N,)
        The step itself (the commanded final position), m or rad.
    load : ndarray, shape (N,)
        True joint position, m or rad.
    torque : ndarray, shape (N,)
        Delivered motor torque, N·m.
    fs : float
        Sample rate of the arrays, Hz.

    Notes
    -----
    As python-control's ``step_info`` but from the initial value: y_0 = load at the step
    instant, y_f = mean load over the last 10 % of the run.  Rise time from 10 % to 90 % of
    the way from y_0 to y_f (first crossings); settling time from the step instant until
    the load stays within +-1 % of |y_f - y_0| around y_f; overshoot the peak beyond y_f
    in the step's direction, percent of |y_f - y_0|; steady-state error the mean
    |reference - load| over the last 10 %; max tracking error the largest
    |reference - load| after settling.
    """
    t = np.asarray(t, float)
    y = np.asarray(load, float)
    r = np.asarray(reference, float)
    n = t.size
    fin = _final_slice(n)
    i0 = int(np.searchsorted(t, t_step - 1e-12))
    y0 = float(y[i0])
    yf = float(np.mean(y[fin]))
    span = yf - y0
    err = np.abs(r - y)
    sse = float(np.mean(err[fin]))
    trms = _rms(torque[i0:])
    thf = torque_hf_rms(torque, fs, slice(i0, n))
    if not np.all(np.isfinite(y)) or abs(span) <= 0.0:
        return ExperimentMetrics(None, None, None, sse, None, trms, thf)
    sgn = 1.0 if span > 0 else -1.0
    frac = sgn * (y[i0:] - y0) / abs(span)  # 0 at y_0, 1 at y_f
    tt = t[i0:]
    rise: float | None = None
    a10 = np.flatnonzero(frac >= 0.1)
    a90 = np.flatnonzero(frac >= 0.9)
    if a10.size and a90.size:
        rise = float(tt[a90[0]] - tt[a10[0]])
    outside = np.flatnonzero(np.abs(y[i0:] - yf) > SETTLING_BAND * abs(span))
    settle: float | None
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] + 1 < tt.size:
        settle = float(tt[outside[-1] + 1] - t_step)
    else:
        settle = None
    overshoot = float(max(0.0, (np.max(frac) - 1.0) * 100.0))
    mte: float | None = None
    if settle is not None:
        mte = (
            float(np.max(err[i0 + outside[-1] + 1 :])) if outside.size else float(np.max(err[i0:]))
        )
    return ExperimentMetrics(rise, settle, overshoot, sse, mte, trms, thf)


def sine_metrics(
    t: np.ndarray,
    reference: np.ndarray,
    load: np.ndarray,
    torque: np.ndarray,
    fs: float,
    frequency_hz: float,
) -> ExperimentMetrics:
    """Metrics of sine tracking (CONTRACT.md): rise, settling and overshoot are null.

    Max tracking error, torque RMS and torque HF RMS are over the time after the first
    cycle (t >= 1/f); the steady-state error is the mean |reference - load| over the last
    10 % of the run.
    """
    t = np.asarray(t, float)
    err = np.abs(np.asarray(reference, float) - np.asarray(load, float))
    n = t.size
    i1 = int(np.searchsorted(t, 1.0 / frequency_hz - 1e-9))
    sse = float(np.mean(err[_final_slice(n)]))
    if i1 >= n - 1:
        return ExperimentMetrics(None, None, None, sse, None, None, None)
    return ExperimentMetrics(
        None,
        None,
        None,
        sse,
        float(np.max(err[i1:])),
        _rms(torque[i1:]),
        torque_hf_rms(torque, fs, slice(i1, n)),
    )


# --------------------------------------------------------------------------------------
# References
# --------------------------------------------------------------------------------------
def _planner(cfg: Any, joint: str) -> Planner:
    """The servo's path planner for the one moving joint."""
    return Planner.from_config(cfg.manipulator, cfg.servo, joints=(joint,))


def _plan_step(
    planner: Planner,
    q_start: float,
    q_goal: float,
    move_time: float | None,
    Ts: float,
    n_ticks: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The planner's shaped move from ``q_start`` to ``q_goal`` at t = k Ts, k < n_ticks.

    Returns r, r_dot, r_ddot (each shape (n_ticks,)) and the move's duration, s.
    """
    try:
        tr = planner.move([q_start], [q_goal], t0=0.0, move_time=move_time)
    except ValueError as exc:
        raise ExperimentError(str(exc)) from None
    r, rd, rdd = tr.sample(Ts * np.arange(n_ticks))
    return r[:, 0], rd[:, 0], rdd[:, 0], float(tr.duration)


def _sine_reference(
    q0: float, amplitude: float, frequency_hz: float, Ts: float, n_ticks: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q0 + A sin(2 pi f t) and its two derivatives at t = k Ts, k < n_ticks."""
    w = 2.0 * math.pi * frequency_hz
    t = Ts * np.arange(n_ticks)
    s, c = np.sin(w * t), np.cos(w * t)
    return q0 + amplitude * s, amplitude * w * c, -amplitude * w * w * s


# --------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------
def _start_value(joint_name: str, joint: Joint, lo_exc: float, hi_exc: float) -> float:
    """Start position of the moving joint: home (0) if the motion fits the soft range,
    else the middle of the soft range (zeta's home is its lower soft limit)."""
    s0, s1 = joint.limits.soft
    if s0 <= lo_exc and hi_exc <= s1:
        return 0.0
    mid = 0.5 * (s0 + s1)
    if s0 <= mid + lo_exc and mid + hi_exc <= s1:
        return mid
    raise ExperimentError(
        f"{joint_name} motion of {lo_exc:+g}..{hi_exc:+g} does not fit the soft limits "
        f"[{s0:g}, {s1:g}]"
    )


def _static_motor_torques(sim: Simulator, m: int) -> np.ndarray:
    """Motor torques (3,) that hold manipulator ``m`` at rest where it is (rigid model):
    B^-1 (k(q) - T_ext(q)), N·m."""
    q = sim.q[m, :3].copy()
    b = np.empty(3)
    bias_reduced(q, np.zeros(3), sim.mech[m], b)
    ext = sim.external_torques(sim.q[:, :3].reshape(-1))[m]
    u = np.empty(3)
    motor_from_gen_force_reduced(b - ext, sim.mech[m], u)
    return u


def _manipulator_index(cfg: Any, manipulator: str) -> int:
    names = tuple(cfg.manipulator_names)
    if manipulator not in names:
        raise ExperimentError(
            f"manipulator must be one of {', '.join(names)} for this config; got {manipulator!r}"
        )
    return names.index(manipulator)


@dataclass(frozen=True)
class CheckedExperiment:
    """What :func:`check_experiment` found the arguments to mean: the manipulator's and
    joint's indices, the servo period, the run's length, the moving joint's start, its
    planner and the reported samples' stride."""

    m: int
    j: int
    Ts: float
    run_s: float
    q_start: float
    planner: Planner
    stride: int


def check_experiment(
    cfg: Any,
    *,
    kind: str = "step",
    joint: str,
    amplitude: float,
    manipulator: str = "left",
    controller: str = "ctc",
    move_time: float | None = None,
    duration: float | None = None,
    frequency: float | None = None,
    cycles: int = 3,
    sample_rate: float | None = None,
) -> CheckedExperiment:
    """The checks of :func:`run_experiment`'s arguments (the same parameters), without
    running it: milliseconds, so a server refuses a request before it queues a job.

    Raises
    ------
    ExperimentError
        On arguments that do not fit the machine (one line naming what was wrong).
    """
    if kind not in ("step", "sine"):
        raise ExperimentError(f"kind must be 'step' or 'sine'; got {kind!r}")
    if controller not in ("ctc", "pid"):
        raise ExperimentError(f"controller must be 'ctc' or 'pid'; got {controller!r}")
    if joint not in JOINTS:
        raise ExperimentError(f"joint must be one of zeta, theta, phi; got {joint!r}")
    m = _manipulator_index(cfg, manipulator)
    jt = cfg.manipulator.joints[joint]
    if not jt.enabled:
        raise ExperimentError(f"joint {joint} is not on this machine ({getattr(cfg, 'kind', '?')})")
    if not math.isfinite(amplitude) or amplitude == 0.0:
        raise ExperimentError(f"amplitude must be finite and nonzero; got {amplitude!r}")
    j = JOINTS.index(joint)
    Ts = float(cfg.servo.period_s)
    fs = 1.0 / Ts
    if kind == "sine":
        if frequency is None or not (math.isfinite(frequency) and frequency > 0):
            raise ExperimentError(f"frequency must be > 0 Hz for a sine; got {frequency!r}")
        if cycles < 1:
            raise ExperimentError(f"cycles must be >= 1; got {cycles}")
        a = abs(amplitude)
        if fs < 4 * HF_CUTOFF_HZ:
            raise ExperimentError(f"servo rate {fs:g} Hz too low for the metrics")
        run_s = float(duration) if duration is not None else cycles / frequency
        lo_exc, hi_exc = -a, a
    else:
        run_s = 1.0 if duration is None else float(duration)
        lo_exc, hi_exc = min(0.0, amplitude), max(0.0, amplitude)
        if move_time is not None and not (math.isfinite(move_time) and move_time > 0):
            raise ExperimentError(f"move-time must be > 0 s; got {move_time!r}")
    if not (math.isfinite(run_s) and MIN_RUN_S <= run_s <= MAX_RUN_S):
        what = "cycles / frequency" if kind == "sine" and duration is None else "duration"
        raise ExperimentError(
            f"{what} must be within [{MIN_RUN_S:g}, {MAX_RUN_S:g}] s; got {run_s!r}"
        )
    if kind == "step" and move_time is not None and move_time >= run_s:
        raise ExperimentError(
            f"move-time {move_time:g} s must be shorter than the duration {run_s:g} s"
        )
    q_start = _start_value(joint, jt, lo_exc, hi_exc)
    planner = _planner(cfg, joint)
    if kind == "sine":
        assert frequency is not None
        try:  # the planner's checks: velocity, acceleration, soft limits
            planner.sine([q_start], [amplitude], frequency, cycles=run_s * frequency)
        except ValueError as exc:
            raise ExperimentError(str(exc)) from None
    stride = 1
    if sample_rate is not None:
        if not (math.isfinite(sample_rate) and 0 < sample_rate <= fs * (1 + 1e-9)):
            raise ExperimentError(f"sample-rate must be in (0, {fs:g}] Hz; got {sample_rate!r}")
        stride = max(1, int(round(fs / sample_rate)))

    if kind == "step":  # the planner's checks of the shaped move
        _plan_step(planner, q_start, q_start + amplitude, move_time, Ts, 1)
    return CheckedExperiment(m, j, Ts, run_s, q_start, planner, stride)


def run_experiment(
    cfg: Any,
    *,
    kind: Kind = "step",
    joint: str,
    amplitude: float,
    manipulator: str = "left",
    controller: str = "ctc",
    move_time: float | None = None,
    duration: float | None = None,
    frequency: float | None = None,
    cycles: int = 3,
    sample_rate: float | None = None,
    progress: Callable[[float], None] | None = None,
    surrogate: Surrogate | None = None,
    config_name: str | None = None,
    settle_s: float = SETTLE_S,
) -> ExperimentResult:
    """Run a step or a sine on one joint of one manipulator of the twin.

    Parameters
    ----------
    cfg : FixtureConfig or SuiteConfig
        The machine (``twin.config.load_config``).
    kind : {"step", "sine"}
    joint : {"zeta", "theta", "phi"}
        The moving joint; every other joint (both manipulators on the suite) holds.
    amplitude : float
        Step size, or the sine's peak, in m (zeta) or rad.
    manipulator : str
        ``"left"`` (the fixture's only one) or ``"right"``.
    controller : {"ctc", "pid"}
        Computed torque with C(z) of eq. (13), or the PID baseline (gains from the config).
    move_time : float, optional
        Step only: the shaped move's duration, s (default: the fastest the joint's
        velocity and acceleration limits allow).
    duration : float, optional
        Run length after t = 0, s.  Step default 1 s.  Sine: if None, ``cycles / frequency``.
    frequency : float
        Sine only, Hz.
    cycles : int
        Sine only: number of periods (when ``duration`` is None).
    sample_rate : float, optional
        Rate of the reported samples, Hz (default and maximum: the servo rate).  The
        metrics are always computed at the servo rate.
    progress : callable, optional
        Called with the fraction done (0..1) every planner period.
    surrogate : callable, optional
        Magnetic joint torques, refreshed every planner period from the joint positions
        (see :data:`Surrogate`); None: no magnetic torque (the fixture's air piston is
        part of its config).
    config_name : str, optional
        What the JSON's ``config`` says (default: the config's ``kind``).
    settle_s : float
        Hold before t = 0, s (not reported).

    Returns
    -------
    ExperimentResult

    Raises
    ------
    ExperimentError
        On arguments that do not fit the machine (one line naming what was wrong).
    """
    c = check_experiment(
        cfg, kind=kind, joint=joint, amplitude=amplitude, manipulator=manipulator,
        controller=controller, move_time=move_time, duration=duration, frequency=frequency,
        cycles=cycles, sample_rate=sample_rate,
    )  # fmt: skip
    m, j, Ts, run_s, q_start, planner, stride = (
        c.m, c.j, c.Ts, c.run_s, c.q_start, c.planner, c.stride
    )  # fmt: skip
    fs = 1.0 / Ts
    n_run = int(round(run_s / Ts))
    n_ticks = n_run + 1  # one more tick: its encoder read and command are sample n_run
    q0 = np.zeros((len(cfg.manipulator_names), 3))
    q0[m, j] = q_start
    sim = simulator_for(cfg, mode=controller, joints=q0)
    planner_ticks = max(1, int(round(cfg.servo.planner_period_s / Ts)))

    def refresh_surrogate() -> None:
        if surrogate is not None:
            sim.set_surrogate(*surrogate(sim.joint_positions))

    if surrogate is not None:
        refresh_surrogate()
        sim.place(q0)
    if controller == "pid":
        # bumpless enable: where there is integral action, the integrator starts at the
        # holding torque a long hold converges to.  A PD (ki = 0) has no integrator, so
        # no such bias: it holds the load on its error alone, as a real PD does.
        for mm in range(sim.n):
            has_i = sim.ctrl[mm, :, K.C_KI] != 0.0
            sim.cstate[mm, :, K.S_INT] = np.where(has_i, _static_motor_torques(sim, mm), 0.0)

    # settle: hold the start pose
    n_settle = max(1, int(round(settle_s / Ts)))
    hold = sim.hold_reference(1)[0]
    hold[:, :, 0] = q0
    settle_log: SimLog | None = None
    done = 0
    while done < n_settle:
        k = min(planner_ticks, n_settle - done)
        settle_log = sim.run(np.repeat(hold[None], k, axis=0))
        refresh_surrogate()
        done += k
    assert settle_log is not None

    # the reference of the moving joint
    move_s: float | None = None
    if kind == "step":
        goal = q_start + amplitude
        r, rd, rdd, move_s = _plan_step(planner, q_start, goal, move_time, Ts, n_ticks)
        commanded = np.full(n_ticks, goal)
    else:
        assert frequency is not None
        r, rd, rdd = _sine_reference(q_start, amplitude, frequency, Ts, n_ticks)
        commanded = r
    ref = np.repeat(hold[None], n_ticks, axis=0)
    ref[:, m, j, 0] = r
    ref[:, m, j, 1] = rd
    ref[:, m, j, 2] = rdd

    logs: list[SimLog] = []
    done = 0
    while done < n_ticks:
        k = min(planner_ticks, n_ticks - done)
        logs.append(sim.run(ref[done : done + k]))
        refresh_surrogate()
        done += k
        if progress is not None:
            progress(done / n_ticks)

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(lg, name)[:, m, j] for lg in logs])

    # the kernel logs the load at the instant the encoders are read, and the torques
    # computed from that reading
    load = cat("position_load")
    motor = cat("position_motor")
    tau_cmd = cat("torque_command_Nm")
    tau_mot = cat("torque_motor_Nm")
    t = Ts * np.arange(n_ticks)
    if kind == "step":
        met = step_metrics(t, commanded, load, tau_mot, fs)
    else:
        assert frequency is not None
        met = sine_metrics(t, commanded, load, tau_mot, fs, frequency)
    sl = slice(None, None, stride)
    return ExperimentResult(
        kind=kind,
        config=config_name or str(getattr(cfg, "kind", "config")),
        manipulator=manipulator,
        joint=joint,
        controller=controller,
        unit="m" if joint == "zeta" else "rad",
        metrics=met,
        t_s=t[sl],
        reference=commanded[sl],
        reference_planned=r[sl],
        position_load=load[sl],
        position_motor=motor[sl],
        torque_command_Nm=tau_cmd[sl],
        torque_motor_Nm=tau_mot[sl],
        amplitude=float(amplitude),
        frequency_hz=None if frequency is None or kind == "step" else float(frequency),
        move_time_s=move_s,
        sample_rate_hz=fs / stride,
    )


__all__ = [
    "ExperimentError",
    "ExperimentMetrics",
    "ExperimentResult",
    "run_experiment",
    "sine_metrics",
    "step_metrics",
    "torque_hf_rms",
]


# --------------------------------------------------------------------------------------
# Closed-loop linearization with the full model (the boundary-layer check of Sec. II)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LinearizationResult:
    """Eigenvalues of the closed loop linearized about a rest pose.

    Attributes
    ----------
    joints : ndarray, shape (n, 3)
        The pose (m, rad, rad per manipulator).
    controller : str
    z_eigenvalues : ndarray of complex
        Of the sampled loop (ZOH plant over Ts, the kernel's discrete controller).
    s_equivalent : ndarray of complex
        ln(z) / Ts: the continuous-time equivalents, rad/s.
    spectral_radius : float
        max |z|; the loop is stable when < 1.
    max_real_s : float
        max Re(ln z / Ts), 1/s: the stability margin (negative: decay rate of the
        slowest or least damped mode).
    cable_mode_hz, cable_mode_damping : float
        The mode whose frequency is nearest the cable's (highest lightly damped
        oscillatory mode below Nyquist): its frequency and damping ratio.
    """

    joints: np.ndarray
    controller: str
    z_eigenvalues: np.ndarray = field(repr=False)
    s_equivalent: np.ndarray = field(repr=False)
    spectral_radius: float
    max_real_s: float
    cable_mode_hz: float
    cable_mode_damping: float

    @property
    def stable(self) -> bool:
        return bool(self.spectral_radius < 1.0)


def _free_coords(sim: Simulator) -> list[tuple[int, int]]:
    return [(m, c) for m in range(sim.n) for c in range(4) if sim.locked[m, c] == 0]


def _tick_map(
    sim: Simulator,
    mode: str,
    x: np.ndarray,
    r: np.ndarray,
    substeps: int,
    cable_damping: np.ndarray,
) -> np.ndarray:
    """One servo tick of the noiseless, friction-free, unsaturated loop: state -> state.

    State: free plant coordinates, their velocities, then 3 controller states per joint
    (CTC: the DF2T states w1..w3; PID: integrator, filtered derivative, previous error).
    """
    from servo.dynamics import (  # noqa: PLC0415
        bias_full,
        joints_from_motors,
        mass_full,
        mass_reduced,
        motor_angles,
    )

    free = _free_coords(sim)
    nf = len(free)
    n = sim.n
    q = sim.q.copy()
    qd = np.zeros((n, 4))
    for i, (m, c) in enumerate(free):
        q[m, c] = x[i]
        qd[m, c] = x[nf + i]
    cs = x[2 * nf :].reshape(n, 3, 3).copy()
    Ts = sim.period_s
    # encoders (exact) and stiff joint estimates
    qm = np.zeros((n, 3))
    ang = np.empty(3)
    for m in range(n):
        motor_angles(q[m], sim.mech[m], ang)
        out = np.empty(3)
        joints_from_motors(ang, sim.mech[m], out)
        qm[m] = out
    u = np.zeros((n, 3))
    ext_est = sim.external_torques(qm.reshape(-1), estimate=True)
    for m in range(n):
        p = sim.mech[m]
        c = sim.ctrl[m]
        if mode == "ctc":
            g = np.zeros(3)
            for j in range(3):
                e = r[m, j] - qm[m, j]
                w1, w2, w3 = cs[m, j]
                y = c[j, K.C_B0] * e + w1
                cs[m, j, 0] = c[j, K.C_B1] * e - c[j, K.C_A1] * y + w2
                cs[m, j, 1] = c[j, K.C_B2] * e - c[j, K.C_A2] * y + w3
                cs[m, j, 2] = c[j, K.C_B3] * e - c[j, K.C_A3] * y
                g[j] = y
            M3 = np.empty((3, 3))
            mass_reduced(qm[m], p, M3)
            b3 = np.empty(3)
            bias_reduced(qm[m], np.zeros(3), p, b3)
            rhs = M3 @ g + b3 - (1.0 - c[0, K.C_TMEST]) * ext_est[m]
            uu = np.empty(3)
            motor_from_gen_force_reduced(rhs, p, uu)
            u[m] = uu
        else:
            for j in range(3):
                e = r[m, j] - qm[m, j]
                integ, df, eprev = cs[m, j]
                de = (e - eprev) / Ts
                # the kernel's own filter (pole-zero matched, servo.pid): the backward
                # form Ts / (tau + Ts) put its pole at 0.667, not 0.607 (review 2026-12-21)
                a_f = 1.0 - math.exp(-Ts / c[j, K.C_TAUD])
                df = df + a_f * (de - df)
                integ = integ + c[j, K.C_KI] * e * Ts
                cs[m, j] = (integ, df, e)
                u[m, j] = c[j, K.C_KP] * e + integ + c[j, K.C_KD] * df

    def accel(qq: np.ndarray, vv: np.ndarray) -> np.ndarray:
        ext = sim.external_torques(qq[:, :3].reshape(-1))
        acc = np.zeros((n, 4))
        for m in range(n):
            p = sim.mech[m]
            M = np.empty((4, 4))
            b = np.empty(4)
            mass_full(qq[m], p, M)
            bias_full(qq[m], vv[m], p, b)
            Q = np.array(
                [
                    p[NZP] * u[m, 0] + ext[m, 0],
                    p[NT] * u[m, 1] + (1.0 - p[NP]) * u[m, 2] + ext[m, 1],
                    ext[m, 2],
                    p[NP] * u[m, 2],
                ]
            )
            # cable damping (optional, for the sensitivity study): on the stretch rate
            from servo.dynamics import RALPHA, RPHI  # noqa: PLC0415

            stretch_rate = vv[m, 2] * p[RPHI] + p[RALPHA] * (vv[m, 1] - vv[m, 3])
            fd = cable_damping[m] * stretch_rate
            Q[1] -= fd * p[RALPHA]
            Q[2] -= fd * p[RPHI]
            Q[3] += fd * p[RALPHA]
            idx = [cc for cc in range(4) if sim.locked[m, cc] == 0]
            sol = np.linalg.solve(M[np.ix_(idx, idx)], (Q - b)[idx])
            acc[m, idx] = sol
        return acc

    h = Ts / substeps
    for _ in range(substeps):
        k1v = accel(q, qd)
        k1q = qd
        k2q = qd + 0.5 * h * k1v
        k2v = accel(q + 0.5 * h * k1q, k2q)
        k3q = qd + 0.5 * h * k2v
        k3v = accel(q + 0.5 * h * k2q, k3q)
        k4q = qd + h * k3v
        k4v = accel(q + h * k3q, k4q)
        q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = qd + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    out = np.empty_like(x)
    for i, (m, c) in enumerate(free):
        out[i] = q[m, c]
        out[nf + i] = qd[m, c]
    out[2 * nf :] = cs.reshape(-1)
    return out


def linearize_closed_loop(
    cfg: Any,
    joints: np.ndarray,
    controller: str = "ctc",
    substeps: int = 8,
    cable_damping_ratio: float | None = None,
) -> LinearizationResult:
    """Closed-loop eigenvalues of the sampled servo with the full model, about a rest pose.

    Parameters
    ----------
    cfg : FixtureConfig or SuiteConfig
    joints : ndarray, shape (n, 3)
        Rest pose of every manipulator (m, rad, rad); the references equal it.
    controller : {"ctc", "pid"}
    substeps : int
        RK4 steps per servo period for the ZOH plant map.
    cable_damping_ratio : float, optional
        Override the configured cable damper (``mechanism.cable_damping_ratio``, sized on
        the two-inertia cable mode) with a damper of this damping ratio with the drum
        side held; for sensitivity studies.  None: the configured damper.

    Notes
    -----
    The map of one servo tick (exact encoders, the kernel's discrete controller, torques
    held over the tick, the full plant of eqs. (4)-(7) integrated over it) is linearized
    by central differences about the pose held at rest by :meth:`Simulator.place`.
    Friction is left out (it only dissipates while sliding; at rest its bristles stiffen
    the drive), as are saturation and the amplifier table (the controller inverts it).
    The tracking references' feedforward and velocities vanish at rest, so the friction
    compensation does too.  This is the boundary-layer check of Sec. II: the fast cable
    dynamics with the controller inserted.
    """
    from servo.dynamics import CDAMP, IPM, IPR, IPS, KC, RALPHA  # noqa: PLC0415

    q0 = np.asarray(joints, float).reshape(len(cfg.manipulator_names), 3)
    sim = simulator_for(cfg, mode=controller, joints=q0)
    free = _free_coords(sim)
    nf = len(free)
    n = sim.n
    x0 = np.zeros(2 * nf + 9 * n)
    for i, (m, c) in enumerate(free):
        x0[i] = sim.q[m, c]
    r = q0.copy()
    cd = np.zeros(n)
    for m in range(n):
        p = sim.mech[m]
        if cable_damping_ratio is None:
            cd[m] = p[CDAMP]
            continue
        # drum-side inertia at the drum, the cable as a torsion spring k r_alpha^2 on it
        ja = p[NP] ** 2 * (p[IPM] + p[IPR]) + p[IPS]
        kt = p[KC] * p[RALPHA] ** 2
        cd[m] = cable_damping_ratio * 2.0 * math.sqrt(kt * ja) / p[RALPHA] ** 2
    scale = np.concatenate([np.full(nf, 1e-6), np.full(nf, 1e-4), np.full(9 * n, 1e-6)])
    J = np.empty((x0.size, x0.size))
    for i in range(x0.size):
        d = np.zeros_like(x0)
        d[i] = scale[i]
        fp = _tick_map(sim, controller, x0 + d, r, substeps, cd)
        fm = _tick_map(sim, controller, x0 - d, r, substeps, cd)
        J[:, i] = (fp - fm) / (2 * scale[i])
    # controller states of locked joints (the fixture's zeta) drive nothing: drop them
    keep = list(range(2 * nf)) + [
        2 * nf + 9 * m + 3 * j + i
        for m in range(n)
        for j in range(3)
        for i in range(3)
        if sim.locked[m, j] == 0
        # a PID without integral action keeps a dead integrator state (z = 1): drop it
        and not (controller == "pid" and i == 0 and sim.ctrl[m, j, K.C_KI] == 0.0)
    ]
    z = np.linalg.eigvals(J[np.ix_(keep, keep)])
    Ts = sim.period_s
    zz = z[np.abs(z) > 1e-12]
    s = np.log(zz.astype(complex)) / Ts
    osc = s[(np.imag(s) > 2 * math.pi * 5.0)]
    if osc.size:
        # the cable mode: the least damped oscillatory mode above 5 Hz
        zeta = -np.real(osc) / np.abs(osc)
        k = int(np.argmin(zeta))
        cab_hz, cab_z = float(np.abs(osc[k]) / (2 * math.pi)), float(zeta[k])
    else:
        cab_hz, cab_z = float("nan"), float("nan")
    return LinearizationResult(
        joints=q0,
        controller=controller,
        z_eigenvalues=z,
        s_equivalent=s,
        spectral_radius=float(np.max(np.abs(z))),
        max_real_s=float(np.max(np.real(s))),
        cable_mode_hz=cab_hz,
        cable_mode_damping=cab_z,
    )
