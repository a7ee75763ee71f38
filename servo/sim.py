"""The simulator object: n manipulators, their servos and full plants, around the kernel.

:class:`Simulator` owns every array the compiled loop (:mod:`servo.kernel`) reads and
writes, builds them once from the configuration, and offers a small API: run a block of
servo ticks against a reference, switch controllers, lock coordinates, inject faults,
and read the state.  Validation happens here, at the boundary, never in the loop.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from servo import kernel as K
from servo.config import ControllerConfig, FixtureConfig, Friction, Joint, Manipulator, ServoTiming
from servo.dynamics import (
    D3,
    GAMMA,
    GRAV,
    KC,
    MM,
    NP,
    NT,
    NZP,
    RALPHA,
    RHO,
    motor_angles,
    pack_mechanism,
)
from servo.linear import discretize
from servo.plant import Plant, check_plant

JOINTS = ("zeta", "theta", "phi")
MODES = {"ctc": K.CTC, "pid": K.PID, "torque": K.TORQUE, "brake": K.BRAKE}


def _channel(ch: int) -> property:
    """A SimLog signal: the view of the run's array at log channel ``ch``."""
    return property(lambda self: self._raw[:, :, :, ch], doc=f"servo.kernel log channel {ch}")


class SimLog:
    """Signals logged by :meth:`Simulator.run`, each shape (N, n_manipulators, 3) except t_s.

    ``position_motor`` is the joint position computed from the motor encoders under the
    stiff assumption (what the controller sees); ``position_load`` the true joint
    position (cable stretch included).  Each signal is a view of the run's own array
    (never written again), made when first read: a run whose log nobody reads (the
    benchmark, a block of the live loop) pays nothing for it.
    """

    def __init__(self, t0: float, dt: float, raw: np.ndarray) -> None:
        self._raw = raw
        self._t0 = t0
        self._dt = dt

    @staticmethod
    def from_raw(t0: float, dt: float, raw: np.ndarray) -> SimLog:
        """The log of ``raw`` (n, n_manipulators, 3, NLOG), the first sample at t0 + dt."""
        return SimLog(t0, dt, raw)

    def __len__(self) -> int:
        return int(self._raw.shape[0])

    @property
    def raw(self) -> np.ndarray:
        """The run's own array (n, n_manipulators, 3, servo.kernel.NLOG); read only."""
        return self._raw

    @cached_property
    def t_s(self) -> np.ndarray:
        return self._t0 + self._dt * np.arange(1, self._raw.shape[0] + 1)

    reference = _channel(K.L_REF)
    velocity_reference = _channel(K.L_VEL_REF)
    position_motor = _channel(K.L_POS_MOTOR)
    position_load = _channel(K.L_POS_LOAD)
    velocity_load = _channel(K.L_VEL_LOAD)
    torque_command_Nm = _channel(K.L_TAU_CMD)
    torque_motor_Nm = _channel(K.L_TAU_MOTOR)
    friction_Nm = _channel(K.L_FRICTION)

    @cached_property
    def status(self) -> np.ndarray:
        return self._raw[:, :, :, K.L_STATUS].astype(np.int64)


@dataclass(frozen=True)
class PlantSpec:
    """One manipulator as the simulator needs it."""

    manipulator: Manipulator
    gamma_rad: float
    zeta_enabled: bool
    piston_phi_rad: tuple[float, ...] = ()
    piston_torque_Nm: tuple[float, ...] = ()


def friction_row(f: Friction, joint: Joint) -> np.ndarray:
    """Friction parameters of one joint in kernel units (N·m at the motor shaft)."""
    mot = joint.motor
    rated = mot.rated_torque_Nm
    row = np.zeros(K.NFRIC)
    row[K.F_FC_POS], row[K.F_FC_NEG] = (x / 100 * rated for x in f.coulomb_pct)
    row[K.F_FS_POS], row[K.F_FS_NEG] = (x / 100 * rated for x in f.stiction_pct)
    row[K.F_FV_POS], row[K.F_FV_NEG] = (
        x / 100 * rated / mot.rated_speed_rad_s for x in f.viscous_pct_at_rated_speed
    )
    row[K.F_VS] = f.stribeck_velocity_rad_s
    row[K.F_SIG0] = f.bristle_stiffness_Nm_per_rad
    row[K.F_SIG1] = f.bristle_damping_Nms_per_rad
    row[K.F_BACKDRIVE] = f.backdrive_factor
    row[K.F_RIPPLE] = f.stiction_ripple
    row[K.F_RIPPLE_PERIOD] = f.stiction_ripple_period_rad
    row[K.F_LOADCOEF] = f.load_coefficient
    row[K.F_BRAKE] = mot.brake_torque_Nm
    return row


def motor_row(joint: Joint) -> np.ndarray:
    mot = joint.motor
    row = np.zeros(K.NMOTOR)
    n = len(mot.gain_table_torque_Nm)
    if n > K.NTAB:
        raise ValueError(f"gain table has {n} entries; at most {K.NTAB} are supported")
    row[K.M_PEAK] = mot.peak_torque_Nm
    row[K.M_RES] = 2 * math.pi / 2**mot.encoder_bits
    row[K.M_NTAB] = n
    row[K.M_TAB_T : K.M_TAB_T + n] = mot.gain_table_torque_Nm
    row[K.M_TAB_R : K.M_TAB_R + n] = mot.gain_table_ratio
    row[K.M_CTAB_R : K.M_CTAB_R + n] = mot.gain_table_ratio
    return row


def ctrl_row(cfg: ControllerConfig, joint_name: str, joint: Joint, period: float) -> np.ndarray:
    row = np.zeros(K.NCTRL)
    filt = discretize(getattr(cfg.ctc, joint_name), period)
    row[K.C_B0 : K.C_B3 + 1] = filt.b
    row[K.C_A1 : K.C_A3 + 1] = filt.a[1:]
    pid = getattr(cfg.pid, joint_name)
    row[K.C_KP], row[K.C_KI], row[K.C_KD] = pid.kp, pid.ki, pid.kd
    row[K.C_TAUD] = pid.derivative_filter_s
    row[K.C_ILIM] = pid.integrator_limit_Nm
    fr = friction_row(joint.friction, joint)
    row[K.C_FC_POS], row[K.C_FC_NEG] = fr[K.F_FC_POS], fr[K.F_FC_NEG]
    row[K.C_FV_POS], row[K.C_FV_NEG] = fr[K.F_FV_POS], fr[K.F_FV_NEG]
    row[K.C_FCOMP] = cfg.ctc.friction_compensation
    # a measured load table is the estimate itself: the emulated error does not apply
    measured = cfg.load_estimate is not None and cfg.load_estimate.measured
    row[K.C_TMEST] = 0.0 if measured else cfg.ctc.magnetic_estimate_error
    row[K.C_VEPS] = cfg.ctc.friction_smoothing_velocity_rad_s
    return row


@dataclass
class Simulator:
    """n manipulators with their servos, stepped together at the servo period.

    Parameters
    ----------
    plants : sequence of PlantSpec
    timing : ServoTiming
    controller : ControllerConfig
    mode : str
        Initial controller for every manipulator: ``ctc``, ``pid``, ``torque`` or ``brake``.
    joints : ndarray, shape (n, 3), optional
        Initial joint positions (m, rad, rad); home by default.
    """

    plants: Sequence[PlantSpec]
    timing: ServoTiming
    controller: ControllerConfig
    mode: str = "ctc"
    joints: np.ndarray | None = None
    seed: int = 0
    time_s: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        n = len(self.plants)
        self.n = n
        Ts = self.timing.period_s
        self.period_s = Ts
        self.mech = np.stack(
            [pack_mechanism(s.manipulator.mechanism, s.gamma_rad) for s in self.plants]
        )
        self.fric = np.zeros((n, 3, K.NFRIC))
        self.motor = np.zeros((n, 3, K.NMOTOR))
        self.ctrl = np.zeros((n, 3, K.NCTRL))
        for m, s in enumerate(self.plants):
            for j, name in enumerate(JOINTS):
                jt = s.manipulator.joints[name]
                self.fric[m, j] = friction_row(jt.friction, jt)
                self.motor[m, j] = motor_row(jt)
                # an encoder step larger than three periods at the velocity limit
                ratio = self.motor_ratio(m)[j]
                self.motor[m, j, K.M_JUMP] = 3.0 * jt.limits.velocity_max * ratio * Ts + 1e-4
                self.ctrl[m, j] = ctrl_row(self.controller, name, jt, Ts)
        self.locked = np.zeros((n, 4), dtype=np.int64)
        for m, s in enumerate(self.plants):
            if not s.zeta_enabled:
                self.locked[m, 0] = 1
        # rows 0..n-1: the plants' air-piston tables; rows n..2n-1: the controllers' own
        # (a measured load estimate, else the same table, scaled by 1 - C_TMEST)
        le = self.controller.load_estimate
        est = le if le is not None and le.measured else None
        tables = [(s.piston_phi_rad, s.piston_torque_Nm) for s in self.plants]
        tables += [(tuple(est.phi_rad), tuple(est.torque_Nm)) if est else t for t in tables]
        self.set_piston_tables(tables)
        self.tm0 = np.zeros((n, 3))
        self.q_lin = np.zeros(3 * n)
        self.jac = np.zeros((n, 3, 3 * n))
        self.fault = np.zeros((n, 3, 2))
        self.status = np.zeros((n, 3), dtype=np.int64)
        self.modes = np.full(n, MODES[self.mode], dtype=np.int64)
        self.friction_on = 1
        self.noise_counts = float(self.timing.encoder_noise_counts)
        self.q = np.zeros((n, 4))
        self.qd = np.zeros((n, 4))
        self.z = np.zeros((n, 3))
        self.tau_prev = np.zeros((n, 3))
        self.cstate = np.zeros((n, 3, K.NCSTATE))
        self.enc_hold = np.zeros((n, 3))
        # the exchanges across the Plant boundary (servo.plant), also the fused loop's
        self.enc_io = np.zeros((n, 3))
        self.u_io = np.zeros((n, 3))
        self.brake_io = np.zeros(n, dtype=np.int64)
        #: the plant driven through the boundary; None: the embedded plant, fused
        self.plant: Plant | None = None
        self._spare_log = np.zeros((1, n, 3, K.NLOG))
        self._seeded = False
        j0 = (
            np.zeros((n, 3))
            if self.joints is None
            else np.asarray(self.joints, float).reshape(n, 3)
        )
        self.place(j0)

    # ---- state ---------------------------------------------------------------------------
    def place(self, joints: np.ndarray) -> None:
        """Put the plants at rest at ``joints`` (n, 3), the cable stretched to hold the
        static load (gravity and external torques), controller states cleared."""
        joints = np.asarray(joints, float).reshape(self.n, 3)
        if not np.all(np.isfinite(joints)):
            raise ValueError("joints must be finite")
        self.qd[:] = 0.0
        for m in range(self.n):
            p = self.mech[m]
            self.q[m, :3] = joints[m]
            self.q[m, 3] = joints[m, 1] + p[RHO] * joints[m, 2]
        for m in range(self.n):
            p = self.mech[m]
            ext = self.external_torques(self.q[:, :3].reshape(-1))[m]
            grav_phi = self._gravity_phi(m)
            # spring torque needed at the drum: ks * rho = -(ext_phi + grav_phi)
            ks_needed = (ext[2] + grav_phi) / p[RHO]
            self.q[m, 3] = (
                joints[m, 1] + p[RHO] * joints[m, 2] - ks_needed / (p[KC] * p[RALPHA] ** 2)
            )
        self.z[:] = 0.0
        self.cstate[:] = 0.0
        self.sync_encoders()

    def set_state(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Set the full plant state (n, 4) directly (tests, restarts); the encoders'
        last readings follow, so the jump detector sees no step."""
        self.q[:] = q
        self.qd[:] = qd
        self.sync_encoders()

    def sync_encoders(self) -> None:
        ang = np.empty(3)
        for m in range(self.n):
            motor_angles(self.q[m], self.mech[m], ang)
            self.enc_hold[m] = ang

    def _gravity_phi(self, m: int) -> float:
        """Generalized gravity force on phi (the negative of dU_g/dphi), N·m."""
        p = self.mech[m]
        th, ph = self.q[m, 1], self.q[m, 2]
        return (
            p[MM]
            * p[GRAV]
            * p[D3]
            * (math.sin(ph) * math.sin(p[GAMMA]) + math.sin(th) * math.cos(ph) * math.cos(p[GAMMA]))
        )

    def set_piston_tables(self, tables: Sequence[tuple[Sequence[float], Sequence[float]]]) -> None:
        """The 2 n air-piston tables (phi rad, torque N·m): the plants', then the
        controllers' estimates (empty: none)."""
        kmax = max([2] + [len(p) for p, _ in tables])
        self.piston_phi = np.zeros((len(tables), kmax))
        self.piston_tau = np.zeros((len(tables), kmax))
        self.piston_n = np.zeros(len(tables), dtype=np.int64)
        for m, (ph, tq) in enumerate(tables):
            if len(ph) >= 2:
                self.piston_phi[m, : len(ph)] = ph
                self.piston_tau[m, : len(ph)] = tq
                self.piston_n[m] = len(ph)

    def set_load_estimate(
        self, m: int, phi_rad: Sequence[float], torque_Nm: Sequence[float]
    ) -> None:
        """A measured load table as manipulator ``m``'s controller estimate (its T_m-hat),
        which the emulated ``magnetic_estimate_error`` then no longer scales."""
        tables: list[tuple[Sequence[float], Sequence[float]]] = [
            (self.piston_phi[r, :k].tolist(), self.piston_tau[r, :k].tolist())
            for r, k in enumerate(self.piston_n)
        ]
        tables[self.n + m] = (phi_rad, torque_Nm)
        self.set_piston_tables(tables)
        self.ctrl[m, :, K.C_TMEST] = 0.0

    def external_torques(self, q_all: np.ndarray, estimate: bool = False) -> np.ndarray:
        """Magnetic + piston generalized forces at joints ``q_all`` (3 n,), shape (n, 3):
        the plants' (default), or with ``estimate`` the controllers' piston tables (not
        yet scaled by 1 - C_TMEST)."""
        out = np.zeros((self.n, 3))
        buf = np.empty(3)
        qa = np.ascontiguousarray(q_all, dtype=float)
        for m in range(self.n):
            K._external(
                m,
                self.n + m if estimate else m,
                qa,
                self.tm0,
                self.q_lin,
                self.jac,
                self.n,
                self.piston_phi,
                self.piston_tau,
                self.piston_n,
                buf,
            )
            out[m] = buf
        return out

    @property
    def joint_positions(self) -> np.ndarray:
        """True joint positions (n, 3)."""
        return self.q[:, :3].copy()

    @property
    def joint_velocities(self) -> np.ndarray:
        return self.qd[:, :3].copy()

    def set_mode(self, mode: str, manipulator: int | None = None) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {sorted(MODES)}; got {mode!r}")
        idx = range(self.n) if manipulator is None else [manipulator]
        for m in idx:
            if self.modes[m] != MODES[mode]:
                self.cstate[m] = 0.0
            self.modes[m] = MODES[mode]

    def set_surrogate(self, tm0: np.ndarray, q_lin: np.ndarray, jac: np.ndarray) -> None:
        """Magnetic joint torques T0 + J (q_all - q_lin): shapes (n, 3), (3 n,), (n, 3, 3 n)."""
        self.tm0[:] = tm0
        self.q_lin[:] = q_lin
        self.jac[:] = jac

    def set_fault(self, manipulator: int, joint: int, code: int, value: float = 0.0) -> None:
        self.fault[manipulator, joint, 0] = code
        self.fault[manipulator, joint, 1] = value

    def take_status(self) -> np.ndarray:
        """Drive status bits (servo.kernel.ST_*) accumulated since the last call, (n, 3)."""
        st = self.status.copy()
        self.status[:] = 0
        return st

    def lock(self, manipulator: int, coords: Sequence[int]) -> None:
        """Hold plant coordinates (0 zeta, 1 theta, 2 phi, 3 alpha) fixed, e.g. a locked load."""
        for c in coords:
            self.locked[manipulator, c] = 1
            self.qd[manipulator, c] = 0.0

    def unlock(self, manipulator: int, coords: Sequence[int]) -> None:
        for c in coords:
            if c == 0 and not self.plants[manipulator].zeta_enabled:
                continue
            self.locked[manipulator, c] = 0

    # ---- running -------------------------------------------------------------------------
    def attach(self, plant: Plant | None) -> None:
        """Drive ``plant`` through the Plant boundary (:mod:`servo.plant`) from the next
        :meth:`run` on, the same compiled servo tick by tick; None: the embedded plant,
        fused with the servo in one loop (the default).  A plant of another manipulator
        count or servo period is refused (ValueError)."""
        self.plant = None if plant is None else check_plant(plant, self.n, self.period_s)

    def _take_seed(self) -> int:
        """The encoder noise's seed for the first run (its generator seeded once), -1 after."""
        seed = -1 if self._seeded else int(self.seed)
        self._seeded = True
        return seed

    def _kernel(
        self, n_ticks: int, ref, log, log_every: int, seed: int, stages: int, io=None
    ) -> None:
        """servo.kernel.run on this simulator's arrays; ``io`` (enc, status, u, brake)
        replaces the exchange arrays (a plant's own, behind the boundary)."""
        enc, status, u, brake = io or (self.enc_io, self.status, self.u_io, self.brake_io)
        K.run(
            n_ticks,
            self.period_s,
            int(self.timing.substeps),
            self.modes,
            ref,
            log,
            log_every,
            self.q,
            self.qd,
            self.z,
            self.tau_prev,
            self.cstate,
            self.enc_hold,
            self.mech,
            self.fric,
            self.motor,
            self.ctrl,
            self.locked,
            self.friction_on,
            self.tm0,
            self.q_lin,
            self.jac,
            self.piston_phi,
            self.piston_tau,
            self.piston_n,
            self.fault,
            self.noise_counts,
            seed,
            status,
            stages,
            enc,
            u,
            brake,
        )

    def run(self, ref: np.ndarray, log_every: int = 1) -> SimLog:
        """Advance by ``ref.shape[0]`` servo ticks following ``ref`` (n_ticks, n, 3, 3)."""
        ref = np.ascontiguousarray(ref, dtype=float)
        if ref.ndim != 4 or ref.shape[1:] != (self.n, 3, 3):
            raise ValueError(f"ref must have shape (n_ticks, {self.n}, 3, 3); got {ref.shape}")
        n_ticks = ref.shape[0]
        n_log = n_ticks // log_every if log_every > 0 else 0
        raw = np.zeros((n_log, self.n, 3, K.NLOG))
        t0 = self.time_s
        if self.plant is None:
            self._kernel(n_ticks, ref, raw, log_every, self._take_seed(), K.STAGE_ALL)
        else:
            self._run_through(self.plant, ref, raw, log_every, t0)
        self.time_s = t0 + n_ticks * self.period_s
        return SimLog.from_raw(t0, self.period_s * log_every, raw)

    def _run_through(
        self, plant: Plant, ref: np.ndarray, raw: np.ndarray, log_every: int, t0: float
    ) -> None:
        """The servo's stages alone, one tick per call, between the plant's two exchanges.
        A plant that raises is sent torque off and brakes on (if it still listens), the
        clock stands at the ticks it did, and the exception goes on to the caller."""
        k = 0
        try:
            for k in range(ref.shape[0]):
                i = (k + 1) // log_every - 1 if log_every > 0 and (k + 1) % log_every == 0 else -1
                row = raw[i] if 0 <= i < raw.shape[0] else None
                plant.sense(self.enc_io, self.status, row)
                log = self._spare_log if row is None else row[None]
                self._kernel(1, ref[k : k + 1], log, 0 if row is None else 1, -1, K.STAGE_SERVO)
                plant.actuate(self.u_io, self.brake_io, row)
            plant.joint_state(self.q, self.qd)
        except BaseException:
            self.time_s = t0 + k * self.period_s
            self.modes[:] = K.BRAKE
            self.brake_io[:] = 1
            self.u_io[:] = 0.0
            try:
                plant.actuate(self.u_io, self.brake_io, None)
            except Exception:  # noqa: BLE001, S110 - the first exception is the one to report
                pass
            raise

    def hold_reference(self, n_ticks: int) -> np.ndarray:
        """A reference that holds the current joint positions for ``n_ticks``."""
        ref = np.zeros((n_ticks, self.n, 3, 3))
        ref[:, :, :, 0] = self.q[:, :3]
        return ref

    # ---- helpers for tests and identification --------------------------------------------
    def motor_ratio(self, m: int) -> np.ndarray:
        """Motor rad per joint unit under the stiff assumption: (N_Z P, N_T1 N_T2, N_P rho)."""
        p = self.mech[m]
        return np.array([p[NZP], p[NT], p[NP] * p[RHO]])


def plants_for(cfg) -> list[PlantSpec]:
    """PlantSpecs of a fixture (one manipulator with the air piston) or a suite (two)."""
    if isinstance(cfg, FixtureConfig):
        return [
            PlantSpec(
                cfg.manipulator,
                cfg.base.gamma_rad,
                zeta_enabled=False,
                piston_phi_rad=tuple(cfg.air_piston.phi_rad),
                piston_torque_Nm=tuple(cfg.air_piston.torque_Nm),
            )
        ]
    return [
        PlantSpec(cfg.manipulator, cfg.side(name).base.gamma_rad, zeta_enabled=True)
        for name in cfg.manipulator_names
    ]


def simulator_for(
    cfg,
    mode: str = "ctc",
    joints: np.ndarray | None = None,
    seed: int = 0,
    timing: ServoTiming | None = None,
) -> Simulator:
    """A :class:`Simulator` for a fixture or suite configuration."""
    return Simulator(
        plants_for(cfg), timing or cfg.servo, cfg.controller, mode=mode, joints=joints, seed=seed
    )
