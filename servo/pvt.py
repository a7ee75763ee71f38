"""The path planner of Sec. IV: PVT points and cubic interpolation at the servo rate.

Requirements (v) and (vi) of Sec. IV are "delegated to a separate path planning
algorithm which operates at a much longer sampling period than the servo controller and
uses cubic polynomials to interpolate at the servo rate using end point position,
velocity and time values (PVT scheme)".  This module is that planner.

How a move is built
-------------------
Every move is first a *profile*: per joint, piecewise-constant acceleration (bang-coast-
bang).  Its PVT points are the exact position and velocity of the profile at

* the planner grid t_start + k T_p (``planner_period_s``, default 20 ms), and
* every instant where some joint's acceleration switches.

Between two PVT points each joint's profile is a single quadratic, and a cubic Hermite
polynomial through two samples of a quadratic *is* that quadratic.  So the interpolated
r, r_dot, r_ddot equal the profile's, and the profile's bounds hold at every servo sample
up to floating-point rounding (tolerance below), not only at the PVT points.  With PVT
points on the uniform grid alone, a switch inside an interval would make the cubic's
acceleration overshoot the bound by up to a third.

* Point-to-point (:meth:`Planner.move`): a straight line in joint space, all joints on
  one shared trapezoidal time law, so all arrive together; the law is the fastest that
  every joint's velocity_max and acceleration_max allow (the slowest joint sets it), or
  uniformly time-scaled to ``move_time``.
* The zeta-phi bound (vi), zeta <= zeta_max(phi) = z0 - drop (1 - cos phi)/(1 - cos
  phi_ref): zeta_max is concave for |phi| < pi/2, so the feasible set in (phi, zeta) is
  convex and a straight line between two feasible points never leaves it.  Every other
  profile (replans from a moving state, stops, jogs) is checked at every servo sample,
  and reshaped when it would cross (see :meth:`Planner.replan`).
* Replan (:meth:`Planner.replan`): from the current reference state (position and
  velocity continuous), each joint gets a fixed-time profile (accelerate at its
  acceleration_max to a cruise velocity, coast, decelerate) that ends at rest at the new
  goal at a common time, the smallest time every joint can meet.
* Stop (:meth:`Planner.stop`): decelerate along the current direction of motion, all joints
  in the same time, the most constrained joint at its acceleration_max (for a straight-line
  move this is along the path).
* Jog (:meth:`Planner.jog`) and sine (:meth:`Planner.sine`, analytic derivatives).

Tolerance
---------
Bounds hold to 1e-9 relative (:data:`LIMIT_RTOL`).  Sources: rounding only.  Every
acceleration switch of the profile is a PVT point (grid points within
:data:`MIN_KNOT_SPACING_S` of a switch are dropped, never the switch): a knot interval
that spans a switch is not one quadratic, and its cubic overshoots the bound by about
|a1 - a2| delta / h (the first version merged a switch delta < 1 us after a grid point
into it; a jog whose hold was shortened by bisection then gave |r_ddot| = 0.8000000017
for a_max = 0.8).  With every interval one quadratic, knots may be arbitrarily close, so
the cubic is evaluated from increments computed from the profile, never by differencing:
``Trajectory.dq`` = q1 - q0, ``Trajectory.dv`` = v1 - v0 and ``Trajectory.bend`` =
(v0 + v1) h / 2 - dq (zero for a quadratic).  Then r_ddot = dv/h + (12 u - 6) bend/h^2
has a rounding error of a few eps |a|, however short h is (the form (v1 - v0)/h + ...
from absolute samples has eps |v| / h, 2e-9 relative at h = 1 us for Phi).  The replan
solve's bisection stops at 1e-12 relative, which moves the arrival by about 1e-12 m or
rad.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from servo.config import Limits, Manipulator, ServoTiming, ZetaPhiBound

FloatArray = NDArray[np.float64]

#: Relative tolerance to which velocity and acceleration bounds hold (module docstring).
LIMIT_RTOL = 1e-9
#: Grid points closer than this to an acceleration switch are dropped (s); switches are
#: always PVT points.
MIN_KNOT_SPACING_S = 1e-6
#: Tolerance of the zeta-phi bound and the soft position limits (m or rad).
POSITION_TOL = 1e-9


# --------------------------------------------------------------------------------------
# Limits and constraints
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class JointLimits:
    """Planner limits of one joint (m for zeta, rad for theta and phi).

    Attributes
    ----------
    position_min, position_max : float
        Soft limits; goals and every planned sample stay inside.
    velocity_max : float
        |r_dot| bound, m/s or rad/s (requirement (v)).
    acceleration_max : float
        |r_ddot| bound, m/s^2 or rad/s^2 (requirement (v)).
    jog_velocity_max : float
        Largest jog velocity.
    """

    position_min: float
    position_max: float
    velocity_max: float
    acceleration_max: float
    jog_velocity_max: float

    @classmethod
    def from_config(cls, limits: Limits) -> JointLimits:
        return cls(
            position_min=limits.soft[0],
            position_max=limits.soft[1],
            velocity_max=limits.velocity_max,
            acceleration_max=limits.acceleration_max,
            jog_velocity_max=limits.jog_velocity_max,
        )


@dataclass(frozen=True)
class ZetaPhiConstraint:
    """Requirement (vi): zeta <= zeta_max(phi) for joints ``i_zeta`` and ``i_phi``.

    Notes
    -----
    zeta_max(phi) = z0 - drop (1 - cos phi) / (1 - cos phi_ref) (``ZetaPhiBound``).
    """

    bound: ZetaPhiBound
    i_zeta: int
    i_phi: int

    def zeta_max(self, phi: ArrayLike) -> FloatArray:
        b = self.bound
        c = b.drop / (1.0 - math.cos(b.phi_ref))
        return b.zeta_max_at_phi0 - c * (1.0 - np.cos(np.asarray(phi, dtype=float)))

    def excess(self, q: ArrayLike) -> FloatArray:
        """zeta - zeta_max(phi) for positions ``q`` of shape (..., n); <= 0 is feasible."""
        qq = np.asarray(q, dtype=float)
        return qq[..., self.i_zeta] - self.zeta_max(qq[..., self.i_phi])


# --------------------------------------------------------------------------------------
# Piecewise-constant-acceleration profiles (internal)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Profile:
    """Per-joint piecewise-constant acceleration from (q0, v0) at ``t[0]``.

    ``t`` shape (P + 1,) breakpoints; ``acc`` shape (P, n) acceleration in each interval.
    After ``t[-1]`` every joint is at rest.
    """

    t: FloatArray
    q0: FloatArray
    v0: FloatArray
    acc: FloatArray

    def states(self) -> tuple[FloatArray, FloatArray]:
        """Position and velocity at the breakpoints, shape (P + 1, n)."""
        h = np.diff(self.t)[:, None]
        dv = self.acc * h
        v = np.vstack([self.v0, self.v0 + np.cumsum(dv, axis=0)])
        dq = v[:-1] * h + 0.5 * self.acc * h * h
        q = np.vstack([self.q0, self.q0 + np.cumsum(dq, axis=0)])
        return q, v

    def evaluate(self, tq: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Exact position and velocity at times ``tq`` inside [t[0], t[-1]]."""
        q, v = self.states()
        i = np.clip(np.searchsorted(self.t, tq, side="right") - 1, 0, self.t.size - 2)
        dt = (tq - self.t[i])[:, None]
        a = self.acc[i]
        return q[i] + v[i] * dt + 0.5 * a * dt * dt, v[i] + a * dt


def _profile_from_phases(
    t0: float, q0: FloatArray, v0: FloatArray, phases: list[list[tuple[float, float]]]
) -> _Profile:
    """Build a profile from per-joint phase lists [(duration, acceleration), ...]."""
    n = q0.size
    cuts = {0.0}
    for ph in phases:
        s = 0.0
        for d, _ in ph:
            s += d
            cuts.add(s)
    tt = np.array(sorted(cuts))
    if tt.size == 1:
        tt = np.array([0.0, 0.0])
    mid = 0.5 * (tt[:-1] + tt[1:])
    acc = np.zeros((tt.size - 1, n))
    for j, ph in enumerate(phases):
        s = 0.0
        for d, a in ph:
            acc[(mid >= s) & (mid < s + d), j] = a
            s += d
    return _Profile(t=t0 + tt, q0=q0.astype(float), v0=v0.astype(float), acc=acc)


def _knots(t_start: float, t_end: float, breaks: FloatArray, period: float) -> FloatArray:
    """The breakpoints (all of them) plus the planner grid points not within
    MIN_KNOT_SPACING_S of a breakpoint.

    Every interval between two returned knots lies inside one profile piece.
    """
    n_grid = int(math.floor((t_end - t_start) / period + 1e-9))
    grid = t_start + period * np.arange(n_grid + 1)
    b = np.unique(np.concatenate([breaks, [t_start, t_end]]))
    b = b[(b >= t_start) & (b <= t_end)]
    gap = np.min(np.abs(grid[:, None] - b[None, :]), axis=1)
    kept = np.unique(np.concatenate([b, grid[(gap >= MIN_KNOT_SPACING_S) & (grid < t_end)]]))
    if kept.size == 1:
        kept = np.array([t_end, t_end + period])
    return kept


#: the longest move or jog hold a planner makes, s (an hour: a PVT table of that length
#: at the servo rate is already 7.2 M knots)
MAX_MOVE_S = 3600.0


def _finite_time(t: float, what: str) -> None:
    if not math.isfinite(t):
        raise ValueError(f"{what} must be a finite time, s; got {t!r}")


# --------------------------------------------------------------------------------------
# References
# --------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def hermite_kernel(T, Q, V, t, q, qd, qdd):  # pragma: no cover - compiled
    """Cubic Hermite interpolation through PVT points: times ``T`` (K,) ascending,
    positions ``Q`` and velocities ``V`` (K, D), at ascending times ``t`` (M,), into
    ``q``, ``qd``, ``qdd`` (M, D); times outside [T[0], T[-1]] extend the first or last
    cubic (callers clip).  Compiled, GIL released: the field planner's checks (in numpy,
    2.4 ms a call and three or more calls a plan) and the live twin's reference at every
    block of the loop (:class:`twin.live.PVTPath`) use it."""
    n = T.shape[0]
    i = 0
    for k in range(t.shape[0]):
        tk = t[k]
        while i < n - 2 and T[i + 1] <= tk:
            i += 1
        h = T[i + 1] - T[i]
        u = (tk - T[i]) / h
        u2 = u * u
        u3 = u2 * u
        h00, h10, h01, h11 = 2 * u3 - 3 * u2 + 1, u3 - 2 * u2 + u, -2 * u3 + 3 * u2, u3 - u2
        d00, d10, d01, d11 = 6 * u2 - 6 * u, 3 * u2 - 4 * u + 1, -6 * u2 + 6 * u, 3 * u2 - 2 * u
        e00, e10, e01, e11 = 12 * u - 6, 6 * u - 4, -12 * u + 6, 6 * u - 2
        for j in range(Q.shape[1]):
            p0, p1 = Q[i, j], Q[i + 1, j]
            v0, v1 = V[i, j] * h, V[i + 1, j] * h
            q[k, j] = h00 * p0 + h10 * v0 + h01 * p1 + h11 * v1
            qd[k, j] = (d00 * p0 + d10 * v0 + d01 * p1 + d11 * v1) / h
            qdd[k, j] = (e00 * p0 + e10 * v0 + e01 * p1 + e11 * v1) / (h * h)


class Reference(Protocol):
    """What the servo loop reads: r, r_dot, r_ddot for any times."""

    start: float
    end: float

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]: ...


class _ReferenceOps:
    """Operations every reference offers on top of ``sample`` (mixin)."""

    planner: Planner
    start: float
    end: float

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        raise NotImplementedError

    @property
    def duration(self) -> float:
        """end - start, s."""
        return self.end - self.start

    def state(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Reference position and velocity at time ``t``, each shape (n,)."""
        r, rd, _ = self.sample(np.array([t]))
        return r[0], rd[0]

    def fill(
        self,
        k0: int,
        Ts: float,
        r: FloatArray,
        r_dot: FloatArray,
        r_ddot: FloatArray,
    ) -> None:
        """Fill preallocated arrays for servo ticks k0 .. k0 + len(r) - 1 at t = k Ts.

        Parameters
        ----------
        k0 : int
            First servo tick (integer ticks: no drift of a float clock).
        Ts : float
            Servo period, s.
        r, r_dot, r_ddot : ndarray, shape (n_ticks, n_joints)
            Written in place.
        """
        t = (k0 + np.arange(r.shape[0])) * Ts
        a, b, c = self.sample(t)
        r[...] = a
        r_dot[...] = b
        r_ddot[...] = c

    def replan(self, t_now: float, goal: ArrayLike, move_time: float | None = None) -> Trajectory:
        """A new goal while moving (see :meth:`Planner.replan`)."""
        return self.planner.replan(self, t_now, goal, move_time)

    def stop(self, t_now: float) -> Trajectory:
        """Controlled stop from this reference's state at ``t_now`` (see :meth:`Planner.stop`)."""
        q, v = self.state(t_now)
        return self.planner.stop_from(t_now, q, v)

    def jog(self, t_now: float, joint: int, velocity: float, hold_s: float = 0.2) -> Trajectory:
        """Velocity jog of one joint from this reference (see :meth:`Planner.jog`)."""
        q, v = self.state(t_now)
        return self.planner.jog(t_now, q, v, joint, velocity, hold_s)


@dataclass(frozen=True, eq=False)
class Trajectory(_ReferenceOps):
    """A PVT trajectory of n joints: cubic Hermite interpolation between PVT points.

    Attributes
    ----------
    t : ndarray, shape (K,)
        Times of the PVT points, s, increasing.
    q, v : ndarray, shape (K, n)
        Position (m or rad) and velocity (m/s or rad/s) at the PVT points.
    planner : Planner
        The planner that made it (limits for replans).
    reason : str
        How it was made ("move", "replan", "replan: stop then move", ...).
    dq : ndarray, shape (K - 1, n), optional
        q[k+1] - q[k] computed from the profile without cancellation (default:
        ``np.diff(q)``).  The second derivative of the cubic needs (q[k+1] - q[k])/h^2:
        differencing absolute positions would cost eps |q| / h^2 of r_ddot.
    dv : ndarray, shape (K - 1, n), optional
        v[k+1] - v[k] from the profile (default: ``np.diff(v)``), for r_ddot = dv/h + ...
    bend : ndarray, shape (K - 1, n), optional
        (v[k] + v[k+1]) h / 2 - dq: the cubic's departure from a quadratic, 12 bend / h^3
        being its jerk (default: computed from v and dq; exactly 0 for the planner's
        intervals, each one piece of a piecewise-quadratic profile).

    Notes
    -----
    On [t_k, t_k+1], h = t_k+1 - t_k, u = (t - t_k)/h, with Hermite basis
    h00 = 2u^3 - 3u^2 + 1, h10 = u^3 - 2u^2 + u, h01 = 3u^2 - 2u^3, h11 = u^3 - u^2::

        r = h00 q_k + h h10 v_k + h01 q_k+1 + h h11 v_k+1
          = q_k + h01 dq + h (h10 v_k + h11 v_k+1)
        r_dot = v_k + u dv + 6 u (u - 1) bend / h
        r_ddot = dv / h + (12 u - 6) bend / h^2

    (dq, dv, bend as above; the forms equal the Hermite derivatives identically).
    Before t_0 the reference is (q_0, 0, 0) if v_0 = 0; after t_K-1 it is (q_K-1, 0, 0)
    (every profile ends at rest).
    """

    t: FloatArray
    q: FloatArray
    v: FloatArray
    planner: Planner = field(repr=False)
    reason: str = "move"
    dq: FloatArray | None = field(default=None, repr=False)
    dv: FloatArray | None = field(default=None, repr=False)
    bend: FloatArray | None = field(default=None, repr=False)

    def increments(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(dq, dv, bend), each shape (K - 1, n): the stored ones or their defaults."""
        dq = self.dq if self.dq is not None else np.diff(self.q, axis=0)
        dv = self.dv if self.dv is not None else np.diff(self.v, axis=0)
        if self.bend is not None:
            bend = self.bend
        else:
            h = np.diff(self.t)[:, None]
            bend = 0.5 * (self.v[:-1] + self.v[1:]) * h - dq
        return dq, dv, bend

    @property
    def start(self) -> float:  # type: ignore[override]
        return float(self.t[0])

    @property
    def end(self) -> float:  # type: ignore[override]
        return float(self.t[-1])

    @property
    def goal(self) -> FloatArray:
        """Final position, shape (n,)."""
        return self.q[-1].copy()

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """r, r_dot, r_ddot at times ``t``.

        Parameters
        ----------
        t : array_like, shape (n_t,)
            Times, s.

        Returns
        -------
        r, r_dot, r_ddot : ndarray, shape (n_t, n)
        """
        tt = np.atleast_1d(np.asarray(t, dtype=float))
        K = self.t.size
        i = np.clip(np.searchsorted(self.t, tt, side="right") - 1, 0, K - 2)
        h = (self.t[i + 1] - self.t[i])[:, None]
        u = np.clip((tt - self.t[i])[:, None] / h, 0.0, 1.0)
        q0 = self.q[i]
        v0, v1 = self.v[i], self.v[i + 1]
        dq_all, dv_all, bend_all = self.increments()
        dq, dv, bend = dq_all[i], dv_all[i], bend_all[i]
        u2 = u * u
        u3 = u2 * u
        r = q0 + (3 * u2 - 2 * u3) * dq + h * ((u3 - 2 * u2 + u) * v0 + (u3 - u2) * v1)
        rd = v0 + u * dv + 6 * u * (u - 1) * bend / h
        rdd = dv / h + (12 * u - 6) * (bend / h) / h  # not h * h: it underflows
        after = tt >= self.t[-1]
        before = tt < self.t[0]
        if np.any(after):
            r[after] = self.q[-1]
            rd[after] = 0.0
            rdd[after] = 0.0
        if np.any(before):
            r[before] = self.q[0]
            rd[before] = 0.0
            rdd[before] = 0.0
        return r, rd, rdd

    def pvt_points(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(t, q, v): the PVT points, shapes (K,), (K, n), (K, n) (copies)."""
        return self.t.copy(), self.q.copy(), self.v.copy()


@dataclass(frozen=True, eq=False)
class Sinusoid(_ReferenceOps):
    """r(t) = q0 + A sin(2 pi f (t - t0)) per joint, with analytic derivatives.

    Attributes
    ----------
    q0, amplitude : ndarray, shape (n,)
        Centre and peak amplitude per joint (0 for joints that hold).
    frequency_hz : float
    t0 : float
        Start time, s; before it the reference is (q0, 0, 0).
    cycles : float
        Requested cycles; ``end = t0 + cycles / f``.  The sine is defined beyond ``end``
        (it does not stop by itself: call :meth:`stop`).
    planner : Planner

    Notes
    -----
    CONTRACT.md's sine experiment: the reference is q0 + A sin(2 pi f t), A the peak.
    Its velocity jumps from 0 to 2 pi f A at t0; CONTRACT's tracking metrics start after
    the first cycle.
    """

    q0: FloatArray
    amplitude: FloatArray
    frequency_hz: float
    t0: float
    cycles: float
    planner: Planner = field(repr=False)

    @property
    def start(self) -> float:  # type: ignore[override]
        return self.t0

    @property
    def end(self) -> float:  # type: ignore[override]
        return self.t0 + self.cycles / self.frequency_hz

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """r, r_dot, r_ddot at times ``t``, each shape (n_t, n)."""
        tt = np.atleast_1d(np.asarray(t, dtype=float))[:, None]
        w = 2 * math.pi * self.frequency_hz
        ph = w * (tt - self.t0)
        on = tt >= self.t0
        s = np.where(on, np.sin(ph), 0.0)
        c = np.where(on, np.cos(ph), 0.0)
        return (
            self.q0 + self.amplitude * s,
            self.amplitude * w * c,
            -self.amplitude * w * w * s,
        )


# --------------------------------------------------------------------------------------
# Planner
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Planner:
    """Plans PVT trajectories for n joints within their limits (Sec. IV (v), (vi)).

    Attributes
    ----------
    limits : tuple of JointLimits, length n
    planner_period_s : float
        Spacing of the PVT grid, s (config ``servo.planner_period_s``: 20 ms).
    servo_period_s : float
        Servo period at which the zeta-phi bound is checked, s (0.5 ms).
    zeta_phi : ZetaPhiConstraint or None
    names : tuple of str
        Joint names, for messages.
    """

    limits: tuple[JointLimits, ...]
    planner_period_s: float
    servo_period_s: float
    zeta_phi: ZetaPhiConstraint | None = None
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.names:
            object.__setattr__(self, "names", tuple(f"joint{i}" for i in range(len(self.limits))))
        if len(self.names) != len(self.limits):
            raise ValueError("names and limits must have the same length")
        if self.zeta_phi is not None:
            lim = self.limits[self.zeta_phi.i_phi]
            if max(abs(lim.position_min), abs(lim.position_max)) >= math.pi / 2:
                raise ValueError(
                    "phi soft limits must lie within +-pi/2 (the zeta-phi bound is concave "
                    "there, which the straight-line moves rely on)"
                )

    @classmethod
    def from_config(
        cls, manipulator: Manipulator, timing: ServoTiming, joints: Sequence[str] | None = None
    ) -> Planner:
        """Planner for the enabled joints of a manipulator (fixture: theta, phi).

        The zeta-phi bound applies when both zeta and phi are among ``joints``.
        """
        names = tuple(
            joints
            if joints is not None
            else [j for j in ("zeta", "theta", "phi") if manipulator.joints[j].enabled]
        )
        lims = tuple(JointLimits.from_config(manipulator.joints[j].limits) for j in names)
        zp = None
        if "zeta" in names and "phi" in names:
            zp = ZetaPhiConstraint(
                manipulator.zeta_phi_bound, names.index("zeta"), names.index("phi")
            )
        return cls(lims, timing.planner_period_s, timing.period_s, zp, names)

    # -- helpers -----------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.limits)

    def _arr(self, name: str) -> FloatArray:
        return np.array([getattr(lim, name) for lim in self.limits])

    def _vec(self, x: ArrayLike, what: str) -> FloatArray:
        a = np.asarray(x, dtype=float).reshape(-1)
        if a.size != self.n or not np.all(np.isfinite(a)):
            raise ValueError(f"{what} must be {self.n} finite values; got {x!r}")
        return a

    def check_position(self, q: ArrayLike, what: str = "goal") -> None:
        """Raise ValueError naming the joint if ``q`` violates a soft limit or bound (vi)."""
        qq = self._vec(q, what)
        for j, (x, lim) in enumerate(zip(qq, self.limits, strict=True)):
            if not lim.position_min - POSITION_TOL <= x <= lim.position_max + POSITION_TOL:
                raise ValueError(
                    f"{what}.{self.names[j]} must lie within the soft limits "
                    f"[{lim.position_min}, {lim.position_max}]; got {x}"
                )
        if self.zeta_phi is not None:
            ex = float(self.zeta_phi.excess(qq))
            if ex > POSITION_TOL:
                zp = self.zeta_phi
                raise ValueError(
                    f"{what}: zeta {qq[zp.i_zeta]} exceeds the zeta-phi bound "
                    f"{float(zp.zeta_max(qq[zp.i_phi]))} at phi {qq[zp.i_phi]} (requirement (vi))"
                )

    def _to_trajectory(self, prof: _Profile, reason: str) -> Trajectory:
        t_knots = _knots(float(prof.t[0]), float(prof.t[-1]), prof.t, self.planner_period_s)
        q, v = prof.evaluate(t_knots)
        # exact increments per knot interval (each lies inside one profile piece)
        h = np.diff(t_knots)[:, None]
        mid = 0.5 * (t_knots[:-1] + t_knots[1:])
        piece = np.clip(np.searchsorted(prof.t, mid, side="right") - 1, 0, prof.acc.shape[0] - 1)
        acc = np.where((mid < prof.t[-1])[:, None], prof.acc[piece], 0.0)
        dq = v[:-1] * h + 0.5 * acc * h * h
        dv = acc * h
        v[-1] = 0.0  # every profile ends at rest; drop the 1e-16 of integration round-off
        return Trajectory(
            t=t_knots,
            q=q,
            v=v,
            planner=self,
            reason=reason,
            dq=dq,
            dv=dv,
            bend=np.zeros_like(dq),
        )

    def violations(self, ref: Trajectory) -> list[str]:
        """What a trajectory breaks: soft limits, velocity, acceleration, bound (vi).

        Checked at every servo sample k Ts in [start, end] and at every PVT point.
        """
        Ts = self.servo_period_s
        k = np.arange(math.ceil(ref.start / Ts - 1e-9), math.floor(ref.end / Ts + 1e-9) + 1)
        t = np.unique(np.concatenate([k * Ts, ref.t]))
        r, rd, rdd = ref.sample(t)
        out = []
        lo, hi = self._arr("position_min"), self._arr("position_max")
        vmax, amax = self._arr("velocity_max"), self._arr("acceleration_max")
        for j in range(self.n):
            if np.any(r[:, j] < lo[j] - POSITION_TOL) or np.any(r[:, j] > hi[j] + POSITION_TOL):
                out.append(f"{self.names[j]}: soft limit")
            if np.any(np.abs(rd[:, j]) > vmax[j] * (1 + LIMIT_RTOL) + 1e-12):
                out.append(f"{self.names[j]}: velocity_max")
            if np.any(np.abs(rdd[:, j]) > amax[j] * (1 + LIMIT_RTOL) + 1e-9):
                out.append(f"{self.names[j]}: acceleration_max")
        if self.zeta_phi is not None and np.any(self.zeta_phi.excess(r) > POSITION_TOL):
            out.append("zeta-phi bound (vi)")
        return out

    # -- moves -------------------------------------------------------------------------
    def hold(self, q: ArrayLike, t0: float = 0.0) -> Trajectory:
        """Stand still at ``q`` from ``t0`` (one planner period of PVT points)."""
        qq = self._vec(q, "q")
        T = self.planner_period_s
        z = np.zeros((2, self.n))
        return Trajectory(np.array([t0, t0 + T]), np.vstack([qq, qq]), z, self, "hold")

    def fastest_move_time(self, q0: ArrayLike, goal: ArrayLike) -> float:
        """Shortest time of the straight-line rest-to-rest move q0 -> goal, s."""
        return self._line_law(self._vec(q0, "q0"), self._vec(goal, "goal"))[2]

    def _line_law(self, q0: FloatArray, goal: FloatArray) -> tuple[float, float, float]:
        """(Ta, Tc, T) of the fastest shared trapezoid along s in [0, 1]."""
        d = np.abs(goal - q0)
        moving = d > 1e-12 * (1.0 + np.abs(q0))  # below that a joint does not move: no 1/d
        if not np.any(moving):
            return 0.0, 0.0, 0.0
        V = float(np.min(self._arr("velocity_max")[moving] / d[moving]))
        A = float(np.min(self._arr("acceleration_max")[moving] / d[moving]))
        if V * V >= A:  # triangular: peak path speed sqrt(A) <= V
            Ta = math.sqrt(1.0 / A)
            return Ta, 0.0, 2 * Ta
        Ta = V / A
        Tc = 1.0 / V - Ta
        return Ta, Tc, 2 * Ta + Tc

    def move(
        self, q0: ArrayLike, goal: ArrayLike, t0: float = 0.0, move_time: float | None = None
    ) -> Trajectory:
        """Point-to-point move from rest at ``q0`` to rest at ``goal``.

        Parameters
        ----------
        q0, goal : array_like, shape (n,)
            Start and goal positions (m or rad); both within the soft limits and the
            zeta-phi bound.
        t0 : float, optional
            Start time, s.
        move_time : float, optional
            Duration, s; at least :meth:`fastest_move_time` (default: that).

        Returns
        -------
        Trajectory
            A straight line in joint space on one trapezoidal time law: all joints start
            and arrive together; bounds hold at every servo sample.

        Raises
        ------
        ValueError
            If a position is infeasible or ``move_time`` is shorter than the limits allow.

        Notes
        -----
        With D_i = |goal_i - q0_i|, the path speed bounds are V = min v_max,i / D_i and
        A = min a_max,i / D_i; the fastest law is triangular (T = 2/sqrt(A)) when
        V^2 >= A, else trapezoidal (T = 1/V + V/A).  A longer ``move_time`` scales the
        law uniformly in time (velocities / k, accelerations / k^2, k = T/T_min).
        """
        a0 = self._vec(q0, "q0")
        g = self._vec(goal, "goal")
        self.check_position(a0, "q0")
        self.check_position(g, "goal")
        Ta, Tc, Tmin = self._line_law(a0, g)
        T = Tmin if move_time is None else float(move_time)
        _finite_time(t0, "t0")
        if move_time is not None and not (math.isfinite(T) and T <= MAX_MOVE_S):
            raise ValueError(f"move_time must be finite and at most {MAX_MOVE_S:g} s; got {T}")
        if move_time is not None and not T >= Tmin * (1 - 1e-12):
            raise ValueError(
                f"move_time must be >= {Tmin:.6g} s, the fastest the joint limits allow; got {T}"
            )
        if Tmin == 0.0:
            return self.hold(g, t0) if T == 0.0 else self._hold_for(g, t0, T)
        k = T / Tmin
        Ta, Tc = Ta * k, Tc * k
        if Tc > 0:
            Ta = 0.5 * (T - Tc)  # exact sum despite rounding
        else:
            Ta = 0.5 * T
        As = 1.0 / (Ta * (Ta + Tc))  # path acceleration so that s(T) = 1
        dq = g - a0
        phases = [[(Ta, As * dq[j]), (Tc, 0.0), (T - Ta - Tc, -As * dq[j])] for j in range(self.n)]
        prof = _profile_from_phases(t0, a0, np.zeros(self.n), phases)
        return self._to_trajectory(prof, "move")

    def _hold_for(self, q: FloatArray, t0: float, T: float) -> Trajectory:
        prof = _profile_from_phases(t0, q, np.zeros(self.n), [[(T, 0.0)]] * self.n)
        return self._to_trajectory(prof, "hold")

    # -- replanning --------------------------------------------------------------------
    def replan(
        self, ref: _ReferenceOps, t_now: float, goal: ArrayLike, move_time: float | None = None
    ) -> Trajectory:
        """Replace ``ref`` at ``t_now`` by a move to ``goal``, position and velocity continuous.

        Parameters
        ----------
        ref : Trajectory or Sinusoid
            The reference being executed.
        t_now : float
            Replan instant, s; the new trajectory starts from ref's state there.
        goal : array_like, shape (n,)
        move_time : float, optional
            Time from ``t_now`` to arrival, s; at least the fastest possible.

        Returns
        -------
        Trajectory
            ``reason`` says which shape was used.

        Notes
        -----
        Shapes tried in order, the first that keeps every bound at every servo sample
        wins:

        1. direct: each joint i accelerates at a_max,i from v0_i to a cruise velocity
           v_c,i, coasts, and decelerates at a_max,i to rest at the goal, all at the common
           time T (the smallest every joint can meet, or ``move_time``); v_c,i is the root of
           the displacement D_i(v_c), which is nondecreasing in v_c (dD/dv_c equals the
           coast time), by bisection;
        2. "stop then move": :meth:`stop_from`, then a straight line to the goal;
        3. "finish then move": finish ``ref`` (a trajectory that ends at rest), then a
           straight line from its end to the goal.

        Shapes 2 and 3 end in straight lines, safe by the convexity of the zeta-phi
        feasible set.  ``move_time`` applies to shape 1 only.
        """
        g = self._vec(goal, "goal")
        self.check_position(g, "goal")
        _finite_time(t_now, "t_now")  # a NaN here bisected for ever
        q0, v0 = ref.state(t_now)
        if np.all(v0 == 0.0):
            return _relabel(self.move(q0, g, t_now, move_time), "replan")
        direct = self._fixed_time(t_now, q0, v0, g, move_time)
        if not self.violations(direct):
            return direct
        stop = self.stop_from(t_now, q0, v0)
        if not self.violations(stop):
            line = self.move(stop.goal, g, stop.end)
            return _concat(stop, line, "replan: stop then move")
        if isinstance(ref, Trajectory) and np.all(ref.v[-1] == 0.0) and ref.end > t_now:
            rest = _tail(ref, t_now)
            line = self.move(ref.goal, g, ref.end)
            return _concat(rest, line, "replan: finish then move")
        raise ValueError("no replan keeps the limits and the zeta-phi bound; stop first")

    def _fixed_time(
        self,
        t0: float,
        q0: FloatArray,
        v0: FloatArray,
        goal: FloatArray,
        move_time: float | None,
    ) -> Trajectory:
        amax = self._arr("acceleration_max")
        vmax = self._arr("velocity_max")
        v0c = np.clip(v0, -vmax, vmax)
        D = goal - q0
        Tmin = max(_min_time(D[j], v0c[j], amax[j], vmax[j]) for j in range(self.n))
        T = Tmin if move_time is None else float(move_time)
        if move_time is not None and not T >= Tmin * (1 - 1e-12):
            raise ValueError(
                f"move_time must be >= {Tmin:.6g} s, the fastest the joint limits allow; got {T}"
            )
        phases = []
        for j in range(self.n):
            vc = _cruise(D[j], v0c[j], amax[j], vmax[j], T)
            t1 = abs(vc - v0c[j]) / amax[j]
            t3 = abs(vc) / amax[j]
            t2 = max(T - t1 - t3, 0.0)
            phases.append(
                [
                    (t1, math.copysign(amax[j], vc - v0c[j])),
                    (t2, 0.0),
                    (T - t1 - t2, -math.copysign(amax[j], vc)),
                ]
            )
        prof = _profile_from_phases(t0, q0, v0c, phases)
        return self._to_trajectory(prof, "replan")

    def stop_from(
        self, t0: float, q0: ArrayLike, v0: ArrayLike, mode: Literal["path", "fastest"] = "path"
    ) -> Trajectory:
        """Controlled stop from position ``q0`` and velocity ``v0`` at ``t0``.

        Parameters
        ----------
        mode : {"path", "fastest"}
            "path": every joint decelerates uniformly to rest in the same time
            T_s = max_i |v0_i| / a_max,i (the most constrained joint at its a_max; the
            path is the tangent line, i.e. along a straight-line move).  "fastest": each
            joint at its own a_max (shortest stop per joint).  In "path" mode, if the
            tangent line would cross the zeta-phi bound, the "fastest" stop is used.

        Returns
        -------
        Trajectory
            ``reason`` "stop" or "stop (fastest)".  A stop never raises; check
            :meth:`violations` if the state was already heading across a bound.
        """
        q = self._vec(q0, "q0")
        v = self._vec(v0, "v0")
        amax = self._arr("acceleration_max")
        if np.all(v == 0.0):
            return self.hold(q, t0)
        if mode == "path":
            Ts = float(np.max(np.abs(v) / amax))
            phases = [[(Ts, -v[j] / Ts)] for j in range(self.n)]
            tr = self._to_trajectory(_profile_from_phases(t0, q, v, phases), "stop")
            if "zeta-phi bound (vi)" not in self.violations(tr):
                return tr
        phases = [[(abs(v[j]) / amax[j], -math.copysign(amax[j], v[j]))] for j in range(self.n)]
        return self._to_trajectory(_profile_from_phases(t0, q, v, phases), "stop (fastest)")

    def jog(
        self,
        t0: float,
        q0: ArrayLike,
        v0: ArrayLike,
        joint: int,
        velocity: float,
        hold_s: float = 0.2,
    ) -> Trajectory:
        """Velocity jog of ``joint`` for ``hold_s`` seconds, then a stop at a_max.

        The jogged joint accelerates at its a_max to ``velocity`` (clipped to its
        jog_velocity_max), holds it until t0 + hold_s, and stops at a_max; the others stop
        at their a_max.  The hold is shortened (bisection) so the jog ends inside the soft
        limits and never crosses the zeta-phi bound; at worst the jog is a stop.
        """
        q = self._vec(q0, "q0")
        v = self._vec(v0, "v0")
        _finite_time(t0, "t0")
        if not (isinstance(joint, int | np.integer) and 0 <= joint < self.n):
            raise ValueError(f"joint must be an index 0..{self.n - 1}; got {joint!r}")
        if not (math.isfinite(hold_s) and 0.0 <= hold_s <= MAX_MOVE_S):
            raise ValueError(f"hold_s must be finite, 0..{MAX_MOVE_S:g} s; got {hold_s!r}")
        if not math.isfinite(velocity):
            raise ValueError(f"velocity must be finite; got {velocity!r}")
        lim = self.limits[joint]
        amax = self._arr("acceleration_max")
        vj = float(np.clip(velocity, -lim.jog_velocity_max, lim.jog_velocity_max))

        def build(hold: float, target: float) -> Trajectory:
            phases = [[(abs(v[i]) / amax[i], -math.copysign(amax[i], v[i]))] for i in range(self.n)]
            t1 = abs(target - v[joint]) / amax[joint]
            coast = max(hold - t1, 0.0)
            phases[joint] = [
                (t1, math.copysign(amax[joint], target - v[joint])),
                (coast, 0.0),
                (abs(target) / amax[joint], -math.copysign(amax[joint], target)),
            ]
            return self._to_trajectory(_profile_from_phases(t0, q, v, phases), "jog")

        tr = build(hold_s, vj)
        if not self.violations(tr):
            return tr
        lo, hi = 0.0, hold_s
        if self.violations(build(0.0, vj)):
            return _relabel(self.stop_from(t0, q, v, "fastest"), "jog refused: stop")
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if self.violations(build(mid, vj)):
                hi = mid
            else:
                lo = mid
        return _relabel(build(lo, vj), "jog (shortened at a limit)")

    def sine(
        self,
        q0: ArrayLike,
        amplitude: ArrayLike,
        frequency_hz: float,
        t0: float = 0.0,
        cycles: float = 3.0,
    ) -> Sinusoid:
        """The sine reference q0 + A sin(2 pi f (t - t0)), checked against the limits.

        Raises
        ------
        ValueError
            If A 2 pi f exceeds velocity_max, A (2 pi f)^2 exceeds acceleration_max,
            q0 +- A leaves the soft limits, or a servo sample crosses the zeta-phi bound.
        """
        c = self._vec(q0, "q0")
        A = np.abs(self._vec(amplitude, "amplitude"))
        if not frequency_hz > 0 or not cycles > 0:
            raise ValueError(f"frequency and cycles must be > 0; got {frequency_hz}, {cycles}")
        w = 2 * math.pi * frequency_hz
        for j, lim in enumerate(self.limits):
            if A[j] * w > lim.velocity_max * (1 + LIMIT_RTOL):
                raise ValueError(
                    f"sine on {self.names[j]}: peak velocity {A[j] * w:.6g} exceeds "
                    f"velocity_max {lim.velocity_max}"
                )
            if A[j] * w * w > lim.acceleration_max * (1 + LIMIT_RTOL):
                raise ValueError(
                    f"sine on {self.names[j]}: peak acceleration {A[j] * w * w:.6g} exceeds "
                    f"acceleration_max {lim.acceleration_max}"
                )
        self.check_position(c + A, "q0 + amplitude")
        self.check_position(c - A, "q0 - amplitude")
        s = Sinusoid(c, A, float(frequency_hz), float(t0), float(cycles), self)
        if self.zeta_phi is not None:
            tt = t0 + np.arange(0.0, 1.0 / frequency_hz, self.servo_period_s)
            if np.any(self.zeta_phi.excess(s.sample(tt)[0]) > POSITION_TOL):
                raise ValueError("sine crosses the zeta-phi bound (requirement (vi))")
        return s


# --------------------------------------------------------------------------------------
# Per-joint fixed-time solve (replan) and trajectory surgery
# --------------------------------------------------------------------------------------
def _cruise_bounds(v0: float, a: float, vmax: float, T: float) -> tuple[float, float] | None:
    if a * T < abs(v0) * (1 - 1e-12):
        return None
    lo = max(-vmax, (v0 - a * T) / 2)
    hi = min(vmax, (v0 + a * T) / 2)
    return (lo, hi) if lo <= hi else None


def _displacement(vc: float, v0: float, a: float, T: float) -> float:
    t1 = abs(vc - v0) / a
    t3 = abs(vc) / a
    t2 = max(T - t1 - t3, 0.0)
    return 0.5 * (v0 + vc) * t1 + vc * t2 + 0.5 * vc * t3


def _reachable(D: float, v0: float, a: float, vmax: float, T: float) -> bool:
    b = _cruise_bounds(v0, a, vmax, T)
    if b is None:
        return False
    tol = 1e-12 * max(1.0, abs(D))
    return _displacement(b[0], v0, a, T) - tol <= D <= _displacement(b[1], v0, a, T) + tol


def _min_time(D: float, v0: float, a: float, vmax: float) -> float:
    """Smallest T at which a rest arrival after displacement D is possible."""
    lo = abs(v0) / a
    if _reachable(D, v0, a, vmax, lo):
        return lo
    hi = max(lo, 1e-3)
    while not _reachable(D, v0, a, vmax, hi):
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _reachable(D, v0, a, vmax, mid):
            hi = mid
        else:
            lo = mid
        if hi - lo <= 1e-13 * hi:
            break
    return hi


def _cruise(D: float, v0: float, a: float, vmax: float, T: float) -> float:
    """Cruise velocity v_c with displacement D in time T (bisection; D nondecreasing in v_c)."""
    b = _cruise_bounds(v0, a, vmax, T)
    assert b is not None
    lo, hi = b
    if D <= _displacement(lo, v0, a, T):
        return lo
    if D >= _displacement(hi, v0, a, T):
        return hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _displacement(mid, v0, a, T) < D:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * max(1.0, abs(hi)):
            break
    return 0.5 * (lo + hi)


def _relabel(tr: Trajectory, reason: str) -> Trajectory:
    return Trajectory(tr.t, tr.q, tr.v, tr.planner, reason, tr.dq, tr.dv, tr.bend)


def _tail(tr: Trajectory, t_now: float) -> Trajectory:
    """The part of ``tr`` after ``t_now`` with a PVT point at ``t_now``.

    The first interval is the rest of the cubic through ``t_now``, split at u without
    differencing absolute samples: dq' = dq (1 - h01(u)) - h (h10(u) v0 + h11(u) v1),
    dv' = (1 - u)(dv + 6 u bend / h), bend' = bend (1 - u)^3 (the jerk is unchanged).
    """
    q0, v0 = tr.state(t_now)
    keep = tr.t > t_now
    first = int(np.argmax(keep))  # index of the first knot after t_now
    dq, dv, bend = tr.increments()
    i = max(first - 1, 0)
    h = tr.t[first] - tr.t[i]
    u = float(np.clip((t_now - tr.t[i]) / h, 0.0, 1.0))
    vi, vn = tr.v[i], tr.v[first]
    dq0 = dq[i] * (1 - (3 * u * u - 2 * u**3)) - h * (
        (u**3 - 2 * u * u + u) * vi + (u**3 - u * u) * vn
    )
    dv0 = (1 - u) * (dv[i] + 6 * u * bend[i] / h)
    bend0 = bend[i] * (1 - u) ** 3
    return Trajectory(
        np.concatenate([[t_now], tr.t[keep]]),
        np.vstack([q0, tr.q[keep]]),
        np.vstack([v0, tr.v[keep]]),
        tr.planner,
        tr.reason,
        np.vstack([dq0, dq[first:]]),
        np.vstack([dv0, dv[first:]]),
        np.vstack([bend0, bend[first:]]),
    )


def _concat(a: Trajectory, b: Trajectory, reason: str) -> Trajectory:
    """``a`` then ``b`` (b starts where a ends)."""
    da, db = a.increments(), b.increments()
    return Trajectory(
        np.concatenate([a.t, b.t[1:]]),
        np.vstack([a.q, b.q[1:]]),
        np.vstack([a.v, b.v[1:]]),
        a.planner,
        reason,
        *(np.vstack([x, y]) for x, y in zip(da, db, strict=True)),
    )
