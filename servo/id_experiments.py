"""The experiments of Sec. III run on a twin: they produce the signals the estimators read.

Each ``run_*`` function builds a :class:`~servo.sim.Simulator` for a fixture (or suite)
configuration, drives one joint as the paper did, and returns an :class:`IdRun`: the logged
signals of the joint (the recordings' columns, CONTRACT.md) and the estimate computed from
them by :mod:`servo.identification`.  The only things taken from the configuration besides
the twin itself are data-sheet constants (rated torque and speed, gear ratio) and the
controller as designed (for the nominal curve of Fig. 4): the estimators never see the
twin's friction, stiffness or gain table.

Encoder quantization is always on in the kernel; ``noise_counts`` (default 1 count rms)
adds encoder noise as the issue asks.  The gain test runs on a small separate simulation of
one motor with an inertia disk (:func:`disk_test_kernel`), with the amplifier table and the
encoder resolution of the configured motor.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from servo import identification as ident
from servo.config import FixtureConfig, Joint
from servo.sim import JOINTS, SimLog, Simulator, simulator_for

Progress = Callable[[str], None]


def _quiet(msg: str) -> None:
    del msg


def stderr_progress(msg: str) -> None:
    """Progress lines for long runs (the CLI's stderr)."""
    print(msg, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------
# Signals of one joint
# --------------------------------------------------------------------------------------
#: the signal fields of :class:`JointLog`, in order
LOG_FIELDS = (
    "t_s",
    "reference",
    "position_motor",
    "position_load",
    "torque_command_Nm",
    "torque_motor_Nm",
)
#: the fewest rows of a log an estimate is tried on (10 ms at the servo rate)
MIN_LOG_ROWS = 20


@dataclass(frozen=True)
class JointLog:
    """The recordings' five signals of one joint, each shape (n,), and the time."""

    t_s: np.ndarray
    reference: np.ndarray
    position_motor: np.ndarray
    position_load: np.ndarray
    torque_command_Nm: np.ndarray
    torque_motor_Nm: np.ndarray

    @staticmethod
    def from_sim(log: SimLog, joint: int, manipulator: int = 0) -> JointLog:
        return JointLog(
            log.t_s.copy(),
            log.reference[:, manipulator, joint].copy(),
            log.position_motor[:, manipulator, joint].copy(),
            log.position_load[:, manipulator, joint].copy(),
            log.torque_command_Nm[:, manipulator, joint].copy(),
            log.torque_motor_Nm[:, manipulator, joint].copy(),
        )

    @staticmethod
    def from_recording(rec: ident.Recording, manipulator: str, joint: str) -> JointLog:
        """One joint of a recording; raises ValueError (naming what) for a log no estimate
        can use: fewer than :data:`MIN_LOG_ROWS` rows, a time or a signal of this joint
        not finite."""
        t = np.asarray(rec.t_s, dtype=float)
        if t.size < MIN_LOG_ROWS:
            raise ValueError(f"{t.size} rows; an estimate needs {MIN_LOG_ROWS} at least")
        if not np.all(np.isfinite(t)):  # (it may start again: runs one after another)
            raise ValueError(f"t_s is not finite at row {int(np.argmin(np.isfinite(t)))}")
        s = rec.joint(manipulator, joint)
        for name in LOG_FIELDS[1:]:
            bad = np.flatnonzero(~np.isfinite(np.asarray(s[name], dtype=float)))
            if bad.size:
                raise ValueError(
                    f"{manipulator}.{joint}.{name} is not finite at t_s = {t[bad[0]]:g} s "
                    f"({bad.size} rows)"
                )
        return JointLog(
            t,
            s["reference"],
            s["position_motor"],
            s["position_load"],
            s["torque_command_Nm"],
            s["torque_motor_Nm"],
        )

    @staticmethod
    def concat(parts: Sequence[JointLog]) -> JointLog:
        return JointLog(*(np.concatenate([getattr(p, f) for p in parts]) for f in LOG_FIELDS))

    def sliced(self, sl: slice) -> JointLog:
        """The same signals over ``sl`` of the samples."""
        return JointLog(*(getattr(self, f)[sl] for f in LOG_FIELDS))

    def write_csv(self, path: Any, manipulator: str, joint: str) -> None:
        """This joint's signals in the recordings layout (other joints written as 0)."""
        sig = {(manipulator, joint, s): getattr(self, s) for s in ident.CSV_SIGNALS}
        ident.write_recording_csv(path, self.t_s, sig, [manipulator])


@dataclass(frozen=True)
class IdRun:
    """One identification experiment: its log, the estimate, and what produced them."""

    kind: str
    joint: str
    log: JointLog
    result: Any
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class DataSheet:
    """Data-sheet constants of one joint's drive: the estimators' only prior knowledge.

    ``gear_ratio`` is motor rad per joint unit under the stiff assumption (N_Z P, N_T1 N_T2
    or N_P r_phi / r_alpha).
    """

    rated_torque_Nm: float
    rated_speed_rad_s: float
    peak_torque_Nm: float
    max_speed_rad_s: float
    gear_ratio: float
    encoder_bits: int
    rotor_inertia_kg_m2: float


def datasheet(cfg: FixtureConfig, joint: str) -> DataSheet:
    """The data-sheet constants of ``joint`` in a configuration (motor and drive ratios)."""
    jt: Joint = cfg.manipulator.joints[joint]
    mech = cfg.manipulator.mechanism
    ratio = {
        "zeta": mech.N_Z * mech.P,
        "theta": mech.N_T1 * mech.N_T2,
        "phi": mech.N_P * mech.r_phi / mech.r_alpha,
    }[joint]
    rotor = {"zeta": mech.I_Z, "theta": mech.I_T, "phi": mech.I_P}[joint]
    m = jt.motor
    return DataSheet(
        m.rated_torque_Nm,
        m.rated_speed_rad_s,
        m.peak_torque_Nm,
        m.max_speed_rad_s,
        ratio,
        m.encoder_bits,
        rotor,
    )


def vented(cfg: FixtureConfig) -> FixtureConfig:
    """The fixture with its air piston vented (0 psi: no load on Phi)."""
    ap = cfg.air_piston
    return cfg.model_copy(
        update={"air_piston": ap.model_copy(update={"torque_Nm": [0.0] * len(ap.torque_Nm)})}
    )


def _sim(
    cfg: FixtureConfig, mode: str, joints: np.ndarray | None, noise_counts: float, seed: int
) -> Simulator:
    sim = simulator_for(cfg, mode=mode, joints=joints, seed=seed)
    sim.noise_counts = float(noise_counts)
    return sim


def _joint_index(joint: str) -> int:
    if joint not in JOINTS:
        raise ValueError(f"joint must be one of {JOINTS}; got {joint!r}")
    return JOINTS.index(joint)


def move_profile(q0: float, q1: float, v_max: float, a_max: float, dt: float) -> np.ndarray:
    """A smooth point-to-point move (position, velocity, acceleration), shape (n, 3).

    Cosine-blended velocity (raised-cosine acceleration) within ``v_max`` and ``a_max``.
    """
    d = q1 - q0
    if d == 0:
        return np.zeros((0, 3)) + q0
    # s(tau) = tau - sin(2 pi tau) / (2 pi): peak velocity 2 d/T, peak acceleration 2 pi d/T^2
    T = max(2 * abs(d) / v_max, math.sqrt(2 * math.pi * abs(d) / a_max), 4 * dt)
    n = int(math.ceil(T / dt))
    tau = np.arange(1, n + 1) / n
    s = tau - np.sin(2 * math.pi * tau) / (2 * math.pi)
    sd = (1 - np.cos(2 * math.pi * tau)) / T
    sdd = 2 * math.pi * np.sin(2 * math.pi * tau) / T**2
    return np.column_stack([q0 + d * s, d * sd, d * sdd])


def cruise_profile(q0: float, q1: float, v: float, a_max: float, dt: float) -> np.ndarray:
    """A trapezoidal move (position, velocity, acceleration), shape (n, 3): accelerate at
    ``a_max``, cruise at ``v``, decelerate; the cruise covers all but ``v^2 / a_max``."""
    d = q1 - q0
    if d == 0 or not (v > 0 and a_max > 0):
        raise ValueError(
            f"cruise_profile needs q1 != q0, v > 0, a_max > 0; got {q0}, {q1}, {v}, {a_max}"
        )
    sgn = math.copysign(1.0, d)
    v = min(v, math.sqrt(abs(d) * a_max))
    ta = v / a_max
    tc = abs(d) / v - ta
    T = 2 * ta + tc
    t = dt * np.arange(1, int(math.ceil(T / dt)) + 1)
    t = np.minimum(t, T)
    acc = np.where(t < ta, a_max, np.where(t < ta + tc, 0.0, -a_max))
    vel = np.where(t < ta, a_max * t, np.where(t < ta + tc, v, v - a_max * (t - ta - tc)))
    pos = np.where(
        t < ta,
        0.5 * a_max * t**2,
        np.where(
            t < ta + tc,
            0.5 * v * ta + v * (t - ta),
            abs(d) - 0.5 * a_max * (T - t) ** 2,
        ),
    )
    return np.column_stack([q0 + sgn * pos, sgn * vel, sgn * acc])


def _ref_for(sim: Simulator, j: int, prof: np.ndarray) -> np.ndarray:
    ref = sim.hold_reference(prof.shape[0])
    ref[:, 0, j, :] = prof
    return ref


# --------------------------------------------------------------------------------------
# 1. Gain: a motor with an inertia disk (separate small simulation)
# --------------------------------------------------------------------------------------
@njit(cache=True)
def disk_test_kernel(
    acc_ref,
    dt,
    inertia,
    inertia_model,
    kp,
    kd,
    peak,
    res,
    tab_t,
    tab_r,
    noise_counts,
    viscous,
    seed,
    out_angle,
    out_cmd,
    out_true_acc,
):
    """One motor with a disk under PD control with acceleration feedforward.

    Parameters
    ----------
    acc_ref : ndarray, shape (n,)
        Desired acceleration per servo tick, rad/s².
    dt : float
        Servo period, s.
    inertia : float
        True rotor + disk inertia, kg·m²; ``inertia_model`` the controller's value.
    kp, kd : float
        PD gains on the motor angle, N·m/rad and N·m·s/rad.
    peak : float
        Amplifier peak torque, N·m.
    res : float
        Encoder resolution, rad per count.
    tab_t, tab_r : ndarray
        Amplifier gain table: delivered/commanded ratio at |commanded torque|.
    noise_counts : float
        Encoder noise, counts rms.
    viscous : float
        Bearing viscous friction, N·m·s/rad.
    seed : int
    out_angle, out_cmd, out_true_acc : ndarray, shape (n,)
        Encoder angle (rad), commanded torque (N·m), true acceleration (rad/s²).
    """
    np.random.seed(seed)  # noqa: NPY002 (numba supports only the legacy API)
    th = 0.0
    om = 0.0
    thr = 0.0
    omr = 0.0
    e_prev = 0.0
    df = 0.0
    nt = tab_t.size
    for k in range(acc_ref.size):
        a = th + noise_counts * res * np.random.standard_normal()  # noqa: NPY002
        enc = math.floor(a / res + 0.5) * res
        e = thr - enc
        de = (e - e_prev) / dt if k > 0 else 0.0
        e_prev = e
        df += dt / (1e-3 + dt) * (de - df)
        u = inertia_model * acc_ref[k] + kp * e + kd * df
        if u > peak:
            u = peak
        elif u < -peak:
            u = -peak
        x = abs(u)
        r = tab_r[nt - 1]
        if x <= tab_t[0]:
            r = tab_r[0]
        else:
            for i in range(1, nt):
                if x <= tab_t[i]:
                    r = tab_r[i - 1] + (tab_r[i] - tab_r[i - 1]) * (x - tab_t[i - 1]) / (
                        tab_t[i] - tab_t[i - 1]
                    )
                    break
        tau = u * r
        # exact for constant torque over the tick with viscous loss
        acc = (tau - viscous * om) / inertia
        th += om * dt + 0.5 * acc * dt * dt
        om += acc * dt
        out_angle[k] = enc
        out_cmd[k] = u
        out_true_acc[k] = acc
        # reference integrates the desired acceleration
        thr += omr * dt + 0.5 * acc_ref[k] * dt * dt
        omr += acc_ref[k] * dt


@dataclass(frozen=True)
class GainRun:
    """The disk test: the gain estimate and the differentiators' rms acceleration errors."""

    result: ident.GainResult
    rms_error_algebraic: float
    rms_error_central: float
    relative_error_algebraic: float
    disk_inertia_kg_m2: float
    t_s: np.ndarray = field(repr=False)
    angle_motor_rad: np.ndarray = field(repr=False)
    torque_command_Nm: np.ndarray = field(repr=False)
    true_acceleration: np.ndarray = field(repr=False)


def _disk_run(
    lv: np.ndarray,
    J: float,
    dt: float,
    segment_s: float,
    ds: DataSheet,
    mot: Any,
    noise_counts: float,
    seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    pieces = []
    for T in lv:
        a = T / J
        if a * segment_s > ds.max_speed_rad_s:
            raise ValueError(f"level {T} N·m would exceed the motor's maximum speed")
        n = int(round(segment_s / dt))
        pieces += [np.zeros(n // 2), np.full(n, a), np.full(2 * n, -a), np.full(n, a)]
    pieces.append(np.zeros(int(round(segment_s / dt))))
    acc_ref = np.concatenate(pieces)
    n = acc_ref.size
    ang = np.zeros(n)
    cmd = np.zeros(n)
    acc_true = np.zeros(n)
    w = 2 * math.pi * 30.0  # servo bandwidth of the test rig, rad/s
    disk_test_kernel(
        acc_ref,
        dt,
        J,
        J,
        J * w * w,
        2 * 0.7 * J * w,
        mot.peak_torque_Nm,
        2 * math.pi / 2**mot.encoder_bits,
        np.asarray(mot.gain_table_torque_Nm, float),
        np.asarray(mot.gain_table_ratio, float),
        float(noise_counts),
        0.0,
        int(seed),
        ang,
        cmd,
        acc_true,
    )
    return acc_ref, ang, cmd, acc_true


#: the twin's gain test: the inertia disk on the motor shaft, kg m^2 (assumed: a steel
#: disk 0.2 m across of 10 kg, I = m r^2 / 2; at 10 N·m a 0.2 s segment reaches 40 rad/s,
#: well within the motor's speed)
GAIN_DISK_INERTIA_KG_M2 = 0.05


def run_gain(
    cfg: FixtureConfig,
    joint: str = "phi",
    levels_Nm: Sequence[float] | None = None,
    disk_inertia_kg_m2: float = GAIN_DISK_INERTIA_KG_M2,
    segment_s: float = 0.2,
    noise_counts: float = 1.0,
    seed: int = 0,
    window_s: float = 0.02,
    progress: Progress = _quiet,
) -> GainRun:
    """Constant-acceleration profiles on a motor with an inertia disk (Sec. III).

    Each level is a profile +a (``segment_s``), -a (2 ``segment_s``), +a (``segment_s``):
    back to rest where it started, peak speed ``a segment_s``.  The acceleration levels
    are chosen so the ideal torques (disk inertia times acceleration) are ``levels_Nm``
    (default: 1 N·m, the gain table's torques, and 95 % of the peak torque).
    """
    ds = datasheet(cfg, joint)
    mot = cfg.manipulator.joints[joint].motor
    J = ds.rotor_inertia_kg_m2 + disk_inertia_kg_m2
    dt = cfg.servo.period_s
    if levels_Nm is None:
        # the table's own torques (within the peak) plus both ends, so the table is read
        # at measured points and not interpolated across its kinks
        top = 0.95 * ds.peak_torque_Nm
        grid = [t for t in mot.gain_table_torque_Nm if 0 < t <= top]
        lv = np.unique(np.round(np.array([1.0, *grid, top]), 6))
    else:
        lv = np.asarray(levels_Nm, float)
    progress(f"gain: {len(lv)} levels on a {J:.4f} kg m^2 rotor + disk")
    acc_ref, ang, cmd, acc_true = _disk_run(lv, J, dt, segment_s, ds, mot, noise_counts, seed)
    n = acc_ref.size
    if levels_Nm is None:
        # second pass: aim the delivered torques so the commands land on the table's
        # torques (command = delivered / ratio), so its kinks are measured, not bridged
        t1 = dt * np.arange(1, n + 1)
        first = ident.estimate_gain(t1, ang, cmd, J, window_s=window_s)
        if first.ok:
            r = np.interp(lv, first.torque_command_Nm, first.ratio)
            lv = lv * r
            acc_ref, ang, cmd, acc_true = _disk_run(
                lv, J, dt, segment_s, ds, mot, noise_counts, seed
            )
            n = acc_ref.size
    t = dt * np.arange(1, n + 1)
    res = ident.estimate_gain(t, ang, cmd, J, grid_Nm=mot.gain_table_torque_Nm, window_s=window_s)
    alg = ident.algebraic_derivative(ang, dt, 2, window_s)
    cen = ident.central_difference(ang, dt, 2)
    # compare where the true acceleration is constant over the window (plateau interiors)
    hw = int(math.ceil(window_s / dt))
    jump = np.flatnonzero(np.diff(acc_ref) != 0)
    mask = np.ones(n, bool)
    for i in jump:
        mask[max(0, i - hw - 50) : i + hw + 50] = False
    mask &= np.isfinite(alg) & np.isfinite(cen) & (np.abs(acc_ref) > 0)
    ea = alg[mask] - acc_true[mask]
    ec = cen[mask] - acc_true[mask]
    rel = float(np.sqrt(np.mean(ea**2)) / np.sqrt(np.mean(acc_true[mask] ** 2)))
    return GainRun(
        res,
        float(np.sqrt(np.mean(ea**2))),
        float(np.sqrt(np.mean(ec**2))),
        rel,
        disk_inertia_kg_m2,
        t,
        ang,
        cmd,
        acc_true,
    )


# --------------------------------------------------------------------------------------
# 2. Compliance: load locked, torque steps
# --------------------------------------------------------------------------------------
def run_compliance(
    cfg: FixtureConfig,
    joint: str = "phi",
    max_torque_Nm: float | None = None,
    n_steps: int = 10,
    step_s: float = 0.3,
    noise_counts: float = 1.0,
    seed: int = 0,
    progress: Progress = _quiet,
) -> IdRun:
    """Lock the load (the magnet plate: theta and phi held), raise the motor torque in
    ``n_steps`` steps from -max to +max and back down, and fit the settled angles.

    The torque is applied open loop (torque mode); ``max_torque_Nm`` defaults to 90 % of
    the peak torque: the friction that holds the shaft short of the spring's rest angle
    (presliding included) biases the slope by about its share of the range (-1.6 % at the
    rated torque, -0.1 % at 27 N·m on the fixture's Phi).  Theta is locked with Phi
    because the Phi reducer case turns with Theta.
    """
    j = _joint_index(joint)
    ds = datasheet(cfg, joint)
    Tm = 0.9 * ds.peak_torque_Nm if max_torque_Nm is None else float(max_torque_Nm)
    sim = _sim(cfg, "torque", None, noise_counts, seed)
    sim.lock(0, [1, 2])
    dt = sim.period_s
    up = np.linspace(-Tm, Tm, 2 * n_steps + 1)
    levels = np.concatenate([up, up[-2::-1]])
    ns = int(round(step_s / dt))
    tq = np.repeat(levels, ns)
    pre = np.full(int(round(0.5 / dt)), levels[0])
    ref = np.zeros((pre.size + tq.size, 1, 3, 3))
    ref[:, 0, j, 0] = np.concatenate([pre, tq])
    progress(f"compliance: {levels.size} torque steps of {step_s} s on {joint}")
    log = sim.run(ref)
    jl = JointLog.from_sim(log, j)
    keep = slice(pre.size, None)
    jl = jl.sliced(keep)
    res = ident.estimate_compliance(jl.t_s, jl.position_motor * ds.gear_ratio, jl.torque_motor_Nm)
    return IdRun("compliance", joint, jl, res)


def compliance_from_log(jl: JointLog, ds: DataSheet) -> ident.ComplianceResult:
    """The compliance estimate of a recorded (or simulated) loading test."""
    return ident.estimate_compliance(jl.t_s, jl.position_motor * ds.gear_ratio, jl.torque_motor_Nm)


# --------------------------------------------------------------------------------------
# 3. Frequency response: small sine on a ramp (Fig. 4)
# --------------------------------------------------------------------------------------
#: the sweep's lowest point, the reference of the -3 dB bandwidth (CONTRACT.md: "from the
#: low-frequency gain"): the loop of eq. (13) already peaks at 1 Hz (+0.39 dB), which
#: put the bandwidth at its -2.6 dB point, 3.4 % low (review 2026-12-21); 0.5 Hz is
#: +0.07 dB, and two of its periods fit one ramp run (0.25 Hz: 0.01 dB, one period)
LOW_FREQUENCY_HZ = 0.5


def default_frequencies() -> np.ndarray:
    """0.5 Hz (the low-frequency gain), then 1-100 Hz, denser between 20 and 80 Hz
    where the cable mode lives."""
    a = np.concatenate([[LOW_FREQUENCY_HZ], np.geomspace(1.0, 20.0, 14)])
    b = np.arange(22.0, 80.0, 2.0)
    c = np.array([85.0, 92.0, 100.0])
    return np.concatenate([a, b, c])


def sine_amplitude(f_hz: float, ramp_speed: float, cap: float) -> float:
    """Half the largest amplitude that keeps the ramp from reversing, at most ``cap``."""
    return min(cap, 0.5 * ramp_speed / (2 * math.pi * f_hz))


def run_frequency_response(
    cfg: FixtureConfig,
    joint: str = "phi",
    freqs_hz: Sequence[float] | None = None,
    ramp_from: float = math.radians(-20),
    ramp_to: float = math.radians(20),
    ramp_speed: float = math.radians(8),
    cap: float = math.radians(0.5),
    noise_counts: float = 1.0,
    seed: int = 0,
    refine: bool = True,
    progress: Progress = _quiet,
) -> IdRun:
    """The paper's sweep: per frequency, a ramp from -20 to 20 deg at 8 deg/s plus a small
    sine, under the computed-torque servo without acceleration feedforward; Y/R at that
    frequency from the measured (motor-encoder) position.  With ``refine`` the resonance
    is searched again at 0.5 Hz steps around the first estimate.
    """
    j = _joint_index(joint)
    f_list = list(default_frequencies() if freqs_hz is None else np.asarray(freqs_hz, float))
    parts: list[JointLog] = []
    H: dict[float, complex] = {}

    def one(f: float) -> None:
        q0 = np.zeros((1, 3))
        q0[0, j] = ramp_from
        sim = _sim(cfg, "ctc", q0, noise_counts, seed + int(f * 1000))
        dt = sim.period_s
        T = (ramp_to - ramp_from) / ramp_speed
        n = int(round(T / dt))
        t = dt * np.arange(1, n + 1)
        A = sine_amplitude(f, ramp_speed, cap)
        w = 2 * math.pi * f
        prof = np.column_stack(
            [
                ramp_from + ramp_speed * t + A * np.sin(w * t),
                ramp_speed + A * w * np.cos(w * t),
                np.zeros(n),
            ]
        )
        log = sim.run(_ref_for(sim, j, prof))
        jl = JointLog.from_sim(log, j)
        parts.append(jl)
        H[f] = frequency_point(jl, f)

    progress(f"frequency response: {len(f_list)} frequencies on {joint}")
    for i, f in enumerate(f_list):
        one(float(f))
        if (i + 1) % 10 == 0:
            progress(f"  {i + 1}/{len(f_list)} ({f:.1f} Hz)")
    b, a = controller_coefficients(cfg, joint)
    res = _fr_estimate(H, b, a, cfg.servo.period_s)
    if refine and math.isfinite(res.resonance_hz):
        extra = [
            f
            for f in np.arange(res.resonance_hz - 3, res.resonance_hz + 3.01, 0.5)
            if f > 0 and all(abs(f - g) > 0.2 for g in H)
        ]
        progress(f"  refining around {res.resonance_hz:.1f} Hz ({len(extra)} more)")
        for f in extra:
            one(float(f))
        res = _fr_estimate(H, b, a, cfg.servo.period_s)
    return IdRun(
        "frequency-response",
        joint,
        JointLog.concat(parts),
        res,
        {"controller_b": b, "controller_a": a},
    )


def frequency_point(jl: JointLog, f_hz: float, skip_s: float = 0.5) -> complex:
    """Y/R of one ramp run at ``f_hz`` over whole periods after ``skip_s``."""
    t = jl.t_s - jl.t_s[0]
    n_per = int((t[-1] - skip_s - 0.1) * f_hz)
    if n_per < 1:
        raise ValueError(f"run too short for {f_hz} Hz")
    t1 = skip_s + n_per / f_hz
    m = (t >= skip_s) & (t < t1)
    return ident.response_point(jl.t_s[m], jl.reference[m], jl.position_motor[m], f_hz)


def controller_coefficients(cfg: FixtureConfig, joint: str) -> tuple[np.ndarray, np.ndarray]:
    """C(z) of the joint as the servo runs it (b, a), highest power of z first, for the
    nominal curve: read from the compiled loop's own coefficient rows."""
    from servo import kernel as K

    sim = simulator_for(cfg)
    row = sim.ctrl[0, _joint_index(joint)]
    b = np.array(row[K.C_B0 : K.C_B3 + 1], float)
    a = np.concatenate([[1.0], row[K.C_A1 : K.C_A3 + 1]])
    return b, a


def _fr_estimate(
    H: dict[float, complex], b: np.ndarray, a: np.ndarray, Ts: float
) -> ident.FrequencyResponse:
    f = np.array(sorted(H))
    resp = np.array([H[x] for x in f])
    nom = ident.nominal_closed_loop(b, a, Ts, f)
    return ident.estimate_frequency_response(f, resp, nom)


def frequency_response_from_log(
    jl: JointLog, b: np.ndarray, a: np.ndarray, Ts: float
) -> ident.FrequencyResponse:
    """Split a recorded sweep into its ramps (the reference jumps back at each start),
    find each run's sine frequency from the reference, and estimate."""
    r = jl.reference
    starts = np.concatenate([[0], np.flatnonzero(np.diff(r) < -0.5 * np.ptp(r)) + 1, [r.size]])
    H: dict[float, complex] = {}
    for s0, s1 in zip(starts[:-1], starts[1:], strict=False):
        seg = jl.sliced(slice(s0, s1))
        f = _dominant_frequency(seg.t_s, seg.reference)
        if math.isfinite(f):
            H[round(f, 3)] = frequency_point(seg, f)
    return _fr_estimate(H, b, a, Ts)


def _dominant_frequency(t: np.ndarray, x: np.ndarray) -> float:
    dt = float(np.median(np.diff(t)))
    tc = t - t.mean()
    resid = x - np.polyval(np.polyfit(tc, x, 3), tc)
    n = 1 << int(math.ceil(math.log2(8 * resid.size)))
    spec = np.abs(np.fft.rfft(resid * np.hanning(resid.size), n))
    fr = np.fft.rfftfreq(n, dt)
    spec[fr < 0.5] = 0
    f0 = float(fr[int(np.argmax(spec))])
    # refine by maximizing the fitted amplitude
    grid = np.linspace(f0 * 0.98, f0 * 1.02, 41)
    amp = np.array([abs(complex(ident.fourier_at(t, x, g))) for g in grid])
    return float(grid[int(np.argmax(amp))])


# --------------------------------------------------------------------------------------
# 4. Stiction: small slow triangles at several positions
# --------------------------------------------------------------------------------------
def default_positions(joint: str) -> np.ndarray:
    """Triangle centres spread over most of the joint's range (rad)."""
    if joint == "phi":
        return np.radians(np.arange(-60.0, 60.0, 10.0))
    return np.radians(np.arange(-82.5, 90.0, 15.0))  # symmetric: odd loads cancel


def triangle(amplitude: float, period_s: float, cycles: int, dt: float) -> np.ndarray:
    """A triangle starting at its centre going up: (position, velocity, 0), shape (n, 3)."""
    n = int(round(cycles * period_s / dt))
    t = dt * np.arange(1, n + 1)
    ph = (t / period_s + 0.25) % 1.0
    x = amplitude * (1 - 4 * np.abs(ph - 0.5))
    v = np.where(ph < 0.5, 4 * amplitude / period_s, -4 * amplitude / period_s)
    return np.column_stack([x, v, np.zeros(n)])


def run_stiction(
    cfg: FixtureConfig,
    joint: str = "phi",
    positions: Sequence[float] | None = None,
    amplitude: float | None = None,
    motor_speed_rad_s: float = 0.05,
    cycles: int = 2,
    vent: bool = True,
    noise_counts: float = 1.0,
    seed: int = 0,
    move_speed: float = math.radians(10.0),
    progress: Progress = _quiet,
) -> IdRun:
    """Small slow triangles under the computed-torque servo at each of ``positions``;
    breakaway torque per direction and position.

    The triangle's period follows from ``motor_speed_rad_s``: slow against the Stribeck
    velocity, so that the sliding friction is the breakaway itself (at 0.26 rad/s Theta's
    reads 6 % high, its Stribeck curve rising toward the higher Coulomb level).
    ``amplitude`` defaults to 0.25 deg (Phi) or 0.1 deg (Theta): a few motor degrees, far
    beyond the presliding range.  ``vent`` releases the air piston: the directional values
    need the load off (a constant load and a directional asymmetry look alike, see
    :func:`servo.identification.estimate_breakaway`).
    """
    j = _joint_index(joint)
    ds = datasheet(cfg, joint)
    c = vented(cfg) if vent else cfg
    pos = default_positions(joint) if positions is None else np.asarray(positions, float)
    lim = cfg.manipulator.joints[joint].limits
    if amplitude is None:
        amplitude = default_stiction_amplitude(joint)
    period_s = stiction_period_s(amplitude, ds, motor_speed_rad_s)
    q0 = np.zeros((1, 3))
    q0[0, j] = pos[0]
    sim = _sim(c, "ctc", q0, noise_counts, seed)
    dt = sim.period_s
    prof = stiction_profile(
        float(pos[0]), pos, amplitude, period_s, cycles,
        min(move_speed, lim.velocity_max), 0.25 * lim.acceleration_max, dt,
    )  # fmt: skip
    progress(f"stiction: {pos.size} positions on {joint} ({prof.shape[0] * dt:.0f} s simulated)")
    log = sim.run(_ref_for(sim, j, prof))
    jl = JointLog.from_sim(log, j)
    res = ident.estimate_breakaway(
        jl.position_motor, jl.torque_motor_Nm, ds.rated_torque_Nm, amplitude, loaded=not vent
    )
    return IdRun("stiction", joint, jl, res, {"amplitude": amplitude, "vented": vent})


def run_stiction_load(
    cfg: FixtureConfig,
    positions: Sequence[float] | None = None,
    noise_counts: float = 1.0,
    seed: int = 0,
    progress: Progress = _quiet,
) -> tuple[IdRun, IdRun, ident.LoadDependence]:
    """Phi breakaway vented and at the fixture's pressure, and its load dependence."""
    v = run_stiction(
        cfg, "phi", positions, vent=True, noise_counts=noise_counts, seed=seed, progress=progress
    )
    p = run_stiction(
        cfg,
        "phi",
        positions,
        vent=False,
        noise_counts=noise_counts,
        seed=seed + 1,
        progress=progress,
    )
    return v, p, ident.estimate_load_dependence([p.result], v.result)


# --------------------------------------------------------------------------------------
# 5. Friction: large sines (Fig. 5)
# --------------------------------------------------------------------------------------
FRICTION_FREQUENCIES_HZ = (0.05, 0.25, 0.4)
#: the friction fit's polynomial load in position on a live joint: the suite's joints
#: carry gravity and the other magnet's torque, which the fixture's vented runs do not
LIVE_LOAD_DEGREE = 6


def default_sine_amplitude(joint: str) -> float:
    """Large sines: 50 deg on Phi (soft limit 62 deg), 90 deg on Theta."""
    return math.radians(50.0 if joint == "phi" else 90.0)


def sine_sweep_profile(
    amplitude: float, freqs_hz: Sequence[float], cycles: float, dt: float
) -> np.ndarray:
    """``-A cos(2 pi f t)`` for ``cycles`` cycles of each frequency in turn: (position,
    velocity, acceleration), shape (n, 3).  It starts and ends each frequency at rest at
    -A when ``cycles`` is a whole number (the friction experiment's large sines)."""
    rows = []
    for f in freqs_hz:
        n = int(round(cycles / f / dt))
        t = dt * np.arange(1, n + 1)
        w = 2 * math.pi * f
        c, s = np.cos(w * t), np.sin(w * t)
        rows.append(np.column_stack([-amplitude * c, amplitude * w * s, amplitude * w * w * c]))
    return np.concatenate(rows) if rows else np.zeros((0, 3))


def stiction_profile(
    start: float,
    positions: Sequence[float] | np.ndarray,
    amplitude: float,
    period_s: float,
    cycles: int,
    move_speed: float,
    move_acceleration: float,
    dt: float,
) -> np.ndarray:
    """From ``start``: for each position, a smooth move there, 0.5 s at rest, then the small
    triangle about it; (position, velocity, acceleration), shape (n, 3)."""
    chunks = []
    cur = float(start)
    tri = triangle(amplitude, period_s, cycles, dt)
    for p in positions:
        mv = move_profile(cur, float(p), move_speed, move_acceleration, dt)
        if mv.shape[0]:
            chunks.append(mv)
        chunks.append(np.tile([float(p), 0.0, 0.0], (int(round(0.5 / dt)), 1)))
        tr = tri.copy()
        tr[:, 0] += float(p)
        chunks.append(tr)
        cur = float(p)
    return np.concatenate(chunks)


def stiction_period_s(amplitude: float, ds: DataSheet, motor_speed_rad_s: float = 0.05) -> float:
    """The triangle's period for a motor speed slow against the Stribeck velocity."""
    return 4 * amplitude * ds.gear_ratio / motor_speed_rad_s


def default_stiction_amplitude(joint: str) -> float:
    """0.25 deg on Phi, 0.1 deg on Theta: a few motor degrees, beyond presliding."""
    return math.radians(0.25 if joint == "phi" else 0.1)


def run_friction(
    cfg: FixtureConfig,
    joint: str = "phi",
    freqs_hz: Sequence[float] = FRICTION_FREQUENCIES_HZ,
    amplitude: float | None = None,
    cycles: float = 2.0,
    vent: bool = True,
    noise_counts: float = 1.0,
    seed: int = 0,
    load_degree: int = -1,
    progress: Progress = _quiet,
) -> IdRun:
    """Large sines ``-A cos(2 pi f t)`` (starting at rest at -A) under the computed-torque
    servo with the planner's acceleration feedforward, one after another; Coulomb and
    viscous friction per direction of motion and of power flow from the motor torque.
    """
    j = _joint_index(joint)
    ds = datasheet(cfg, joint)
    c = vented(cfg) if vent else cfg
    A = default_sine_amplitude(joint) if amplitude is None else float(amplitude)
    q0 = np.zeros((1, 3))
    q0[0, j] = -A
    sim = _sim(c, "ctc", q0, noise_counts, seed)
    dt = sim.period_s
    parts = []
    for f in freqs_hz:
        prof = sine_sweep_profile(A, (f,), cycles, dt)
        progress(f"friction: {f} Hz sine, {A * 180 / math.pi:.0f} deg on {joint}")
        log = sim.run(_ref_for(sim, j, prof))
        parts.append(JointLog.from_sim(log, j))
    jl = JointLog.concat(parts)
    res = friction_from_logs(parts, ds, load_degree=load_degree)
    return IdRun(
        "friction",
        joint,
        jl,
        res,
        {"amplitude": A, "vented": vent, "frequencies_hz": list(freqs_hz)},
    )


#: The load run (``run_load``): Phi swept at constant speed across the range, load on.
LOAD_AMPLITUDE_RAD = math.radians(61.0)  # the 60 deg sine of req. (iv), within +-62 soft
LOAD_SPEED_RAD_S = math.radians(20.0)  # joint; 10.5 rad/s at Phi's motor, above 2 % rated
LOAD_ACCELERATION_RAD_S2 = 2.0


def run_load(
    cfg: FixtureConfig,
    joint: str = "phi",
    friction: ident.FrictionResult | None = None,
    amplitude: float = LOAD_AMPLITUDE_RAD,
    speed: float = LOAD_SPEED_RAD_S,
    cycles: int = 2,
    noise_counts: float = 1.0,
    seed: int = 0,
    progress: Progress = _quiet,
) -> IdRun:
    """The fixture's load on Phi (the air piston at its pressure) as a table over phi.

    Constant-speed sweeps from -A to +A and back (``cycles`` times) with the piston on,
    under the computed-torque servo; the friction comes from ``friction`` (the vented
    large-sine run, :func:`run_friction`, which this runs first if not given), and the
    load is what the motor torque carries beyond inertia and friction
    (:func:`servo.identification.estimate_load`).
    """
    j = _joint_index(joint)
    ds = datasheet(cfg, joint)
    if friction is None:
        friction = run_friction(cfg, joint, noise_counts=noise_counts, seed=seed,
                                progress=progress).result  # fmt: skip
    q0 = np.zeros((1, 3))
    q0[0, j] = -amplitude
    sim = _sim(cfg, "ctc", q0, noise_counts, seed)
    dt = sim.period_s
    a_max = LOAD_ACCELERATION_RAD_S2
    one = np.vstack([cruise_profile(-amplitude, amplitude, speed, a_max, dt),
                     cruise_profile(amplitude, -amplitude, speed, a_max, dt)])  # fmt: skip
    parts = []
    for k in range(cycles):
        progress(f"load: sweep {k + 1} of {cycles}, +-{math.degrees(amplitude):.0f} deg on {joint}")
        parts.append(JointLog.from_sim(sim.run(_ref_for(sim, j, one)), j))
    jl = JointLog.concat(parts)
    res = load_from_logs(parts, ds, friction)
    return IdRun("load", joint, jl, res, {"amplitude": amplitude, "speed": speed})


def load_from_logs(
    parts: Sequence[JointLog], ds: DataSheet, friction: ident.FrictionResult
) -> ident.LoadResult:
    """The load table of one or more sweep logs, given the joint's friction."""
    segs = [(p.t_s, p.position_motor, p.torque_motor_Nm) for p in parts]
    return ident.estimate_load(segs, ds.gear_ratio, friction, ds.rated_torque_Nm,
                               ds.rated_speed_rad_s)  # fmt: skip


def friction_from_logs(
    parts: Sequence[JointLog], ds: DataSheet, load_degree: int = -1
) -> ident.FrictionResult:
    """The friction estimate of one or more large-sine logs."""
    segs = [(p.t_s, p.position_motor, p.torque_motor_Nm) for p in parts]
    return ident.estimate_friction(
        segs, ds.gear_ratio, ds.rated_torque_Nm, ds.rated_speed_rad_s, load_degree=load_degree
    )


def split_runs(jl: JointLog, max_gap_s: float | None = None) -> list[JointLog]:
    """Split a log at gaps in time (separate runs concatenated in one file)."""
    dt = float(np.median(np.diff(jl.t_s)))
    gap = 1.5 * dt if max_gap_s is None else max_gap_s
    cuts = np.flatnonzero(np.abs(np.diff(jl.t_s) - dt) > gap - dt) + 1
    bounds = np.concatenate([[0], cuts, [jl.t_s.size]])
    return [
        jl.sliced(slice(a, b)) for a, b in zip(bounds[:-1], bounds[1:], strict=False) if b - a > 10
    ]


# --------------------------------------------------------------------------------------
# Round trip: the requirement (iv) sine with the controller's beliefs replaced
# --------------------------------------------------------------------------------------
def sine_tracking_error(
    cfg: FixtureConfig,
    joint: str = "phi",
    amplitude: float = math.radians(60),
    f_hz: float = 0.5,
    cycles: float = 3.0,
    controller_from: FixtureConfig | None = None,
    noise_counts: float = 1.0,
    seed: int = 0,
) -> float:
    """Max |reference - load| after the first cycle of ``-A cos(2 pi f t)`` on the twin of
    ``cfg``, with the controller's friction compensation and amplifier inverse taken from
    ``controller_from`` (e.g. an identified configuration) when given.  rad.
    """
    from servo.id_fragment import apply_to_controller

    j = _joint_index(joint)
    q0 = np.zeros((1, 3))
    q0[0, j] = -amplitude
    sim = _sim(cfg, "ctc", q0, noise_counts, seed)
    if controller_from is not None:
        apply_to_controller(sim, controller_from)
    dt = sim.period_s
    n = int(round(cycles / f_hz / dt))
    t = dt * np.arange(1, n + 1)
    w = 2 * math.pi * f_hz
    prof = np.column_stack(
        [
            -amplitude * np.cos(w * t),
            amplitude * w * np.sin(w * t),
            amplitude * w * w * np.cos(w * t),
        ]
    )
    log = sim.run(_ref_for(sim, j, prof))
    e = log.reference[:, 0, j] - log.position_load[:, 0, j]
    return float(np.max(np.abs(e[int(round(1 / f_hz / dt)) :])))


def phi_sliding_is_stable(cfg: FixtureConfig, speed: float = math.radians(20)) -> bool:
    """Whether the twin's Phi computed-torque loop stays quiet while Phi slides.

    A 3 s ramp at ``speed``: the loop is judged unstable if the motor torque's rms
    deviation from its smooth trend over the last 0.5 s exceeds 5 % of rated torque (the
    cable mode growing without damping, see docs/identification.md).
    """
    q0 = np.array([[0.0, 0.0, math.radians(-30)]])
    sim = _sim(vented(cfg), "ctc", q0, 0.0, 0)
    dt = sim.period_s
    n = int(round(3.0 / dt))
    t = dt * np.arange(1, n + 1)
    prof = np.column_stack([-math.radians(30) + speed * t, np.full(n, speed), np.zeros(n)])
    log = sim.run(_ref_for(sim, 2, prof))
    tq = log.torque_motor_Nm[-int(round(0.5 / dt)) :, 0, 2]
    x = np.arange(tq.size)
    resid = tq - np.polyval(np.polyfit(x, tq, 2), x)
    rated = cfg.manipulator.joints.phi.motor.rated_torque_Nm
    return bool(np.sqrt(np.mean(resid**2)) < 0.05 * rated)


# --------------------------------------------------------------------------------------
# The CONTRACT JSON of an estimate (``mns identify --json``, the live machine's result)
# --------------------------------------------------------------------------------------
def json_number(x: Any) -> Any:
    """A finite float, None for NaN or infinity, a list for an array."""
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def friction_json(res: ident.FrictionResult) -> dict[str, Any]:
    """``coulomb_pct``, ``viscous_pct_at_rated_speed`` per direction, and the back-driven
    values (CONTRACT.md, ``identify friction``)."""
    c, v = res.coulomb_pct, res.viscous_pct_at_rated_speed
    n = json_number

    def pair(d: dict[str, float], suffix: str = "") -> dict[str, Any]:
        return {"positive": n(d["positive" + suffix]), "negative": n(d["negative" + suffix])}

    return {
        "coulomb_pct": pair(c),
        "viscous_pct_at_rated_speed": pair(v),
        "backdriven": {
            "coulomb_pct": pair(c, "_backdriven"),
            "viscous_pct_at_rated_speed": pair(v, "_backdriven"),
        },
        "backdrive_factor": n(res.backdrive_factor),
        "inertia_kg_m2": n(res.inertia_kg_m2),
        "residual_rms_Nm": n(res.residual_rms_Nm),
        # false: a load was fitted beside it, whose constant is in the split (their
        # mean is the Coulomb level; a fragment writes it to both directions)
        "directions_split": bool(res.directions_split),
        # Fig. 5's points, at most FIG5_POINTS of them (every k-th): friction against
        # motor speed, and whether the load back-drove the motor there
        "samples": _fig5_samples(res),
    }


#: the most friction samples an answer carries for Fig. 5's plot
FIG5_POINTS = 600


def _fig5_samples(res: ident.FrictionResult) -> dict[str, list]:
    v = np.asarray(res.velocity_motor_rad_s, float)
    f = np.asarray(res.friction_Nm, float)
    g = np.asarray(res.regime, int)
    if v.size == 0 or f.size != v.size or g.size != v.size:
        return {"velocity_motor_rad_s": [], "friction_Nm": [], "backdriven": []}
    k = max(1, -(-v.size // FIG5_POINTS))
    back = [bool(ident.REGIMES[i].endswith("backdriven")) for i in g[::k]]
    return {
        "velocity_motor_rad_s": v[::k].tolist(),
        "friction_Nm": f[::k].tolist(),
        "backdriven": back,
    }


def stiction_json(st: ident.BreakawayResult, ds: DataSheet) -> dict[str, Any]:
    """``breakaway_pct`` per direction and its values by position (``identify stiction``)."""
    return {
        "breakaway_pct": {k: json_number(v) for k, v in st.breakaway_pct.items()},
        # false: the joint carried a load, so both directions are their mean
        "directions_split": bool(st.directions_split),
        "by_position": {
            "position": list(st.position),
            "positive_pct": [100 * x / ds.rated_torque_Nm for x in st.positive_Nm],
            "negative_pct": [100 * x / ds.rated_torque_Nm for x in st.negative_Nm],
            "offset_Nm": list(st.offset_Nm),
        },
    }
