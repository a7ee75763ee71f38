"""The live twin: both manipulators, their servos, the planner and the magnetics.

:class:`LiveTwin` is what the console's worker process drives.  Time advances only in
:meth:`LiveTwin.advance`, in blocks of servo ticks aligned to the planner period; at each
planner tick it refreshes the magnetic surrogate the compiled loop reads, samples the
active motion (a PVT path, a jog, a controlled stop or a hold) into the servo references,
runs :mod:`servo.kernel`, checks the machine-level safety conditions (following error,
hard limits, non-finite values) and records the full-rate signals.

Joints are arrays of shape (2, 3): rows ``left``, ``right``; columns zeta (m), theta,
phi (rad).  The six joints flattened are indexed ``3 * manipulator + joint``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numba import njit

from servo import kernel as K
from servo.config import ZetaPhiBound
from servo.id_experiments import LIVE_LOAD_DEGREE
from servo.plant import EMBEDDED, EmbeddedPlant, plant_for
from servo.pvt import ZetaPhiConstraint, hermite_kernel
from servo.sim import Simulator, simulator_for
from twin.config import MANIPULATORS, SuiteConfig
from twin.kinematics import JOINTS, as_joints, geometry, joints_dict, pose_kernel
from twin.magnetics import (
    SURROGATE_STEPS,
    _surrogate_kernel,
    field_at,
    field_points_kernel,
    gauss_legendre,
    joint_torques_kernel,
    magnet_arrays,
)

MODES = ("stopped", "ready", "moving", "stopping", "fault")


class Unreachable(ValueError):
    """A field target the suite cannot produce; ``nearest`` is the nearest feasible
    direction (unit vector) or None."""

    def __init__(
        self, reason: str, nearest: list[float] | None = None, magnitude_T: float | None = None
    ) -> None:
        super().__init__(reason)
        self.reason = reason
        self.nearest = nearest
        self.magnitude_T = magnitude_T  # a weaker field that reaches the direction, T


class SeamUnreachable(Unreachable):
    """The target may be reachable, but not from this motion: the stop that would join
    the new path leaves the soft limits or the zeta-phi bound, or brings a magnet nearer
    the envelope or the other magnet than a path may (stop, then choose it)."""


class StalePlan(ValueError):
    """A plan made for another reference state than the machine's now (it came late for
    its start tick, or the motion changed): plan again from where the reference is."""

    stale = True


class MagneticCoupling:
    """The magnetic interaction as the compiled loop reads it: a first-order surrogate
    ``T0 + J (q_all - q_lin)`` of the joint torques, and the field at the target.

    Refreshed at the planner period, at two depths: the value ``T0`` (one evaluation of
    the magnet-magnet model) when any joint has left the neighbourhood ``T0_RADIUS`` of
    ``q_lin``, and the Jacobian ``J`` too (7 evaluations, forward differences) when any
    joint has left ``J_RADIUS`` of the Jacobian's point or it is older than
    ``MAX_AGE_S``.  The surrogate's error is second order in the distance from the
    Jacobian's point and first order in the Jacobian's own change; with these radii it
    stays below 1 % of the motors' rated torque (docs/magnetics.md).  The model is the
    surface-charge quadrature of :mod:`twin.magnetics` at ``N_QUAD`` Gauss points per
    face side (relative error 1e-4 against 8 points over random poses).
    """

    #: value refresh radius per joint (m, rad, rad), both manipulators
    T0_RADIUS = np.array([0.002, 0.01, 0.01] * 2)
    #: Jacobian refresh radius
    J_RADIUS = np.array([0.01, 0.05, 0.05] * 2)
    #: and the Jacobian at least this often, s
    MAX_AGE_S = 1.0
    N_QUAD = 3

    def __init__(self, cfg: SuiteConfig, sim: Simulator) -> None:
        self.cfg = cfg
        self.sim = sim
        self.point = np.asarray(cfg.target.point_m, dtype=float).reshape(1, 3)
        g = geometry(cfg)
        ma = magnet_arrays(cfg)
        gx, gw = gauss_legendre(self.N_QUAD)
        self._args = (g.base_pos, g.base_rot, g.d3, g.L1, ma.dim, ma.pol, gx, gw)
        self._radii = (self.T0_RADIUS.copy(), self.J_RADIUS.copy(), float(self.MAX_AGE_S))
        self._P = np.empty((2, 3))
        self._R = np.empty((2, 3, 3))
        self._B = np.empty((1, 3))
        self._q = np.empty((2, 3))
        #: whether a Jacobian and a value were ever taken, and the Jacobian's time, s
        self._state = np.array([0.0, 0.0, -math.inf])
        self._q_jac = np.zeros(6)

    @property
    def q_jac(self) -> np.ndarray | None:
        """The joints (6,) of the Jacobian's point; None before the first refresh."""
        return self._q_jac.copy() if self._state[0] else None

    @property
    def q_lin(self) -> np.ndarray | None:
        """The joints (6,) of the value's point; None before the first refresh."""
        return self.sim.q_lin.copy() if self._state[1] else None

    @property
    def time_s(self) -> float:
        """Simulated time the Jacobian was taken at, s (-inf before the first)."""
        return float(self._state[2])

    @property
    def field_T(self) -> np.ndarray:
        """The field at the target at the last refresh, T (3,)."""
        return self._B[0].copy()

    def warm_up(self) -> None:
        """Load both refresh depths' compiled code (numba loads from its cache under a
        process-wide lock: the loop must not meet that lock mid-run)."""
        q = self.sim.joint_positions
        T0, J = np.empty((2, 3)), np.zeros((2, 3, 6))
        _surrogate_kernel(q, *self._args, SURROGATE_STEPS, T0, J)
        joint_torques_kernel(q, *self._args, T0)
        self._kernel(force=False, state=self._state.copy(), q_jac=self._q_jac.copy(), dry=True)

    def refresh(self, force: bool = False) -> int:
        """Refresh what is stale; returns 2 (value and Jacobian), 1 (value) or 0.  One
        compiled call (the decision, the refresh into the simulator's surrogate arrays,
        and the field at the target), so the planner tick costs no Python beyond it."""
        return self._kernel(force, self._state, self._q_jac)

    def _kernel(self, force: bool, state: np.ndarray, q_jac: np.ndarray, dry: bool = False):
        sim = self.sim
        tm0, q_lin, jac = (
            (sim.tm0.copy(), sim.q_lin.copy(), sim.jac.copy())
            if dry
            else (sim.tm0, sim.q_lin, sim.jac)
        )
        return int(
            coupling_refresh_kernel(
                sim.q, bool(force), float(sim.time_s), state, q_jac, *self._radii,
                *self._args, SURROGATE_STEPS, tm0, q_lin, jac,
                self._q, self._P, self._R, self.point, self._B,
            )
        )  # fmt: skip


@njit(cache=True, nogil=True)
def coupling_refresh_kernel(  # pragma: no cover - compiled
    q4, force, now, state, q_jac, t0_radius, j_radius, max_age,
    base_pos, base_rot, d3, L1, dim, pol, gx, gw, steps,
    tm0, q_lin, jac, q, P, R, point, B,
):  # fmt: skip
    """:meth:`MagneticCoupling.refresh` compiled: from the plant's joints ``q4`` (2, 4),
    refresh the surrogate ``tm0``, ``q_lin``, ``jac`` (the simulator's own arrays) as far
    as it is stale, and the field at ``point`` into ``B``.  ``state``: [a Jacobian taken,
    a value taken, the Jacobian's time]; ``q_jac`` (6,) its point; ``q`` (2, 3), ``P``,
    ``R`` scratch.  Non-finite joints refresh nothing (returns 0)."""
    for k in range(2):
        for j in range(3):
            if not math.isfinite(q4[k, j]):
                return 0
            q[k, j] = q4[k, j]
    need_jac = force or state[0] == 0.0 or now - state[2] >= max_age
    if not need_jac:
        for c in range(6):
            if abs(q[c // 3, c % 3] - q_jac[c]) > j_radius[c]:
                need_jac = True
                break
    done = 0
    if need_jac:
        _surrogate_kernel(q, base_pos, base_rot, d3, L1, dim, pol, gx, gw, steps, tm0, jac)
        for c in range(6):
            q_jac[c] = q[c // 3, c % 3]
        state[0] = 1.0
        state[2] = now
        done = 2
    else:
        need_lin = state[1] == 0.0
        if not need_lin:
            for c in range(6):
                if abs(q[c // 3, c % 3] - q_lin[c]) > t0_radius[c]:
                    need_lin = True
                    break
        if need_lin:
            joint_torques_kernel(q, base_pos, base_rot, d3, L1, dim, pol, gx, gw, tm0)
            done = 1
    if done:
        for c in range(6):
            q_lin[c] = q[c // 3, c % 3]
        state[1] = 1.0
    for k in range(2):
        pose_kernel(q[k], base_pos[k], base_rot[k], d3, L1, P[k], R[k])
    field_points_kernel(P, R, dim, pol, point, B)
    return done


# --- where a plan joins the reference ------------------------------------------------------
@dataclass(frozen=True)
class PlanningStart:
    """Where a plan joins the reference: at simulated time ``time_s`` (a servo tick), with
    the reference at position ``r`` (6,) and velocity ``v`` (6,), as the current motion
    brings it there if nothing else changes it (:meth:`LiveTwin.planning_start`)."""

    time_s: float
    r: np.ndarray
    v: np.ndarray


def zeta_phi_excess(bound: ZetaPhiBound, r: np.ndarray) -> np.ndarray:
    """zeta - zeta_max(phi) of both manipulators for each row of six joints ``r``
    (N, 6): (N, 2), positive past the bound."""
    zc = ZetaPhiConstraint(bound, 0, 2)
    return np.stack([r[:, 3 * m] - zc.zeta_max(r[:, 3 * m + 2]) for m in (0, 1)], axis=1)


# --- motions: reference generators over the six joints -------------------------------------
@dataclass
class Hold:
    """Hold positions ``r`` (6,)."""

    r: np.ndarray

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = t.size
        return np.tile(self.r, (n, 1)), np.zeros((n, 6)), np.zeros((n, 6))

    def finished(self, t: float) -> bool:
        return True


@dataclass
class PVTPath:
    """Cubic Hermite interpolation through PVT points (Sec. IV).

    ``times`` (K >= 2,) simulated times from ``t0`` (s; absolute with the default 0),
    ``pos`` and ``vel`` (K, 6); sampled at ascending times
    (:func:`servo.pvt.hermite_kernel`, compiled: the loop samples it every block).  A
    plan's times are kept from its own start: a segment as short as a microsecond (a
    seam stop's joints coming to rest nearly together) then keeps its length exactly,
    which absolute times hours into a session would not (an ulp of 1e-12 s in 1e-6 s
    bends a cubic by several rad/s^2).
    """

    times: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    t0: float = 0.0

    def __post_init__(self) -> None:
        self.times = np.ascontiguousarray(self.times, dtype=float)
        self.pos = np.ascontiguousarray(self.pos, dtype=float)
        self.vel = np.ascontiguousarray(self.vel, dtype=float)
        if self.times.size < 2 or self.pos.shape != (self.times.size, 6):
            raise ValueError("a PVT path needs K >= 2 times and (K, 6) positions")

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tk = self.times
        tau = np.asarray(t, dtype=float) - self.t0
        tt = np.clip(tau, tk[0], tk[-1])
        n = tt.size
        r, rd, rdd = np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6))
        hermite_kernel(tk, self.pos, self.vel, tt, r, rd, rdd)
        after = tau >= tk[-1]
        rd[after] = 0.0
        rdd[after] = 0.0
        return r, rd, rdd

    def fill(self, time_s: float, period_s: float, out: np.ndarray) -> None:
        """The servo block after ``time_s``: :meth:`sample` at ``time_s + k period_s``,
        k = 1 .. n, written into the simulator's reference ``out`` (n, 2, 3, 3) in one
        compiled call (sampling and rearranging it in numpy cost the loop 35 us a block)."""
        if out.shape[1:] != (2, 3, 3) or not out.flags.c_contiguous:
            raise ValueError(f"a block reference is (n, 2, 3, 3), C-contiguous; got {out.shape}")
        pvt_block_kernel(self.times, self.pos, self.vel, self.t0, time_s, period_s, out)

    def finished(self, t: float) -> bool:
        return t - self.t0 >= self.times[-1]


@njit(cache=True, nogil=True)
def pvt_block_kernel(T, Q, V, t0, time_s, period, out):  # pragma: no cover - compiled
    """:meth:`PVTPath.sample` at ``time_s + k period``, k = 1 .. n (the path's times from
    ``t0``, the same arithmetic), into the reference ``out`` (n, 2, 3, 3): clipped to the
    path's span, at rest after its end."""
    n = out.shape[0]
    ref = out.reshape(n, 6, 3)
    tau = np.empty(n)
    tt = np.empty(n)
    for k in range(n):
        tau[k] = (time_s + period * (k + 1)) - t0
        tt[k] = min(max(tau[k], T[0]), T[-1])
    hermite_kernel(T, Q, V, tt, ref[:, :, 0], ref[:, :, 1], ref[:, :, 2])
    for k in range(n):
        if tau[k] >= T[-1]:
            for j in range(6):
                ref[k, j, 1] = 0.0
                ref[k, j, 2] = 0.0


#: the recording's columns per joint (CONTRACT.md) and their servo.kernel log channels
RECORDED_CHANNELS = (
    ("reference", K.L_REF),
    ("position_motor", K.L_POS_MOTOR),
    ("position_load", K.L_POS_LOAD),
    ("torque_command_Nm", K.L_TAU_CMD),
    ("torque_motor_Nm", K.L_TAU_MOTOR),
)


@njit(cache=True, nogil=True)
def block_summary_kernel(raw, q, out):  # pragma: no cover - compiled
    """What the supervision reads of a block's log ``raw`` (n, 2, 3, NLOG), per joint
    into ``out`` (4, 6): the largest |reference - position_motor|, the least and the
    greatest position_motor, and the last tick's following error.  Returns whether the
    positions, the commanded torques and the plant state ``q`` are all finite."""
    n = raw.shape[0]
    finite = True
    for c in range(6):
        if n == 0:  # nothing logged: no error, an empty range (no limit passed)
            out[0, c], out[1, c], out[2, c], out[3, c] = 0.0, math.inf, -math.inf, 0.0
            continue
        m, j = c // 3, c % 3
        worst = 0.0
        lo = math.inf
        hi = -math.inf
        for k in range(n):
            pos = raw[k, m, j, K.L_POS_MOTOR]
            if not (math.isfinite(pos) and math.isfinite(raw[k, m, j, K.L_TAU_CMD])):
                finite = False
            e = abs(raw[k, m, j, K.L_REF] - pos)
            worst = max(worst, e)
            lo = min(lo, pos)
            hi = max(hi, pos)
        out[0, c] = worst
        out[1, c] = lo
        out[2, c] = hi
        out[3, c] = raw[n - 1, m, j, K.L_REF] - raw[n - 1, m, j, K.L_POS_MOTOR]
    for m in range(q.shape[0]):
        for i in range(q.shape[1]):
            if not math.isfinite(q[m, i]):
                finite = False
    return finite


@dataclass
class Stop:
    """Controlled stop (IEC 60204-1 category 2) from reference state (r0, v0): every joint
    decelerates at a constant rate to standstill, none beyond its acceleration limit.

    By default the joints are synchronized along the current path tangent (all reach
    standstill together at ``t0 + duration``).  :meth:`plan` given the soft limits keeps
    them: a joint whose synchronized stop would pass its limit (a path turning near a
    limit while another joint's deceleration sets the stop's length: 8.7 mrad past Phi's
    in an hour's soak) decelerates harder, within its acceleration limit, and stops short
    of it.  Given the zeta-phi bound it keeps that too: where the tangent would leave the
    bound (it did, by up to 49 um, as a path along the bound curves away from its
    tangent), that manipulator's zeta and phi decelerate harder, within their limits, so
    they stop sooner and short of it.  If no tried pair of rates keeps it, the stop
    without that change stands.  No joint stops later than in the synchronized stop.
    """

    t0: float
    r0: np.ndarray
    v0: np.ndarray
    duration: float
    #: per joint |deceleration| (6,); None: synchronized, |v0| / duration
    decel: np.ndarray | None = None

    #: (zeta, phi) deceleration as multiples of the synchronized rate, tried in order: the
    #: smallest change first (the larger factor, then the sum)
    BOUND_TRIES = sorted(
        ((fz, fp) for fz in (1.0, 1.25, 1.5, 2.0, 3.0, 5.0, 10.0)
         for fp in (1.0, 1.25, 1.5, 2.0, 3.0, 5.0, 10.0)),
        key=lambda f: (max(f), f[0] + f[1]),
    )[1:]  # fmt: skip

    @staticmethod
    def plan(
        t0: float,
        r0: np.ndarray,
        v0: np.ndarray,
        a_max: np.ndarray,
        bound: ZetaPhiBound | None = None,
        limits: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> Stop:
        T = float(np.max(np.abs(v0) / a_max))
        st = Stop(t0, r0.copy(), v0.copy(), T)
        if (bound is None and limits is None) or T <= 0.0:
            return st
        base = np.abs(v0) / T
        decel = base.copy()
        if limits is not None:
            # the room ahead of each joint's motion to its soft limit; a joint already
            # past it (a reset held a pose there) stops at once within its limit
            lo, hi = limits
            room = np.where(v0 > 0.0, hi - r0, r0 - lo)
            need = np.divide(v0 * v0, 2.0 * room, out=np.full(6, np.inf), where=room > 0.0)
            decel = np.where(v0 != 0.0, np.minimum(np.maximum(decel, need), a_max), decel)
        if bound is not None:
            for m in (0, 1):
                iz, ip = 3 * m, 3 * m + 2
                # what the start already exceeds (a reset held a pose past it) is the floor
                floor = max(0.0, float(r0[iz] - bound.zeta_max(float(r0[ip]))))
                if st._bound_excess(bound, m, decel) <= floor + 1e-12:
                    continue
                for fz, fp in Stop.BOUND_TRIES:
                    d = decel.copy()
                    d[iz] = min(max(decel[iz], base[iz] * fz), a_max[iz])
                    d[ip] = min(max(decel[ip], base[ip] * fp), a_max[ip])
                    if st._bound_excess(bound, m, d) <= floor + 1e-12:
                        decel = d
                        break
        if np.array_equal(decel, base):
            return st
        t_stop = np.divide(np.abs(v0), decel, out=np.zeros(6), where=decel > 0)
        return Stop(t0, r0.copy(), v0.copy(), float(np.max(t_stop)), decel)

    def _rates(self) -> tuple[np.ndarray, np.ndarray]:
        """Per joint |deceleration| and time to standstill."""
        a = np.abs(self.v0) / self.duration if self.decel is None else self.decel
        t_stop = np.divide(np.abs(self.v0), a, out=np.zeros(6), where=a > 0)
        return a, t_stop

    def _bound_excess(self, bound: ZetaPhiBound, m: int, decel: np.ndarray) -> float:
        """The largest zeta - zeta_max(phi) of manipulator ``m`` over the stop with
        decelerations ``decel``."""
        tau = np.linspace(0.0, self.duration, 129)
        r, _, _ = Stop(0.0, self.r0, self.v0, self.duration, decel).sample(tau)
        return float(np.max(zeta_phi_excess(bound, r)[:, m]))

    @property
    def rest(self) -> np.ndarray:
        """Where the joints come to rest (6,)."""
        _, t_stop = self._rates()
        return self.r0 + 0.5 * self.v0 * t_stop

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.duration <= 0:
            n = t.size
            return np.tile(self.r0, (n, 1)), np.zeros((n, 6)), np.zeros((n, 6))
        a, t_stop = self._rates()
        tau = np.maximum(t - self.t0, 0.0)[:, None]
        tj = np.minimum(tau, t_stop)
        acc = -np.sign(self.v0) * a
        r = self.r0 + self.v0 * tj + 0.5 * acc * tj**2
        rd = self.v0 + acc * tj
        rdd = np.where(tau < t_stop, acc, 0.0)
        return r, rd, rdd

    def finished(self, t: float) -> bool:
        return t >= self.t0 + self.duration

    def breakpoints(self) -> np.ndarray:
        """Times from ``t0`` at which the motion's pieces meet: 0, each joint's time to
        standstill (where the stop is not synchronized), and ``duration`` (ascending,
        distinct by more than 1 us)."""
        _, t_stop = self._rates()
        ts = np.unique(np.concatenate([[0.0, self.duration], t_stop[t_stop > 0.0]]))
        keep = np.concatenate([[True], np.diff(ts) > 1e-6])
        ts = ts[keep]
        ts[-1] = self.duration
        return ts


@dataclass
class PathStop(Stop):
    """Controlled stop on the planned path itself (IEC 60204-1 category 2, literally):
    the path's own time ``sigma`` slows to standstill, so the reference stays on the
    path's geometry and inside every bound the path keeps (the zeta-phi bound where a
    path rides it: there the tangent stop curves off it, 4.5 mm in the test's state,
    zeta on the bound at 0.09 m/s while phi turns at 2.6 rad/s and the bound curves
    down faster than any braking zeta follows).

    Reference ``P(sigma)``, ``P'(sigma) sigma'``, ``P''(sigma) sigma'^2 + P'(sigma)
    sigma''``.  ``sigma''`` is tabulated per ``STEP_S`` (``sig``, ``sd``, ``sdd`` at
    ``knots`` from ``t0``): the fastest deceleration of the path time that keeps every
    joint within ``SAFETY`` of its acceleration limit (the time-optimal braking along a
    path), which brings the stop to ``|v| / a_max`` where the path allows it; else a
    constant ``sigma''`` (the largest of :data:`RATES` within the limits)."""

    path: PVTPath | None = None
    knots: np.ndarray = field(default_factory=lambda: np.zeros(1))
    sig: np.ndarray = field(default_factory=lambda: np.zeros(1))
    sd: np.ndarray = field(default_factory=lambda: np.zeros(1))
    sdd: np.ndarray = field(default_factory=lambda: np.zeros(1))

    STEP_S = 1e-3
    SAFETY = 0.97
    #: constant decelerations of the path time tried when the time-optimal one does not
    #: keep the limits, as multiples of 1 / the tangent stop's time
    RATES = (1.0, 0.85, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)

    @staticmethod
    def along(
        stop: Stop, path: PVTPath, a_max: np.ndarray, bound: ZetaPhiBound | None
    ) -> PathStop | None:
        """The shortest path stop from ``stop``'s start that keeps ``a_max`` and keeps
        ``bound`` as well as the path does; None if none found does."""
        if stop.duration <= 0.0:
            return None
        sigma0 = stop.t0 - path.t0
        cands = [PathStop._optimal(stop, path, sigma0, a_max)]
        cands += [PathStop._constant(stop, path, sigma0, f / stop.duration) for f in PathStop.RATES]
        for cand in cands:
            if cand is not None and cand._keeps(a_max, bound):
                return cand
        return None

    @staticmethod
    def _make(stop: Stop, path: PVTPath, knots, sig, sd, sdd) -> PathStop:
        k, si, sv, sa = (np.asarray(x, dtype=float) for x in (knots, sig, sd, sdd))
        return PathStop(stop.t0, stop.r0, stop.v0, float(k[-1]), None, path, k, si, sv, sa)

    @staticmethod
    def _constant(stop: Stop, path: PVTPath, sigma0: float, c: float) -> PathStop:
        T = 1.0 / c
        return PathStop._make(stop, path, [0.0, T], [sigma0, sigma0 + 0.5 * T], [1.0, 0.0], [-c])

    @staticmethod
    def _optimal(stop: Stop, path: PVTPath, sigma0: float, a_max: np.ndarray) -> PathStop | None:
        a = PathStop.SAFETY * a_max
        end = float(path.times[-1])
        # P' and P'' on a grid of path time: sigma advances at most as fast as time
        span = min(end, sigma0 + 4.0 * stop.duration) - sigma0
        if span <= 0.0:
            return None
        grid = sigma0 + np.linspace(0.0, span, 4097)
        _, g1, g2 = path.sample(path.t0 + grid)
        n_max = int(10.0 / PathStop.STEP_S) + 2
        out = np.empty((4, n_max))
        n = path_brake_kernel(g1, g2, sigma0, span / (grid.size - 1), end, a, PathStop.STEP_S, out)
        if n < 2:
            return None
        return PathStop._make(stop, path, out[0, :n], out[1, :n], out[2, :n], out[3, : n - 1])

    def _keeps(self, a_max: np.ndarray, bound: ZetaPhiBound | None) -> bool:
        assert self.path is not None
        tau = self.t0 + np.linspace(0.0, self.duration, 1025)
        r, rd, rdd = self.sample(tau)
        if np.any(np.abs(rdd) > a_max) or np.any(np.abs(rd[-1]) > 1e-9):
            return False
        if bound is None:
            return True
        rp, _, _ = self.path.sample(
            self.path.t0 + np.linspace(float(self.sig[0]), float(self.sig[-1]), 1025)
        )
        own = np.maximum(zeta_phi_excess(bound, rp).max(axis=0), 0.0)
        return bool(np.all(zeta_phi_excess(bound, r).max(axis=0) <= own + 1e-9))

    def _sigma(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tau = np.clip(np.asarray(t, dtype=float) - self.t0, 0.0, self.duration)
        k = np.clip(np.searchsorted(self.knots, tau, side="right") - 1, 0, self.sdd.size - 1)
        dt = tau - self.knots[k]
        a = np.where(np.asarray(t, dtype=float) - self.t0 < self.duration, self.sdd[k], 0.0)
        sd = np.maximum(self.sd[k] + self.sdd[k] * dt, 0.0)
        sig = self.sig[k] + self.sd[k] * dt + 0.5 * self.sdd[k] * dt * dt
        return sig, sd, a

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        assert self.path is not None
        sig, sd, sdd = self._sigma(t)
        p, pd, pdd = self.path.sample(self.path.t0 + sig)
        return p, pd * sd[:, None], pdd * (sd * sd)[:, None] + pd * sdd[:, None]

    @property
    def rest(self) -> np.ndarray:
        r, _, _ = self.sample(np.array([self.t0 + self.duration]))
        return r[0]

    def breakpoints(self) -> np.ndarray:
        return np.array([0.0, self.duration])


@njit(cache=True, nogil=True)
def path_brake_kernel(g1, g2, sigma0, step, end, a, h, out):  # pragma: no cover - compiled
    """The fastest braking of the path time ``sigma`` from 1 to 0 with every joint's
    acceleration ``P'' sigma'^2 + P' sigma''`` within ``a`` (6,): ``P'``, ``P''`` given on
    a uniform grid (``g1``, ``g2`` (G, 6), spacing ``step`` from ``sigma0``), steps of
    ``h`` s.  Writes times, sigma, sigma' (rows 0-2) and each step's sigma'' (row 3) to
    ``out``; returns the number of knots, or 0 where it cannot brake (sigma'' would not
    be negative, or it needs more path than the grid holds)."""
    sig, sd, t = sigma0, 1.0, 0.0
    out[0, 0], out[1, 0], out[2, 0] = t, sig, sd
    n = 1
    G = g1.shape[0]
    while n < out.shape[1]:
        x = (sig - sigma0) / step
        i = int(x)
        if i >= G - 1:
            return n if sig >= end else 0
        w = x - i
        sdd = -math.inf
        moving = False
        for j in range(6):
            p1 = g1[i, j] + w * (g1[i + 1, j] - g1[i, j])
            p2 = g2[i, j] + w * (g2[i + 1, j] - g2[i, j])
            if abs(p1) <= 1e-9 * max(a[j], 1.0):
                continue
            moving = True
            lo = ((-a[j] - p2 * sd * sd) if p1 > 0 else (a[j] - p2 * sd * sd)) / p1
            sdd = max(sdd, lo)
        if not moving:
            out[2, n - 1] = 0.0
            return n
        if not sdd < 0.0:
            return 0
        dt = h
        if sd + sdd * dt <= 0.0:
            dt = -sd / sdd
        sig += sd * dt + 0.5 * sdd * dt * dt
        sd = max(0.0, sd + sdd * dt)
        t += dt
        out[3, n - 1] = sdd
        out[0, n], out[1, n], out[2, n] = t, sig, sd
        n += 1
        if sd <= 0.0:
            out[2, n - 1] = 0.0
            return n
    return 0


@dataclass
class Jog:
    """Velocity jog of one joint: accelerates to ``velocity``, lasts until ``expires``
    (200 ms after the last command), then decelerates; slows down near soft limits and
    never passes them (nor the zeta-phi bound)."""

    index: int
    velocity: float
    expires: float
    a_max: float
    r: np.ndarray
    v: float = 0.0

    def sample_with(
        self, t: np.ndarray, twin: LiveTwin
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """References at the servo ticks ``t`` (one planner block), stepping the jog."""
        zb = twin.cfg.manipulator.zeta_phi_bound
        i = int(self.index)
        # every argument as the one compiled signature (a new one would compile mid-loop)
        r, rd, rdd, v = jog_kernel(
            np.ascontiguousarray(t, dtype=np.float64),
            float(self.expires),
            float(self.velocity),
            float(self.a_max),
            float(self.v),
            np.ascontiguousarray(self.r, dtype=np.float64),
            i,
            float(twin.period_s),
            float(twin.soft_lo[i]),
            float(twin.soft_hi[i]),
            float(twin.slow_zone[i]),
            float(twin.slow_zone[0]),
            float(zb.zeta_max_at_phi0),
            float(zb.drop / (1.0 - math.cos(zb.phi_ref))),
        )
        self.v = float(v)
        self.r = r[-1].copy()
        return r, rd, rdd

    def finished(self, t: float) -> bool:
        return t >= self.expires and abs(self.v) < 1e-12


@njit(cache=True, nogil=True)
def jog_kernel(
    t: np.ndarray,
    expires: float,
    velocity: float,
    a_max: float,
    v: float,
    r0: np.ndarray,
    index: int,
    dt: float,
    lo: float,
    hi: float,
    zone: float,
    zeta_zone: float,
    zeta_max0: float,
    drop_gain: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """A velocity jog of joint ``index`` (of the six) over the ticks ``t``: the velocity
    ramps at ``a_max`` toward ``velocity`` until ``expires``, then to 0.  Near the soft
    limits [lo, hi] it slows as |v| <= |velocity| * distance / ``zone``, and the position
    is clipped to them.  The zeta-phi bound (req. (vi)), zeta <= zeta_max0 - drop_gain
    (1 - cos phi): a zeta jog up slows as margin / ``zeta_zone``, and within ``zeta_zone``
    of it a phi jog only moves toward phi = 0 at full speed (away from 0 it slows with
    the margin).  Returns r, r-dot, r-ddot (n, 6) and the final velocity.  Compiled:
    this runs once per planner block of the live loop (the Python loop it replaced took
    0.33 ms of a 20 ms block, more than the rest of a jog's block but the servo kernel)."""
    n = t.size
    r = np.empty((n, 6))
    rd = np.zeros((n, 6))
    rdd = np.zeros((n, 6))
    pos = r0.copy()
    m, j = index // 3, index % 3
    speed = abs(velocity)
    for k in range(n):
        target = velocity if t[k] < expires else 0.0
        x = pos[index]
        # slow down near the soft limits: |v| <= v_jog * distance / zone
        if target > 0.0:
            target = min(target, speed * max(hi - x, 0.0) / zone)
        elif target < 0.0:
            target = max(target, -speed * max(x - lo, 0.0) / zone)
        # the zeta-phi bound: margin to zeta_max(phi), metres
        phi = pos[3 * m + 2]
        margin = zeta_max0 - drop_gain * (1.0 - math.cos(phi)) - pos[3 * m]
        if j == 0 and target > 0.0:
            target = min(target, max(margin, 0.0) / zeta_zone * abs(target))
        elif j == 2 and margin < zeta_zone and phi * target > 0.0:
            # phi moving away from 0 lowers the bound: slowed with the margin
            target = target * max(margin, 0.0) / zeta_zone
        dv = min(max(target - v, -a_max * dt), a_max * dt)
        v += dv
        pos[index] = min(max(x + v * dt, lo), hi)
        r[k] = pos
        rd[k, index] = v
        rdd[k, index] = dv / dt
    return r, rd, rdd, v


@dataclass
class Scripted:
    """An experiment's reference on one joint (index ``i`` of six), precomputed at the
    servo rate from ``t0``; the other joints hold ``hold``."""

    t0: float
    period: float
    i: int
    r: np.ndarray
    rd: np.ndarray
    rdd: np.ndarray
    hold: np.ndarray

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = np.clip(np.round((t - self.t0) / self.period).astype(np.int64) - 1, 0, self.r.size - 1)
        after = (t - self.t0) > self.r.size * self.period
        r = np.tile(self.hold, (t.size, 1))
        rd = np.zeros((t.size, 6))
        rdd = np.zeros((t.size, 6))
        r[:, self.i] = self.r[k]
        rd[:, self.i] = np.where(after, 0.0, self.rd[k])
        rdd[:, self.i] = np.where(after, 0.0, self.rdd[k])
        return r, rd, rdd

    def finished(self, t: float) -> bool:
        return t >= self.t0 + self.r.size * self.period


# --- planning: configuration only -----------------------------------------------------------
class FieldPlanner:
    """Plans field rotations for the suite from a :class:`PlanningStart`.

    It holds the configuration and the limits derived from it (read-only arrays), never
    the running state of a twin: the worker's planning thread computes with it while the
    loop advances, and by construction it cannot read what the loop is changing.
    """

    def __init__(self, cfg: SuiteConfig) -> None:
        self.cfg = cfg
        jl = [cfg.manipulator.joints[j].limits for j in JOINTS]
        self.period_s = cfg.servo.period_s
        self.soft_lo = _frozen([jl[j].soft[0] for j in range(3)] * 2)
        self.soft_hi = _frozen([jl[j].soft[1] for j in range(3)] * 2)
        self.a_max = _frozen([jl[j].acceleration_max for j in range(3)] * 2)

    def plan(
        self,
        direction,
        magnitude_T: float | None = None,
        point_m=None,
        *,
        start: PlanningStart,
    ) -> dict:
        """Plan a field rotation to ``direction`` from ``start``; raises :class:`Unreachable`.

        Returns the plan as JSON-able values (SI): the goal joints of both manipulators,
        the duration (ETA), the PVT waypoints of the six joints and the planned field
        at each, which :meth:`LiveTwin.start_plan` executes from ``start``.
        """
        from twin.fieldpath import plan_rotation  # noqa: PLC0415 - heavy, on demand
        from twin.ik import result_json  # noqa: PLC0415

        # from the reference, not the encoders: at rest they differ by the servo's last
        # following error (up to 0.1 mm past the zeta-phi bound after a goal on it), and
        # the path is joined to the reference in any case
        stop = self.seam_stop(start)
        start_q = (start.r if stop is None else stop.rest).reshape(2, 3)
        path = plan_rotation(self.cfg, start_q, direction, magnitude_T=magnitude_T, point_m=point_m)
        goal = result_json(self.cfg, path.goal)
        if not path.success:
            # the goal unreachable: its nearest feasible direction; reachable but not
            # continuously from here: the furthest direction along the arc that is
            nearest = goal.get("nearest_feasible_direction")
            if nearest is None and path.reachable_direction is not None:
                nearest = [float(v) for v in path.reachable_direction]
            weaker = path.reachable_magnitude_T
            reason = path.reason
            if weaker is not None:
                reason += f"; {weaker * 1e3:.0f} mT reaches this direction"
            raise Unreachable(reason, nearest, weaker)
        n = path.times_s.size
        times = path.times_s
        joints = path.joints.reshape(n, 6)
        velocities = path.velocities.reshape(n, 6)
        fields = path.fields_T
        stop_s = 0.0
        if stop is None:
            # at rest, or slower than one tick of deceleration: joined where it is
            velocities = velocities.copy()
            velocities[0] = start.v
        else:
            # the first PVT segments are the stop itself: between the times the joints
            # come to rest each joint decelerates at a constant rate or holds, which the
            # cubic between (r, v) points reproduces exactly
            stop_s = stop.duration
            seam_t = stop.breakpoints()
            # from the stop's own start, as the plan's times are kept (PVTPath): the
            # last breakpoint is the path's first point, stop.rest exactly
            seam_r, seam_v, _ = replace(stop, t0=0.0).sample(seam_t)
            times = np.concatenate([seam_t[:-1], stop_s + times])
            joints = np.vstack([seam_r[:-1], joints])
            velocities = np.vstack([seam_v[:-1], velocities])
            q_seam = seam_r[:-1].reshape(-1, 2, 3)
            fields = np.vstack([[field_at(self.cfg, q, path.goal.point_m) for q in q_seam],
                                fields])  # fmt: skip
        return {
            "direction": goal["direction"],
            "magnitude_T": goal["magnitude_target_T"],
            "point_m": goal["point_m"],
            "goal": goal["joints"],
            "field_T": goal["field_T"],
            "direction_error_rad": goal["direction_error_rad"],
            "duration_s": float(stop_s + path.duration_s),
            "arc": bool(path.arc),
            "times_s": times.tolist(),
            "joints": joints.tolist(),
            "velocities": velocities.tolist(),
            "field_path_T": fields.tolist(),
            "start_joints": joints_dict(joints[0].reshape(2, 3)),
            "stop_first_s": stop_s,
            "planned_at_s": start.time_s,
        }

    def seam_stop(self, start: PlanningStart) -> Stop | None:
        """A new path while the reference moves: where it can come to rest first.

        Joining the new path's first waypoint with the current velocity bent the seam
        by up to 3x the acceleration limits (measured).  So a new target while moving is
        planned from the point where a controlled stop of the current reference comes to
        rest, and that stop is the new plan's first segment.  It is the STOP's own stop
        (:meth:`Stop.plan` given the soft limits and the zeta-phi bound): along the
        tangent within ``acceleration_max``, a joint decelerating harder where the
        synchronized stop would pass a limit (the synchronized one alone refused 21 of
        600 mid-move retargets of the suite, measured).  Returns the stop, or None at
        rest; raises :class:`SeamUnreachable` if even that stop would leave the soft
        limits or the zeta-phi bound, or come nearer the envelope or the other magnet than
        a path may (:func:`twin.fieldpath.clear_at`).
        """
        bound = self.cfg.manipulator.zeta_phi_bound
        stop = Stop.plan(start.time_s, start.r, start.v, self.a_max, bound,
                         limits=(self.soft_lo, self.soft_hi))  # fmt: skip
        if stop.duration < self.period_s:
            return None
        t = start.time_s + np.linspace(0.0, stop.duration, 129)
        r, _, _ = stop.sample(t)
        zp = ZetaPhiConstraint(bound, 0, 2)
        over_bound = float(np.max(zp.excess(r.reshape(-1, 2, 3)))) > 1e-9
        if over_bound or np.any(r < self.soft_lo - 1e-9) or np.any(r > self.soft_hi + 1e-9):
            raise SeamUnreachable(
                "a new target now would need a stop that leaves the limits on the way: "
                "stop, then choose the target again"
            )
        # and the clearances, as a path's are kept (review 2026-12-21: the seam was the
        # one stretch of a plan whose magnets nobody checked against the envelope)
        from twin.fieldpath import CLEARANCE_DT_S, clear_at  # noqa: PLC0415 - heavy, on demand

        n = max(2, math.ceil(stop.duration / CLEARANCE_DT_S) + 1)
        t = start.time_s + np.linspace(0.0, stop.duration, n)
        clear, why = clear_at(self.cfg, t - start.time_s, stop.sample(t)[0].reshape(-1, 2, 3))
        if not clear:
            raise SeamUnreachable(
                f"a new target now would need a stop that comes too near on the way ({why} "
                "into it): stop, then choose the target again"
            )
        return stop


def _frozen(values: list[float]) -> np.ndarray:
    a = np.array(values, dtype=float)
    a.flags.writeable = False
    return a


class LiveTwin:
    """Both manipulators of the suite with their servos, for the console's worker.

    Parameters
    ----------
    cfg : SuiteConfig
    joints : dict or ndarray (2, 3), optional
        Initial joints (the last recorded pose after a restart); home by default.
    plant : str
        The plant the servo drives (:func:`servo.plant.plant_for`): ``embedded`` (the
        twin, servo and plant fused: the default), ``boundary`` (the twin's plant through
        the Plant boundary), or ``module:factory``.
    """

    def __init__(
        self, cfg: SuiteConfig, joints: dict | np.ndarray | None = None, plant: str = EMBEDDED
    ) -> None:
        self.cfg = cfg
        q0 = np.zeros((2, 3)) if joints is None else as_joints(joints)
        if not np.all(np.isfinite(q0)):
            raise ValueError("initial joints must be finite")
        self.sim: Simulator = simulator_for(cfg, mode="ctc", joints=q0)
        self.plant = plant
        self.sim.attach(plant_for(plant, self.sim))
        #: plans field rotations; holds no running state (safe off the loop)
        self.planner = FieldPlanner(cfg)
        self.period_s = cfg.servo.period_s
        self.planner_ticks = max(1, int(round(cfg.servo.planner_period_s / self.period_s)))
        jl = [cfg.manipulator.joints[j].limits for j in JOINTS]
        self.soft_lo = self.planner.soft_lo.copy()
        self.soft_hi = self.planner.soft_hi.copy()
        self.hard_lo = np.array([jl[j].hard[0] for j in range(3)] * 2)
        self.hard_hi = np.array([jl[j].hard[1] for j in range(3)] * 2)
        self.v_max = np.array([jl[j].velocity_max for j in range(3)] * 2)
        self.a_max = self.planner.a_max.copy()
        self.v_jog = np.array([jl[j].jog_velocity_max for j in range(3)] * 2)
        self.slow_zone = np.array(list(cfg.safety.soft_limit_slowdown_zone) * 2)
        self.fe_max = np.array(list(cfg.safety.following_error_max) * 2)
        self.v_rest = np.array(list(cfg.safety.standstill_velocity) * 2)
        self.settle_max_s = cfg.safety.standstill_settle_max_s
        self.rest_dwell_s = cfg.safety.standstill_dwell_s
        #: simulated time since which every joint has been below v_rest (None: not)
        self._rest_since: float | None = None
        #: simulated time the stop trajectory ended, while the joints settle ("stopping")
        self._settle_since: float | None = None
        self._sat_blocks = np.zeros(6, dtype=np.int64)
        self.mode = "stopped"
        self.alarms: list[str] = []
        self.fault_reason: str | None = None
        #: a second fault during the first's controlled stop, which braked at once
        self.escalation: str | None = None
        self.fault_time: float | None = None
        self._brake_after_stop = False
        r0 = q0.reshape(6).copy()
        self.ref_r = r0.copy()
        self.ref_v = np.zeros(6)
        self.motion: Hold | PVTPath | Stop | Jog | Scripted = Hold(r0)
        self.target: dict | None = None
        self.plan: dict | None = None
        self.eta_end: float | None = None
        self.field_T = np.zeros(3)
        self._last = self._empty_last()
        self._pos_hist = np.empty((0, 6))
        self._rec: list[tuple[Any, np.ndarray]] = []
        self._experiment: dict | None = None
        self.coupling = MagneticCoupling(cfg, self.sim)
        self._refresh_magnetics(force=True)

    # ---- properties ----------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self.sim.time_s

    def joints(self) -> dict:
        """Current joints (from the encoders, stiff assumption), for persistence."""
        return joints_dict(self._last["position"].reshape(2, 3))

    # ---- planning --------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Run once what the loop and the planner call, before the clock starts: the
        magnetics at both depths, the PVT interpolation (and its block fill), the block's
        summary for the supervision, the jog and a field plan (30 deg from the
        field here; refused or not, it loads the IK and the path planner).  Numba loads
        compiled code from its
        cache under a process-wide lock, so a first plan on the planning thread would
        otherwise hold up the loop's own first call of anything (the likely cause of a
        141 ms lag, past the 100 ms fault bound, in the first run without it).  Changes
        nothing."""
        self.coupling.warm_up()
        r = self.ref_r.copy()
        Jog(0, 0.0, 0.0, 1.0, r.copy()).sample_with(np.array([self.time_s]), self)
        warm = PVTPath(np.array([0.0, 1.0]), np.stack([r, r]), np.zeros((2, 6)))
        warm.sample(np.array([0.5]))
        warm.fill(0.0, self.period_s, np.empty((1, 2, 3, 3)))
        block_summary_kernel(np.zeros((1, 2, 3, K.NLOG)), self.sim.q.copy(), np.empty((4, 6)))
        g = np.zeros((3, 6))
        path_brake_kernel(g, g, 0.0, 0.5, 1.0, self.a_max, PathStop.STEP_S, np.empty((4, 4)))
        b = field_at(self.cfg, self.ref_r.reshape(2, 3), np.asarray(self.cfg.target.point_m))
        d = b / max(float(np.linalg.norm(b)), 1e-12)
        c, s_ = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
        turned = np.array([c * d[0] + s_ * d[2], d[1], -s_ * d[0] + c * d[2]])
        try:
            self.plan_field(turned)
        except Unreachable:
            pass

    def planning_start(self, lead_s: float = 0.0) -> PlanningStart:
        """Where a plan computed while the loop runs on joins the reference.

        At rest (the reference held still) that is here and now, whenever the plan is
        ready.  While the reference moves, it is ``lead_s`` ahead (rounded up to a servo
        tick), where the current motion will have brought it: the plan is computed off the
        loop meanwhile and started at that tick (:meth:`start_plan` refuses it if anything
        changed the motion in between).  Reads the motion without changing it.
        """
        r, v = self.ref_r.copy(), self.ref_v.copy()
        still = isinstance(self.motion, Hold) and not np.any(v)
        if still or lead_s <= 0.0:
            return PlanningStart(self.time_s, r, v)
        n = max(1, math.ceil(lead_s / self.period_s - 1e-9))
        t = self.time_s + self.period_s * np.arange(1, n + 1)
        motion = self.motion
        if isinstance(motion, Jog):  # stateful: stepped on a copy
            motion = copy.deepcopy(motion)
            rr, rd, _ = motion.sample_with(t, self)
        else:
            rr, rd, _ = motion.sample(t[-1:])
        if motion.finished(float(t[-1])):
            rd = np.zeros_like(rd)  # as _progress leaves it: held where the motion ended
        return PlanningStart(float(t[-1]), rr[-1].copy(), rd[-1].copy())

    def plan_field(
        self,
        direction,
        magnitude_T: float | None = None,
        point_m=None,
        *,
        start: PlanningStart | None = None,
    ) -> dict:
        """Plan a field rotation to ``direction`` without moving; raises :class:`Unreachable`.

        ``start`` (default: here and now) is where it joins the reference
        (:meth:`planning_start`); the plan itself is :meth:`FieldPlanner.plan`'s.  Off the
        loop, call ``self.planner.plan`` with a start taken in the loop: it cannot read
        the running state.
        """
        if start is None:
            start = self.planning_start()
        return self.planner.plan(direction, magnitude_T, point_m, start=start)

    def start_plan(self, plan: dict) -> None:
        """Start a planned move (from :meth:`plan_field`), replacing any motion with
        position and velocity continuous.

        The plan starts at the reference it was made from (and, while moving, with the
        stop of it): one made for another reference state is refused (``ValueError``),
        since its first segment would need other accelerations than it was timed for.
        """
        times = np.asarray(plan["times_s"], float)
        pos = np.asarray(plan["joints"], float).reshape(len(times), 6)
        vel = np.asarray(plan["velocities"], float).reshape(len(times), 6)
        if not (
            np.all(np.isfinite(times)) and np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))
        ):
            raise ValueError("the plan has a value that is not finite: refused")
        moved = max(np.max(np.abs(pos[0] - self.ref_r)), np.max(np.abs(vel[0] - self.ref_v)))
        if moved > 1e-9:
            raise StalePlan("the plan was made for another pose or speed of the machine; replan")
        self._check_plan(times, pos)
        t0 = self.time_s
        times = times - times[0]
        self.motion = PVTPath(times, pos, vel, t0)
        self.plan = plan
        self.target = {
            "direction": plan.get("direction"),
            "magnitude_T": plan.get("magnitude_T"),
            "point_m": plan.get("point_m"),
        }
        self.eta_end = t0 + float(times[-1])
        self._set_mode("moving")

    def _check_plan(self, times: np.ndarray, pos: np.ndarray) -> None:
        """The last look at a plan before it moves the machine (the planner keeps all of
        this; a plan from anywhere else is not trusted): times ascending, the PVT points
        within the soft limits and the zeta-phi bound, no further past either than the
        start already is (a reset may hold a pose there)."""
        if np.any(np.diff(times) <= 0.0):
            raise ValueError("the plan's times do not ascend: refused")
        over = np.maximum(pos - self.soft_hi, self.soft_lo - pos)
        floor = np.maximum(over[0], 0.0)
        if np.any(over > floor + 1e-7):
            k, i = np.unravel_index(int(np.argmax(over - floor)), over.shape)
            raise ValueError(f"the plan takes {self._joint_name(int(i))} past its soft limit")
        ex = zeta_phi_excess(self.cfg.manipulator.zeta_phi_bound, pos)
        past = np.flatnonzero(np.any(ex > np.maximum(ex[0], 0.0) + 1e-7, axis=0))
        if past.size:
            raise ValueError(f"the plan takes {MANIPULATORS[int(past[0])]} past the zeta-phi bound")

    def move_joints(self, goal: np.ndarray, duration: float | None = None) -> float:
        """Point-to-point move of all six joints to ``goal`` (2, 3) within the velocity and
        acceleration limits, all arriving together; returns the duration, s."""
        goal = as_joints(goal).reshape(6)
        self._check_goal(goal)
        d = np.abs(goal - self.ref_r)
        # cubic (Hermite) rest-to-rest: v_peak = 1.5 d / T, a_peak = 6 d / T^2
        T = float(np.max(np.maximum(1.5 * d / self.v_max, np.sqrt(6.0 * d / self.a_max))))
        T = max(T, 2 * self.cfg.servo.planner_period_s)
        if duration is not None:
            if duration < T:
                raise ValueError(
                    f"duration {duration:.3f} s is below the fastest the limits allow ({T:.3f} s)"
                )
            T = duration
        t0 = self.time_s
        self.motion = PVTPath(
            np.array([t0, t0 + T]),
            np.stack([self.ref_r, goal]),
            np.stack([self.ref_v, np.zeros(6)]),
        )
        self.eta_end = t0 + T
        self._set_mode("moving")
        return T

    def _check_goal(self, goal: np.ndarray) -> None:
        if not np.all(np.isfinite(goal)):
            raise ValueError("goal joints must be finite")
        bad = (goal < self.soft_lo) | (goal > self.soft_hi)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(
                f"{MANIPULATORS[i // 3]}.{JOINTS[i % 3]} goal {goal[i]:.4g} is outside "
                f"its soft limits [{self.soft_lo[i]:.4g}, {self.soft_hi[i]:.4g}]"
            )
        zb = self.cfg.manipulator.zeta_phi_bound
        for m in range(2):
            if goal[3 * m] > zb.zeta_max(goal[3 * m + 2]) + 1e-12:
                raise ValueError(
                    f"{MANIPULATORS[m]}.zeta goal {goal[3 * m]:.4g} m violates the "
                    f"zeta-phi bound {zb.zeta_max(goal[3 * m + 2]):.4g} m"
                )

    def jog(
        self,
        manipulator: str,
        joint: str,
        velocity: float | None = None,
        delta: float | None = None,
    ) -> None:
        """Jog one joint: a velocity jog (limited to the jog speed, lasting 200 ms unless
        repeated) or a step of ``delta``."""
        i = 3 * MANIPULATORS.index(manipulator) + JOINTS.index(joint)
        if velocity is not None:
            v = float(np.clip(velocity, -self.v_jog[i], self.v_jog[i]))
            if isinstance(self.motion, Jog) and self.motion.index == i:
                self.motion.velocity = v
                self.motion.expires = self.time_s + 0.2
            else:
                self.motion = Jog(
                    i, v, self.time_s + 0.2, self.a_max[i], self.ref_r.copy(), float(self.ref_v[i])
                )
            self._set_mode("moving")
        elif delta is not None:
            goal = self.ref_r.copy()
            goal[i] = goal[i] + float(delta)
            self._check_goal(goal)
            d = abs(float(delta))
            T = max(
                1.5 * d / self.v_jog[i],
                math.sqrt(6.0 * d / self.a_max[i]),
                2 * self.cfg.servo.planner_period_s,
            )
            t0 = self.time_s
            self.motion = PVTPath(
                np.array([t0, t0 + T]),
                np.stack([self.ref_r, goal]),
                np.stack([self.ref_v, np.zeros(6)]),
            )
            self._set_mode("moving")

    # ---- experiments on the live machine --------------------------------------------------
    def _check_run_length(self, run_s: float, what: str) -> None:
        """A live run's reference is built whole on the loop's thread when the command
        comes: at most ``safety.max_live_run_s`` of it."""
        most = self.cfg.safety.max_live_run_s
        if not (math.isfinite(run_s) and 0.0 < run_s <= most):
            raise ValueError(
                f"{what} of {run_s:.4g} s: a live run lasts at most {most:g} s "
                "(fewer cycles, or a higher frequency)"
            )

    def start_experiment(
        self,
        kind: str,
        manipulator: str,
        joint: str,
        amplitude: float,
        frequency: float | None = None,
        cycles: float = 3.0,
        move_time: float | None = None,
        duration: float | None = None,
    ) -> float:
        """Run ``mns experiment``'s step or sine on one joint of the live machine (the
        others hold), from where it stands, within its limits; returns the duration, s.

        The step is shaped by the planner like any move.  The sine is
        q0 + A sin(2 pi f t) from the joint's present position q0; on the live machine its
        first cycle is faded in (A (1 - cos(pi f t)) / 2 ... 1) so the reference starts at
        rest, as the supervisor demands of any motion; CONTRACT's sine metrics start after
        the first cycle, where the reference is the plain sine.
        """
        from servo.pvt import Planner  # noqa: PLC0415

        if manipulator not in MANIPULATORS or joint not in JOINTS:
            raise ValueError(f"unknown manipulator or joint {manipulator!r}.{joint!r}")
        if not (math.isfinite(amplitude) and amplitude != 0.0):
            raise ValueError(f"amplitude must be finite and non-zero; got {amplitude!r}")
        i = 3 * MANIPULATORS.index(manipulator) + JOINTS.index(joint)
        Ts = self.period_s
        q0 = float(self.ref_r[i])
        hold = self.ref_r.copy()
        lim = self.cfg.manipulator.joints[joint].limits
        if kind == "step":
            run_s = 1.0 if duration is None else float(duration)
            self._check_run_length(run_s, "a step")
            goal = hold.copy()
            goal[i] = q0 + amplitude
            self._check_goal(goal)
            planner = Planner.from_config(self.cfg.manipulator, self.cfg.servo, joints=(joint,))
            tr = planner.move([q0], [q0 + amplitude], t0=0.0, move_time=move_time)
            if tr.duration >= run_s:
                raise ValueError(
                    f"duration {run_s:g} s is shorter than the move ({tr.duration:.3f} s)"
                )
            t = Ts * np.arange(1, int(round(run_s / Ts)) + 1)
            r, rd, rdd = (x[:, 0] for x in tr.sample(t))
            commanded = np.full(t.size, q0 + amplitude)
        elif kind == "sine":
            if frequency is None or not (math.isfinite(frequency) and frequency > 0):
                raise ValueError(f"frequency must be > 0 Hz; got {frequency!r}")
            if not cycles > 1:
                raise ValueError(
                    f"cycles must be > 1 (the metrics start after the first); got {cycles!r}"
                )
            self._check_run_length(cycles / frequency, f"{cycles:g} cycles at {frequency:g} Hz")
            w = 2 * math.pi * frequency
            if (
                abs(amplitude) * w > lim.velocity_max
                or abs(amplitude) * w * w > lim.acceleration_max
            ):
                raise ValueError(
                    f"{joint} sine of {abs(amplitude):.4g} at {frequency:g} Hz exceeds "
                    f"its velocity or acceleration limit"
                )
            for x in (q0 + amplitude, q0 - amplitude):
                g = hold.copy()
                g[i] = x
                self._check_goal(g)
            t = Ts * np.arange(1, int(round(cycles / frequency / Ts)) + 1)
            T1 = 1.0 / frequency
            fade = np.where(t < T1, 0.5 * (1 - np.cos(math.pi * t / T1)), 1.0)
            dfade = np.where(t < T1, 0.5 * math.pi / T1 * np.sin(math.pi * t / T1), 0.0)
            ddfade = np.where(t < T1, 0.5 * (math.pi / T1) ** 2 * np.cos(math.pi * t / T1), 0.0)
            sn, cs = np.sin(w * t), np.cos(w * t)
            r = q0 + amplitude * fade * sn
            rd = amplitude * (dfade * sn + fade * w * cs)
            rdd = amplitude * (ddfade * sn + 2 * dfade * w * cs - fade * w * w * sn)
            commanded = q0 + amplitude * sn
            # the fade-in's own terms: its peaks reach 1.05 x the plain sine's
            v_pk, a_pk = float(np.max(np.abs(rd))), float(np.max(np.abs(rdd)))
            if v_pk > lim.velocity_max or a_pk > lim.acceleration_max:
                raise ValueError(
                    f"{joint} sine of {abs(amplitude):.4g} at {frequency:g} Hz, faded in over "
                    f"its first cycle, peaks at {v_pk:.4g} /s and {a_pk:.4g} /s^2: over its "
                    f"limits {lim.velocity_max:g} and {lim.acceleration_max:g}"
                )
        else:
            raise ValueError(f"kind must be 'step' or 'sine'; got {kind!r}")
        if rd[-1] != 0.0:
            # after the sine, a controlled stop at the joint's acceleration limit (outside
            # the measured window)
            a = math.copysign(lim.acceleration_max, -rd[-1])
            ts = Ts * np.arange(1, int(math.ceil(abs(rd[-1]) / lim.acceleration_max / Ts)) + 1)
            ts = np.minimum(ts, abs(rd[-1]) / lim.acceleration_max)
            r = np.concatenate([r, r[-1] + rd[-1] * ts + 0.5 * a * ts**2])
            rdd = np.concatenate([rdd, np.full(ts.size, a)])
            rd = np.concatenate([rd, rd[-1] + a * ts])
        return self._start_scripted(
            i, r, rd, rdd, hold, kind=kind, manipulator=manipulator, joint=joint,
            commanded=commanded, frequency=frequency, amplitude=amplitude, move_time=move_time,
        )  # fmt: skip

    def _start_scripted(self, i, r, rd, rdd, hold, **experiment: Any) -> float:
        """Run a precomputed reference on joint ``i`` (the others hold ``hold``) and log
        its joint's signals for :meth:`experiment_result`; returns its duration, s."""
        t0 = self.time_s
        self.motion = Scripted(t0, self.period_s, i, r, rd, rdd, hold)
        self.ref_v[:] = 0.0
        self.eta_end = t0 + r.size * self.period_s
        self._experiment = {
            "planned": r,
            **experiment,
            "index": i,
            "t0": t0,
            "chunks": [],
            "samples": 0,
            "motion": self.motion,
            "done": False,
        }
        self._set_mode("moving")
        return r.size * self.period_s

    #: the Sec. III experiments the live machine runs (the others need a rig: an inertia
    #: disk on the motor for the gain, the load locked for the compliance)
    LIVE_IDENTIFICATION = ("friction", "stiction")
    #: the friction fit's polynomial load in position (servo.id_experiments)
    LIVE_LOAD_DEGREE = LIVE_LOAD_DEGREE

    def start_identification(
        self,
        kind: str,
        manipulator: str,
        joint: str,
        frequencies_hz: Sequence[float] | None = None,
        cycles: int | None = None,
        amplitude: float | None = None,
    ) -> float:
        """Run a Sec. III identification experiment on one joint of the live machine (the
        others hold), from where it stands, within its limits; returns its duration, s.

        ``friction``: the large sines of ``servo.id_experiments.run_friction``
        (``-A cos(2 pi f t)`` per frequency, whole cycles, so each starts and ends at rest),
        centred on the present position, with a smooth move out to -A before and back
        after.  ``stiction``: the small slow triangles of ``run_stiction`` about the
        present position.  :meth:`experiment_result` says what ran and its window; the
        estimate is not the loop's work: ``mns identify --from-recording --window`` runs it
        on the session's recording, which holds the same rows (:meth:`identification_log`
        gives them as the loop saw them).
        """
        from servo import id_experiments as X  # noqa: PLC0415

        if kind not in self.LIVE_IDENTIFICATION:
            raise ValueError(
                f"the live machine identifies {' and '.join(self.LIVE_IDENTIFICATION)}; "
                f"{kind!r} needs its rig (POST /identify on the twin)"
            )
        if manipulator not in MANIPULATORS or joint not in ("theta", "phi"):
            raise ValueError(
                f"identification runs on theta or phi of left or right; got "
                f"{manipulator!r}.{joint!r}"
            )
        i = 3 * MANIPULATORS.index(manipulator) + JOINTS.index(joint)
        Ts = self.period_s
        q0 = float(self.ref_r[i])
        hold = self.ref_r.copy()
        lim = self.cfg.manipulator.joints[joint].limits
        ds = X.datasheet(self.cfg, joint)  # type: ignore[arg-type]
        if kind == "friction":
            freqs = tuple(X.FRICTION_FREQUENCIES_HZ if frequencies_hz is None else frequencies_hz)
            n_cyc = 2 if cycles is None else int(cycles)
            if not freqs or not all(math.isfinite(f) and f > 0 for f in freqs) or n_cyc < 1:
                raise ValueError("friction needs frequencies > 0 Hz and at least one cycle")
            self._check_run_length(n_cyc * sum(1.0 / f for f in freqs), "the friction sweep")
            # centred on where it stands (odd loads such as gravity average out): a move
            # out to -A, the sines, the move back
            room = 0.98 * min(self.soft_hi[i] - q0, q0 - self.soft_lo[i])
            if amplitude is None:
                A = min(X.default_sine_amplitude(joint), room)
            else:
                A = abs(float(amplitude))
            if not (math.isfinite(A) and 0 < A <= room):
                raise ValueError(
                    f"{joint} sine amplitude {A:.4g} rad does not fit: at most {room:.4g} rad "
                    f"either side of {q0:.4g} rad within the soft limits"
                )
            w = 2 * math.pi * max(freqs)
            if A * w > lim.velocity_max or A * w * w > lim.acceleration_max:
                raise ValueError(
                    f"{joint} sine of {A:.4g} rad at {max(freqs):g} Hz exceeds its velocity "
                    "or acceleration limit"
                )
            # the fit takes samples above 2 % of rated motor speed: the fastest sine must
            # pass it well (2x: 67 % of its cycle), or the run ends in "too few samples"
            # after minutes (review 2026-12-21: near a soft limit the amplitude shrank to
            # the room left, without a word)
            need = 2 * 0.02 * ds.rated_speed_rad_s / (w * ds.gear_ratio)
            if A < need:
                raise ValueError(
                    f"{joint} sine of {math.degrees(A):.3g} deg (the room within the soft "
                    f"limits) at {max(freqs):g} Hz is too slow for the friction fit: it needs "
                    f"at least {math.degrees(need):.3g} deg; move the joint toward the middle "
                    "of its range, or give faster frequencies"
                )
            v_move, a_move = min(0.5 * lim.velocity_max, A), 0.25 * lim.acceleration_max
            sweep = X.sine_sweep_profile(A, freqs, float(n_cyc), Ts)
            sweep[:, 0] += q0
            prof = np.concatenate([
                X.move_profile(q0, q0 - A, v_move, a_move, Ts), sweep,
                X.move_profile(q0 - A, q0, v_move, a_move, Ts),
            ])  # fmt: skip
            r, rd, rdd = prof[:, 0], prof[:, 1], prof[:, 2]
            params: dict[str, Any] = {
                "amplitude": A,
                "frequencies_hz": list(freqs),
                "cycles": n_cyc,
                "load_degree": self.LIVE_LOAD_DEGREE,
            }
        else:
            A = X.default_stiction_amplitude(joint) if amplitude is None else abs(amplitude)
            n_cyc = 2 if cycles is None else int(cycles)
            if not (math.isfinite(A) and A > 0) or n_cyc < 1:
                raise ValueError("stiction needs an amplitude > 0 and at least one cycle")
            period = X.stiction_period_s(A, ds)
            self._check_run_length(n_cyc * period, "the stiction triangles")
            prof = X.stiction_profile(
                q0, [q0], A, period, n_cyc, lim.jog_velocity_max, 0.25 * lim.acceleration_max, Ts
            )
            r, rd, rdd = prof[:, 0], prof[:, 1], prof[:, 2]
            params = {"amplitude": A, "period_s": period, "cycles": n_cyc}
        for x in np.linspace(float(r.min()), float(r.max()), 101):  # the whole swept range
            g = hold.copy()
            g[i] = x
            self._check_goal(g)
        if not np.all(np.abs(rd) <= lim.velocity_max + 1e-9):
            raise ValueError(f"the {kind} reference exceeds {joint}'s velocity limit")
        return self._start_scripted(
            i, r, rd, rdd, hold, kind=kind, identify=True, manipulator=manipulator,
            joint=joint, commanded=r, params=params,
        )  # fmt: skip

    def _identification_result(self, ex: dict, data: np.ndarray) -> dict:
        """What a live identification ran, and where its rows are: the estimate itself is
        a second's work for the estimators, not for the live loop (the console runs
        ``mns identify --from-recording --window`` on the session's recording)."""
        self._id_log = data
        return {
            "kind": ex["kind"], "source": "live", "manipulator": ex["manipulator"],
            "joint": ex["joint"], "window_s": [float(data[0, 0]), float(data[0, -1])],
            "samples": int(data.shape[1]), **ex["params"],
        }  # fmt: skip

    def identification_log(self):  # -> servo.id_experiments.JointLog | None
        """The last live identification's signals of its joint, as the loop saw them."""
        from servo import id_experiments as X  # noqa: PLC0415

        data = getattr(self, "_id_log", None)
        return None if data is None else X.JointLog(*(data[k].copy() for k in range(6)))

    def experiment_result(self) -> dict | None:
        """The CONTRACT JSON of the experiment once it has run (None while it runs or if
        it was interrupted before its window was whole: the supervisor says why)."""
        from servo.experiments import (  # noqa: PLC0415
            ExperimentResult,
            sine_metrics,
            step_metrics,
        )

        ex = self._experiment
        n = 0 if ex is None else ex["commanded"].size  # the measured window (not the tail)
        if ex is None or ex["samples"] < n or not ex["chunks"]:
            return None  # running, or ended before its window was whole (interrupted)
        ft = self.fault_time
        if ft is not None and ex["t0"] <= ft <= ex["t0"] + n * self.period_s:
            return None  # a fault inside the window (its last block is recorded first)
        data = np.concatenate(ex["chunks"], axis=1)[:, :n]
        ex["done"] = True
        if ex.get("identify"):
            return self._identification_result(ex, data)
        t = data[0] - ex["t0"] - self.period_s  # the first sample is the experiment's t = 0
        fs = 1.0 / self.period_s
        load, tau_m = data[3], data[5]
        if ex["kind"] == "step":
            met = step_metrics(t, ex["commanded"], load, tau_m, fs)
        else:
            met = sine_metrics(t, ex["commanded"], load, tau_m, fs, ex["frequency"])
        res = ExperimentResult(
            kind=ex["kind"], config="live", manipulator=ex["manipulator"], joint=ex["joint"],
            controller="ctc", unit="m" if ex["joint"] == "zeta" else "rad", metrics=met,
            t_s=t, reference=ex["commanded"], reference_planned=ex["planned"],
            position_load=load, position_motor=data[2], torque_command_Nm=data[4],
            torque_motor_Nm=tau_m, amplitude=ex["amplitude"], frequency_hz=ex["frequency"],
            move_time_s=ex["move_time"], sample_rate_hz=fs,
        )  # fmt: skip
        return res.to_dict()

    @property
    def experiment_running(self) -> bool:
        return isinstance(self.motion, Scripted) and not self.motion.finished(self.time_s)

    # ---- stopping --------------------------------------------------------------------------
    def stop(self, category: int = 2) -> float:
        """Controlled stop along the path at the joints' acceleration limits, then hold
        (category 2) or brakes and torque off (category 1).  Returns the planned stopping
        time, s (from now)."""
        if self.mode == "fault" and category == 2:
            return 0.0
        if isinstance(self.motion, Stop) and not self.motion.finished(self.time_s):
            # a stop under way stands (a second STOP, a takeover, a fault during it): a
            # new one from here would be the tangent's again, off a path stop's path
            st: Stop = self.motion
        else:
            st = self._plan_stop()
        self.motion = st
        self._brake_after_stop = category == 1
        self.eta_end = None
        self.target = None if category == 1 else self.target
        self._set_mode("stopping" if st.duration > 0 or not self.at_rest() else "stopped")
        return self.stop_remaining_s()

    def stop_remaining_s(self) -> float:
        """Planned time, s, until the stop under way (category 1 or 2) reaches standstill
        (its duration exactly when it starts now); 0 when none runs.  A stop on the path
        (:class:`PathStop`) can take longer than the speeds over the acceleration limits
        say."""
        st = self.motion
        if not isinstance(st, Stop) or st.finished(self.time_s):
            return 0.0
        if st.t0 == self.time_s:
            return st.duration
        return max(0.0, st.t0 + st.duration - self.time_s)

    def _plan_stop(self) -> Stop:
        """The stop from the reference's state: the tangent's (:meth:`Stop.plan`), or on
        the path (:class:`PathStop`) where the tangent would leave the zeta-phi bound
        further than the start already is past it, per manipulator."""
        bound = self.cfg.manipulator.zeta_phi_bound
        st = Stop.plan(
            self.time_s, self.ref_r, self.ref_v, self.a_max, bound,
            limits=(self.soft_lo, self.soft_hi),
        )  # fmt: skip
        if isinstance(self.motion, PVTPath) and st.duration > 0.0:
            r, _, _ = st.sample(st.t0 + np.linspace(0.0, st.duration, 129))
            floor = np.maximum(zeta_phi_excess(bound, self.ref_r[None])[0], 0.0)
            if np.any(zeta_phi_excess(bound, r).max(axis=0) > floor + 1e-9):
                # the tangent leaves the bound further than the start is past it: on the path
                return PathStop.along(st, self.motion, self.a_max, bound) or st
        return st

    @property
    def fault_stopping(self) -> bool:
        """A fault's category-1 stop still on its way: its reference runs to rest, and the
        brakes and torque off come at its end."""
        return self.mode == "fault" and self._brake_after_stop

    @property
    def settling(self) -> bool:
        """Stopping, the stop's reference ended, the joints not yet at rest."""
        return self.mode == "stopping" and self._settle_since is not None

    def at_rest(self) -> bool:
        """Every joint's measured speed (encoder, over the last 10 ms) below its standstill
        threshold (``safety.standstill_velocity``)."""
        return bool(np.all(np.abs(self._last["velocity"]) < self.v_rest))

    def hold(self) -> None:
        """After a stop or a fault: hold the current position under servo, ready to move."""
        if self.mode == "fault":
            self.fault_reason = None
            self.escalation = None
            self.sim.set_mode("ctc")
            self.sim.cstate[:] = 0.0
        r = self._last["position"].copy()
        self.ref_r = r
        self.ref_v = np.zeros(6)
        self.motion = Hold(r)
        self._set_mode("ready")

    def inject_drive_fault(self, name: str) -> dict[str, Any]:
        """Test servers only (the console's fault injection): give the drives one fault
        of the twin-level catalogue (:data:`twin.faults.CASES`: an encoder that freezes,
        jumps or gives a non-finite value, an amplifier that saturates or drops its
        torque), which the loop then detects as it would a real one; ``"clear"`` takes
        them all away.  ``KeyError`` for another name; ValueError when the servo drives
        a plant other than the twin's (its drives' faults are their own)."""
        from twin.faults import CASES  # noqa: PLC0415 - the catalogue imports this module

        if self.sim.plant is not None and not isinstance(self.sim.plant, EmbeddedPlant):
            raise ValueError(f"the servo drives the plant {self.plant}: no twin drive to fault")

        if name == "clear":  # the drives repaired (a test's next case)
            self.sim.fault[:] = 0.0
            return {"drive": name, "what": "every drive fault cleared", "time_s": self.time_s}
        m, j, code, value, what = CASES[name]
        self.sim.set_fault(m, j, code, value)
        return {"drive": name, "what": what, "manipulator": MANIPULATORS[m],
                "joint": JOINTS[j], "time_s": self.time_s}  # fmt: skip

    def fault(self, reason: str, immediate: bool = False, at: float | None = None) -> None:
        """Fault stop (category 1): controlled stop, then brakes and torque off; with
        ``immediate`` (the servo's measurement cannot be trusted) brakes at once."""
        if self.mode == "fault":
            if immediate and self._brake_after_stop:
                # a second fault while the first's controlled stop runs (the measurement
                # gone, a joint at its torque limit falling behind, a hard limit): the
                # stop cannot be trusted either, brake now
                self.escalation = reason
                self._alarm(f"{reason} (during the fault stop)")
                self._brake_after_stop = False
                self.sim.set_mode("brake")
                self.motion = Hold(self.ref_r.copy())
                self.ref_v[:] = 0.0
            return
        self.fault_reason = reason
        self.fault_time = self.time_s if at is None else at
        self._alarm(reason)
        if immediate:
            self.sim.set_mode("brake")
            self.motion = Hold(self.ref_r.copy())
            self.ref_v[:] = 0.0
        else:
            self.stop(category=1)
        self.mode = "fault"

    # ---- time ------------------------------------------------------------------------------
    def advance(self, n_ticks: int) -> None:
        """Run servo and plants for ``n_ticks`` servo periods."""
        done = 0
        while done < n_ticks:
            k_now = int(round(self.time_s / self.period_s))
            to_boundary = self.planner_ticks - (k_now % self.planner_ticks)
            n = min(n_ticks - done, to_boundary)
            if k_now % self.planner_ticks == 0:
                self._refresh_magnetics()
            self._run_block(n)
            done += n

    def _run_block(self, n: int) -> None:
        ref = np.empty((n, 2, 3, 3))
        if isinstance(self.motion, PVTPath):
            self.motion.fill(self.time_s, self.period_s, ref)
        else:
            t = self.time_s + self.period_s * np.arange(1, n + 1)
            if isinstance(self.motion, Jog):
                r, rd, rdd = self.motion.sample_with(t, self)
            else:
                r, rd, rdd = self.motion.sample(t)
            ref[:, :, :, 0] = r.reshape(n, 2, 3)
            ref[:, :, :, 1] = rd.reshape(n, 2, 3)
            ref[:, :, :, 2] = rdd.reshape(n, 2, 3)
        log = self.sim.run(ref)
        self.ref_r = ref[-1, :, :, 0].reshape(6).copy()
        self.ref_v = ref[-1, :, :, 1].reshape(6).copy()
        summary = np.empty((4, 6))
        finite = bool(block_summary_kernel(log.raw, self.sim.q, summary))
        pos = log.position_motor.reshape(n, 6)
        self._last = {
            "position": pos[-1].copy(),
            "velocity": self._window_velocity(pos),
            "following_error": summary[3],
            "motor_torque": log.torque_motor_Nm[-1].reshape(6).copy(),
        }
        self._record(log)
        self._supervise(log, summary, finite, self.sim.take_status())
        self._progress()

    def _progress(self) -> None:
        t = self.time_s
        if self.mode == "moving" and self.motion.finished(t):
            self.motion = Hold(self.ref_r.copy())
            self.ref_v[:] = 0.0
            self.eta_end = None
            self._set_mode("ready")
        elif (
            self.mode in ("stopping", "fault")
            and isinstance(self.motion, Stop)
            and self.motion.finished(t)
        ):
            self.motion = Hold(self.ref_r.copy())
            self.ref_v[:] = 0.0
            if self._brake_after_stop:
                self.sim.set_mode("brake")
                self._brake_after_stop = False
            if self.mode == "stopping":
                self._settle_since = t
        if self.mode == "stopping" and self._settle_since is not None:
            # "stopped" means at rest, not only the reference: the joints settle first
            # (the cable mode rings a few ms after the reference stops)
            if not self.at_rest():
                self._rest_since = None
            elif self._rest_since is None:
                self._rest_since = t
            if self._rest_since is not None and t - self._rest_since >= self.rest_dwell_s - 1e-9:
                self._set_mode("stopped")
            elif t - self._settle_since >= self.settle_max_s:
                moving = [
                    self._joint_name(int(i))
                    for i in np.flatnonzero(np.abs(self._last["velocity"]) >= self.v_rest)
                ]
                if moving:
                    self._alarm(
                        f"{', '.join(moving)} still moving {self.settle_max_s:g} s after the "
                        "stop ended: reported stopped, check the drive"
                    )
                self._set_mode("stopped")

    #: servo ticks of the velocity window (10 ms at 2 kHz), whatever the chunk size
    VELOCITY_WINDOW_TICKS = 20

    def _window_velocity(self, positions: np.ndarray) -> np.ndarray:
        """Encoder velocity over the last VELOCITY_WINDOW_TICKS ticks, across chunks: the
        worker advances in chunks of a few ticks, and a window of the chunk alone would
        see the cable mode's ripple (and decide "at rest" on it)."""
        w = self.VELOCITY_WINDOW_TICKS + 1
        hist = self._pos_hist
        hist = positions[-w:].copy() if len(positions) >= w else np.vstack([hist, positions])[-w:]
        self._pos_hist = hist
        if len(hist) < 2:
            return np.zeros(6)
        return (hist[-1] - hist[0]) / ((len(hist) - 1) * self.period_s)

    def _joint_name(self, i: int) -> str:
        return f"{MANIPULATORS[i // 3]} {JOINTS[i % 3]}"

    @staticmethod
    def _trip_time(log, i: int, bit: int) -> float:
        """Simulated time of the first servo tick whose drive status shows ``bit``."""
        st = log.status.reshape(-1, 6)[:, i]
        k = int(np.argmax((st & bit) != 0))
        return float(log.t_s[k])

    def _supervise(self, log, summary: np.ndarray, finite: bool, status: np.ndarray) -> None:
        """Machine-level checks after every block of servo ticks.

        Sensor and amplifier faults brake at once (the servo cannot be trusted without
        its measurement or its torque); a following error over its bound is a
        category 1 fault stop; saturation is an alarm.  ``summary`` and ``finite`` are
        :func:`block_summary_kernel`'s of the block's log."""
        st = status.reshape(6)
        bits = int(np.bitwise_or.reduce(st))
        for bit, words in (
            (K.ST_ENC_INVALID, "encoder of {} reports an invalid frame"),
            (K.ST_ENC_STALE, "encoder of {} stopped updating (its frame counter is frozen)"),
            (K.ST_ENC_JUMP, "encoder of {} jumped between two samples by more than any motion can"),
        ):  # fmt: skip
            if bits & bit:
                i = int(np.argmax((st & bit) != 0))
                self.fault(
                    words.format(self._joint_name(i)) + ": brakes applied",
                    immediate=True,
                    at=self._trip_time(log, i, bit),
                )
                return
        if not finite:
            self.fault(
                "non-finite value in the joint measurements or the servo state: brakes applied",
                immediate=True,
            )
            return
        if bits & K.ST_CMD_INVALID:
            # the computed torque couples a manipulator's joints: its manipulator, not a joint
            i = int(np.argmax((st & K.ST_CMD_INVALID) != 0))
            self.fault(
                f"servo of the {MANIPULATORS[i // 3]} manipulator computed a torque that is "
                "not a number (a non-finite reference or servo state): brakes applied",
                immediate=True,
                at=self._trip_time(log, i, K.ST_CMD_INVALID),
            )
            return
        if bits & K.ST_AMP_FAULT:
            i = int(np.argmax((st & K.ST_AMP_FAULT) != 0))
            self.fault(
                f"amplifier of {self._joint_name(i)} reports a fault: torque off, brakes applied",
                immediate=True,
                at=self._trip_time(log, i, K.ST_AMP_FAULT),
            )
            return
        if bits & K.ST_AMP_SATURATED or self._sat_blocks.any():
            sat = (st & K.ST_AMP_SATURATED) != 0
            self._sat_blocks = np.where(sat, self._sat_blocks + 1, 0)
            for k in np.flatnonzero(self._sat_blocks == self.SATURATION_ALARM_BLOCKS).tolist():
                self._alarm(f"amplifier of {self._joint_name(k)} saturated at its peak torque")
        if self.mode == "fault" and not self._brake_after_stop:
            return  # braked: nothing follows a reference any more
        # during a fault's controlled stop the checks stand, each one then braking at once
        in_stop = self.mode == "fault"
        worst = summary[0]
        # a joint whose drive is at its torque limit and falling behind cannot follow a
        # controlled stop either: brake at once
        losing = (self._sat_blocks > 0) & (worst > 0.25 * self.fe_max)
        if losing.any():
            i = int(np.argmax(losing))
            unit, scale = ("mm", 1e3) if i % 3 == 0 else ("deg", 180 / math.pi)
            self.fault(
                f"{self._joint_name(i)} cannot follow at its torque limit (following error "
                f"{worst[i] * scale:.2f} {unit}): brakes applied",
                immediate=True,
            )
            return
        # during a fault stop the error that faulted it stands: twice its bound means the
        # stop is not being followed either
        bound = (2.0 if in_stop else 1.0) * self.fe_max
        over = worst > bound
        if over.any():
            i = int(np.argmax(over * worst / self.fe_max))
            unit, scale = ("mm", 1e3) if i % 3 == 0 else ("deg", 180 / math.pi)
            self.fault(
                f"following error on {self._joint_name(i)}: "
                f"{worst[i] * scale:.2f} {unit} exceeds {bound[i] * scale:.2f} {unit}",
                immediate=in_stop,
            )
            return
        lo = summary[1] < self.hard_lo
        hi = summary[2] > self.hard_hi
        if lo.any() or hi.any():
            i = int(np.argmax(lo | hi))
            self.fault(
                f"{self._joint_name(i)} reached its hard limit: brakes applied", immediate=True
            )

    #: consecutive saturated blocks (planner periods) before the saturation alarm
    SATURATION_ALARM_BLOCKS = 3

    # ---- magnetics -------------------------------------------------------------------------
    def _refresh_magnetics(self, force: bool = False) -> None:
        self.coupling.refresh(force)
        self.field_T = self.coupling.field_T

    # ---- snapshots and recordings ------------------------------------------------------
    def _empty_last(self) -> dict[str, np.ndarray]:
        return {
            "position": self.ref_r.copy() if hasattr(self, "ref_r") else np.zeros(6),
            "velocity": np.zeros(6),
            "following_error": np.zeros(6),
            "motor_torque": np.zeros(6),
        }

    def snapshot(self) -> dict:
        """The /state object (CONTRACT.md) as plain JSON-able values, SI."""
        joints: dict = {}
        for m, name in enumerate(MANIPULATORS):
            joints[name] = {
                j: {
                    key: float(self._last[key][3 * m + i])
                    for key in ("position", "velocity", "following_error", "motor_torque")
                }
                for i, j in enumerate(JOINTS)
            }
        b = self.field_T
        eta = None if self.eta_end is None else max(0.0, self.eta_end - self.time_s)
        return {
            "time_s": self.time_s,
            "mode": self.mode,
            "joints": joints,
            "field_T": [float(x) for x in b],
            "field_magnitude_T": float(np.linalg.norm(b)),
            "target": self.target,
            "alarms": list(self.alarms),
            "eta_s": eta,
        }

    def _record(self, log) -> None:
        # the block's log and the field as they are; recording_chunk makes the columns
        # (field_T is replaced at a refresh, never written in place)
        self._rec.append((log, self.field_T))
        ex = self._experiment
        if ex is not None and not ex["done"] and ex["motion"] is not None:
            if self.motion is not ex["motion"]:
                # its reference ended (done, or replaced by a STOP, a fault, another
                # motion): nothing more is its; an incomplete window is dropped
                ex["motion"] = None
                if ex["samples"] < ex["commanded"].size:
                    ex["chunks"] = []
                return
            ex["samples"] += log.t_s.size
            m, j = divmod(ex["index"], 3)
            ex["chunks"].append(np.stack([
                log.t_s, log.reference[:, m, j], log.position_motor[:, m, j],
                log.position_load[:, m, j], log.torque_command_Nm[:, m, j],
                log.torque_motor_Nm[:, m, j],
            ]))  # fmt: skip

    def recording_chunk(self) -> dict[str, np.ndarray]:
        """Full-rate signals since the last call (CONTRACT recording columns)."""
        if not self._rec:
            return {}
        logs = [lg for lg, _ in self._rec]
        raw = np.concatenate([lg.raw for lg in logs])
        field = np.repeat(np.array([f for _, f in self._rec]), [len(lg) for lg in logs], axis=0)
        out: dict[str, np.ndarray] = {"t_s": np.concatenate([lg.t_s for lg in logs])}
        for m, name in enumerate(MANIPULATORS):
            for i, j in enumerate(JOINTS):
                for col, ch in RECORDED_CHANNELS:
                    out[f"{name}.{j}.{col}"] = raw[:, m, i, ch]
        for a, key in enumerate(("field_x_T", "field_y_T", "field_z_T")):
            out[key] = field[:, a]
        self._rec.clear()
        return out

    # ---- internals -------------------------------------------------------------------------
    def _set_mode(self, mode: str) -> None:
        if self.mode == "fault" and mode != "ready":
            return
        if mode != "stopping":
            self._settle_since = None
            self._rest_since = None
        self.mode = mode

    def _alarm(self, text: str) -> None:
        self.alarms.append(text)
        del self.alarms[:-20]

    def clear_alarms(self) -> None:
        self.alarms.clear()
