"""Field rotation planning: from the current field to a new direction along the great circle.

Plan
----
1. The start field ``B0`` is the field at the point at the current joints.  The path
   turns its direction along the great circle to the goal direction (slerp) in steps of
   at most ``step_rad`` while its magnitude goes linearly from ``|B0|`` to the goal
   magnitude, in steps of at most ``step_rad`` relative to the weaker end (the
   waypoints between the ends aimed at least :data:`FLOOR_MARGIN` over
   ``cfg.target.min_field_during_rotation_T``: both ends are at or above it).  Each
   intermediate field is solved by :func:`twin.ik.solve` warm-started from the previous
   waypoint's joints (no restarts), so the joint path is continuous.  For nearly
   antipodal ends the great circle is a choice (:func:`_slerp`); the path ends at the
   requested direction either way.
2. Time parametrization (simple, documented for the PVT planner): all six joints move
   along the waypoint path with one path parameter ``s`` (waypoint index), so they are
   synchronized by construction.  With ``q'`` and ``q''`` the central differences of
   the waypoints in ``s``, the speed ``sdot`` at each waypoint is capped by
   ``|q'_j| sdot <= v_max_j`` and ``|q''_j| sdot^2 <= a_max_j / 2``, and ``sddot`` by
   ``|q'_j| sddot <= a_max_j / 2``; a forward and a backward pass over ``sdot^2``
   (the discretized time-optimal path parametrization, rest to rest) gives ``sdot`` at
   every waypoint and the times from ``dt = 2 ds / (sdot_i + sdot_i+1)``.  Waypoint
   velocities are ``q' sdot``.
3. The waypoints (times, positions, velocities) are what a cubic PVT planner consumes;
   :func:`sample` interpolates them the same way (cubic Hermite) at the servo rate.  If
   the cubic's velocity or acceleration exceeds a limit anywhere (its exact peaks,
   :func:`peak_ratios`, at whatever phase the servo samples it), the whole timing is
   stretched uniformly (velocity scales with 1/k, acceleration with 1/k^2) until it fits.
4. Before a turn is reported planned, its timed path is checked as it will run, with the
   field model at every servo sample: |B| at least the minimum (the start's own |B| on a
   ramp from under it, the goal's for the last segment where the IK landed it a rounding
   under), the direction within ``direction_tolerance_rad`` of the arc, the limits at the
   exact peaks.  A path whose field dips under the minimum is planned again with a larger
   margin (:data:`FLOOR_RETRIES`); otherwise it is refused with what failed.

A goal magnitude below the minimum is refused (the turning field would go down with it).
Start and goal magnitudes are compared with the minimum to :data:`FIELD_RTOL` (a pose
solved at 60 mT lands up to 7e-8 under it: that is at the minimum, not under it); a
goal the IK lands further under it (its magnitude tolerance is 5 %) is refused.
If the start field is below the minimum but has a direction (at least ``RAMP_FROM_T``,
e.g. after a jog), the path first raises it along that direction to over the minimum,
then turns; where it cannot be raised, the turn is refused (a direct move would swing
the field anywhere).  If there is no start direction to turn from (at home the two magnets cancel at
the target), the plan is the direct joint move to the goal (``arc = False``), checked
for the clearances along it (a chord between two clear poses need not be clear).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from servo.numba_cache import invalidate_on_change
from servo.pvt import LIMIT_RTOL, ZetaPhiConstraint, hermite_kernel
from twin import kinematics as _kinematics
from twin import magnetics as _magnetics
from twin.config import SuiteConfig
from twin.ik import FEASIBILITY_TOL, IKResult, clearance, solve, with_nearest_direction
from twin.kinematics import JOINTS, as_joints, pose_kernel
from twin.magnetics import field_at, field_points_kernel, kernel_arrays

ANTIPODAL_RAD = 1e-3  # ends closer than this to opposite: the circle is a free choice
ANTIPODAL_TURNS = 8
#: nearly antipodal ends define their great circle when b1's component perpendicular to
#: b0 (the sine of its angle from exact opposition) is longer than this: shorter, the
#: ends are opposite to the precision a field direction is solved to (measured on the
#: half-turn survey: 1e-9 to 1.6e-8 rad between the request and the start's field), and
#: a circle chosen by that noise made some half turns 4.8 x as long (1.13 s -> 5.41 s)
ANTIPODAL_PLANE_RAD = 1e-6
PLANE_DEFINED = 1e-9  # a cross product shorter than this has no direction
DIRECT_WAYPOINTS = 41  # circles tried about the start direction for a half turn
BOUND_PASSES = 12  # rounds of lowering waypoints' zeta until the cubic keeps the bound
OFFER_FRACTIONS = (0.95, 0.8, 0.6, 0.4)  # of a dead-ended arc, tried as shorter goals in turn
# (not the last waypoint itself: it stands at the limit that stopped the turn)
AT_LIMIT = (1e-3, math.radians(0.5), math.radians(0.5))  # "at a limit": m, rad, rad
#: a start field at least this strong, yet below the rotation's minimum, has a direction
#: to keep: the path first raises it along that direction (a straight joint move from it
#: could pass the field through zero and reverse it), T
RAMP_FROM_T = 0.01
RAMP_STEP_T = 0.004  # |B| added per waypoint of that ramp, T
RAMP_OVER = 1.05  # the ramp ends this much over the minimum (at most at the goal's |B|)
#: a start or end |B| this close (relative) under the minimum is at it: the IK's own
#: convergence (it stops at a residual of 1e-7: goals aimed at 60 mT land 1e-13 to 7e-8
#: under; review: with 1e-9 most chained 60 mT turns took the ramp, their ETA 20-90 %
#: longer)
FIELD_RTOL = 1e-6
#: a turn's waypoints between its ends, and the ramp's end, are aimed at least this much
#: (relative) over the minimum: the field of the cubic between two waypoints dips under
#: theirs (measured: up to 2.5 uT at 60 mT, 64 uT at 63 mT), and a plan must not (the
#: check before it is returned)
FLOOR_MARGIN = 2e-3
#: the margins tried in turn when a plan's field dips under the minimum all the same
FLOOR_RETRIES = (FLOOR_MARGIN, 4 * FLOOR_MARGIN, 16 * FLOOR_MARGIN)
#: a path's clearances (the magnets from the patient envelope and from each other) are
#: checked along it every this many seconds: a joint-space chord between two poses clear
#: of the envelope need not be clear itself (a direct move came 4.2 mm from it, with
#: 10 mm required)
CLEARANCE_DT_S = 0.01
#: what the cubic between two waypoints, each solved at the envelope's margin, may lose of
#: it (measured on arcs: up to 0.1 mm of the 10 mm), m
PATH_CLEARANCE_TOL_M = 0.5e-3
STRETCH_ROUNDS = 8  # uniform stretches of a timing at most (one fits, to rounding)
STRETCH_OVER = 1e-9  # a stretch goes this much (relative) past the exact fit


@dataclass(frozen=True)
class FieldPath:
    """A planned field rotation.

    Attributes
    ----------
    success : bool
        Every waypoint solved, within the limits.
    reason : str
        ``"ok"`` or what failed.
    arc : bool
        Whether the path follows the great circle (False: a direct move from a start
        field below the minimum).
    times_s : ndarray, shape (N,)
        Waypoint times from the start, s.
    joints : ndarray, shape (N, 2, 3)
        Waypoint joints (zeta m, theta rad, phi rad) of left and right.
    velocities : ndarray, shape (N, 2, 3)
        Waypoint joint velocities (m/s, rad/s); zero at both ends.
    fields_T : ndarray, shape (N, 3)
        Planned field at each waypoint, T.
    duration_s : float
        The ETA: time of the last waypoint.
    goal : IKResult
        The solve of the last waypoint (the requested field).
    reachable_direction : ndarray, shape (3,) or None
        When the arc dead-ends part way (the goal itself reachable, but not continuously
        from here): the furthest direction along the same arc that a plan from the same
        joints reaches, checked by planning it; None otherwise.
    reachable_magnitude_T : float or None
        When the goal's direction is out of reach at the requested magnitude but one of
        ``cfg.target.field_magnitude_choices_T`` below it reaches it: the largest such.
    arc_normal : ndarray, shape (3,) or None
        Unit normal of the plane the field turns in (turning from the start toward the
        goal is positive about it); None for a direct move.  For nearly antipodal ends
        the plane is a choice (:func:`_slerp`), and :func:`check_path` measures against
        it.
    """

    success: bool
    reason: str
    arc: bool
    times_s: np.ndarray
    joints: np.ndarray
    velocities: np.ndarray
    fields_T: np.ndarray
    duration_s: float
    goal: IKResult
    reachable_direction: np.ndarray | None = None
    reachable_magnitude_T: float | None = None
    arc_normal: np.ndarray | None = None


def _antipodal_frame(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to ``b0`` for nearly opposite ends: b1's component
    perpendicular to ``b0`` where it is well defined (the plane of the great circle
    through both), else one through the world x axis (or y)."""
    w = b1 - float(b1 @ b0) * b0
    nw = float(np.linalg.norm(w))
    if nw > ANTIPODAL_PLANE_RAD:
        return w / nw
    ref = np.array([1.0, 0.0, 0.0]) if abs(b0[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(b0, ref)
    return e1 / np.linalg.norm(e1)


def _antipodal_perp(b0: np.ndarray, b1: np.ndarray, turn: float) -> np.ndarray:
    """The circle's direction out of ``b0`` for nearly opposite ends: the frame of
    :func:`_antipodal_frame` turned about ``b0`` by ``turn`` (rad)."""
    e1 = _antipodal_frame(b0, b1)
    e2 = np.cross(b0, e1)
    return math.cos(turn) * e1 + math.sin(turn) * e2


def _arc_normal(b0: np.ndarray, b1: np.ndarray, turn: float = 0.0) -> np.ndarray | None:
    """Unit normal of the plane :func:`_slerp` turns in (rotating ``b0`` toward ``b1`` is
    positive about it), or None for ends that coincide."""
    c = float(np.clip(b0 @ b1, -1.0, 1.0))
    om = math.acos(c)
    if om < 1e-9:
        return None
    if math.pi - om < ANTIPODAL_RAD:
        ax = np.cross(b0, _antipodal_perp(b0, b1, turn))
    else:
        ax = np.cross(b0, b1)
    return ax / np.linalg.norm(ax)


def _slerp(b0: np.ndarray, b1: np.ndarray, n: int, turn: float = 0.0) -> np.ndarray:
    """``n + 1`` unit vectors from ``b0`` to ``b1`` along the great circle, (n+1, 3); the
    last is ``b1`` itself.

    For nearly antipodal ends (``pi - omega < ANTIPODAL_RAD``) the circle is a free
    choice: ``turn`` (rad) turns it about ``b0`` from the great circle through ``b1``
    (when b1's component perpendicular to ``b0`` is well defined,
    :data:`ANTIPODAL_PLANE_RAD`; else from the one through the world x axis, or y).
    ``turn = 0`` is then the exact great circle to ``b1``.  On any other circle ``b0``
    turned by omega misses ``b1`` by at most 2 (pi - omega) (0.11 deg); that shortfall is
    taken up linearly along the way, so the path still ends at ``b1`` (review: it ended
    at the turned end, 0.07-0.115 deg from the request, and the goal's direction error,
    solved against that end, said 0)."""
    c = float(np.clip(b0 @ b1, -1.0, 1.0))
    om = math.acos(c)
    if om < 1e-9:
        return np.repeat(b0[None], n + 1, axis=0)
    if math.pi - om < ANTIPODAL_RAD:
        perp = _antipodal_perp(b0, b1, turn)
        t = np.linspace(0.0, om, n + 1)[:, None]
        d = np.cos(t) * b0 + np.sin(t) * perp
        d = d + (t / om) * (b1 - d[-1])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
    else:
        t = np.linspace(0.0, 1.0, n + 1)[:, None]
        d = (np.sin((1 - t) * om) * b0 + np.sin(t * om) * b1) / math.sin(om)
    d[0], d[-1] = b0, b1
    return d


def off_arc(u: np.ndarray, b0: np.ndarray, b1: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Angle (rad) of each unit direction ``u`` (M, 3) out of the arc from ``b0`` to ``b1``
    in the plane of unit ``normal`` (rotating ``b0`` toward ``b1`` positive about it): out
    of the plane, or along it beyond the arc's ends, whichever is larger."""
    out_of_plane = np.abs(np.arcsin(np.clip(u @ normal, -1.0, 1.0)))
    e2 = np.cross(normal, b0)

    def along(v: np.ndarray) -> np.ndarray:  # angle from b0 about normal, [0, 2 pi)
        return np.mod(np.arctan2(v @ e2, v @ b0), 2.0 * math.pi)

    om = float(along(b1[None])[0])
    th = along(u)
    beyond = np.where(th <= om, 0.0, np.minimum(th - om, 2.0 * math.pi - th))
    return np.maximum(out_of_plane, beyond)


def _limits(cfg: SuiteConfig) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([cfg.manipulator.joints[j].limits.velocity_max for j in JOINTS] * 2)
    a = np.array([cfg.manipulator.joints[j].limits.acceleration_max for j in JOINTS] * 2)
    return v, a


def _monotone_slopes(t: np.ndarray, Q: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Limit waypoint velocities so the cubic between waypoints never overshoots them
    (Fritsch-Carlson): zero at a local extremum of a joint, and at most three times the
    adjacent secants.  Every waypoint is within the soft limits, so the interpolated
    reference is too (a joint resting against a limit over several waypoints otherwise
    overshoots it)."""
    sec = np.diff(Q, axis=0) / np.diff(t)[:, None]  # (N-1, 6)
    out = V.copy()
    for i in range(1, len(Q) - 1):
        a, b = sec[i - 1], sec[i]
        same = (a * b) > 0.0
        lim = 3.0 * np.minimum(np.abs(a), np.abs(b))
        v = np.where(
            same,
            np.sign(a) * np.minimum(np.abs(out[i]) * (np.sign(out[i]) == np.sign(a)), lim),
            0.0,
        )
        out[i] = v
    return out


def time_parametrize(
    cfg: SuiteConfig, joints: np.ndarray, servo_dt: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and velocities (N, 2, 3) of a rest-to-rest move through ``joints``
    (N >= 3, 2, 3) within the velocity and acceleration limits, all joints synchronized (see
    the module docstring for the method)."""
    Q = np.asarray(joints, dtype=float).reshape(len(joints), 6)
    n = len(Q)
    vmax, amax = _limits(cfg)
    if n < 3:
        raise ValueError(f"time_parametrize needs at least 3 waypoints; got {n}")
    d1 = np.gradient(Q, axis=0)  # q' per unit s
    d2 = np.zeros_like(Q)
    if n >= 3:
        d2[1:-1] = Q[2:] - 2 * Q[1:-1] + Q[:-2]
    eps = 1e-12
    sd_cap = np.min(vmax / (np.abs(d1) + eps), axis=1)
    sd_cap = np.minimum(sd_cap, np.sqrt(np.min(0.5 * amax / (np.abs(d2) + eps), axis=1)))
    sdd = np.min(0.5 * amax / (np.abs(d1) + eps), axis=1)
    x = np.minimum(sd_cap**2, np.inf)
    x[0] = x[-1] = 0.0
    for i in range(n - 1):  # forward: accelerate
        x[i + 1] = min(x[i + 1], x[i] + 2 * min(sdd[i], sdd[i + 1]))
    for i in range(n - 1, 0, -1):  # backward: decelerate
        x[i - 1] = min(x[i - 1], x[i] + 2 * min(sdd[i], sdd[i - 1]))
    sd = np.sqrt(np.maximum(x, 0.0))
    dt = 2.0 / np.maximum(sd[1:] + sd[:-1], 1e-12)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    V = d1 * sd[:, None]
    V[0] = V[-1] = 0.0
    V = _monotone_slopes(t, Q, V)
    # stretch uniformly until the cubic interpolation fits the limits everywhere: its
    # exact peaks (acceleration at the segment ends, velocity at the waypoints or where
    # the acceleration crosses zero), not samples of it (review: a servo grid from t = 0
    # missed the peaks at the waypoint times, up to 1.02 x a_max at other phases).  A
    # uniform stretch scales every slope and secant alike (monotonicity is kept), the
    # velocities by 1/k and the accelerations by 1/k^2, so one stretch fits up to
    # rounding; the loop re-checks after every stretch, the last one included
    del servo_dt  # the check is exact: no sampling period
    for _ in range(STRETCH_ROUNDS):
        rv, ra = peak_ratios(t, Q, V, vmax, amax)
        k = max(rv, math.sqrt(ra))
        if k <= 1.0:
            break
        k *= 1.0 + STRETCH_OVER
        t = t * k
        V = V / k
    else:
        rv, ra = peak_ratios(t, Q, V, vmax, amax)
        if max(rv, ra) > 1.0:  # never seen: each stretch fits to rounding
            raise RuntimeError(f"timing does not fit the limits: {rv:.6f} x v, {ra:.6f} x a")
    return t, V.reshape(n, 2, 3)


def peak_ratios(
    times_s: np.ndarray,
    joints: np.ndarray,
    velocities: np.ndarray,
    vmax: np.ndarray,
    amax: np.ndarray,
) -> tuple[float, float]:
    """Exact largest |qd| / v_max and |qdd| / a_max of the cubic Hermite interpolation
    (:func:`sample`'s) through PVT points, over all joints and times.

    On a segment of length h from (p0, v0) to (p1, v1) the acceleration is linear, so its
    extremes are at the ends: (6 (p1 - p0) - 2 h (2 v0 + v1)) / h^2 and
    (-6 (p1 - p0) + 2 h (v0 + 2 v1)) / h^2.  The velocity is quadratic: its extremes are at
    the ends (the waypoint velocities) or where the acceleration crosses zero inside."""
    T = np.asarray(times_s, dtype=float)
    n = len(T)
    Q = np.asarray(joints, dtype=float).reshape(n, -1)
    V = np.asarray(velocities, dtype=float).reshape(n, -1)
    rv = float(np.max(np.abs(V) / vmax))
    if n < 2:
        return rv, 0.0
    h = np.diff(T)[:, None]
    dp = np.diff(Q, axis=0)
    v0, v1 = V[:-1], V[1:]
    a0 = (6.0 * dp - 2.0 * h * (2.0 * v0 + v1)) / h**2
    a1 = (-6.0 * dp + 2.0 * h * (v0 + 2.0 * v1)) / h**2
    ra = float(np.max(np.maximum(np.abs(a0), np.abs(a1)) / amax))
    inside = a0 * a1 < 0.0  # the acceleration crosses zero inside: a velocity extreme
    if np.any(inside):
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where(inside, a0 * h / (a0 - a1), 0.0)
            vs = v0 + a0 * tau + 0.5 * (a1 - a0) / h * tau**2
        rv = max(rv, float(np.max(np.where(inside, np.abs(vs), 0.0) / vmax)))
    return rv, ra


def time_within_bound(
    cfg: SuiteConfig, joints: np.ndarray, servo_dt: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """:func:`time_parametrize`, with the interpolated reference kept under the zeta-phi
    bound (requirement (vi)) between the waypoints as well as at them.

    The waypoints solve the IK, so each is within the bound, and the IK puts zeta on it
    when it needs the field; the cubic between two waypoints on the bound can bulge past
    it (measured: up to 26 um, in 10 of 26 random plans).  Each pass samples the cubic at
    the servo rate, lowers zeta at both ends of every segment that crosses (by twice the
    crossing, doubled again each time the same waypoint is lowered again; lowering zeta
    takes the magnet away from the patient and the other magnet) and times the path
    again.  The start (the machine's pose) and the goal (the IK's
    answer) do not move.

    Returns
    -------
    t : ndarray (N,), V : ndarray (N, 2, 3), joints : ndarray (N, 2, 3)
        Times, velocities and the (adjusted) waypoints, timed together.
    excess_m : float
        The largest zeta - zeta_max(phi) the sampled reference adds to what its fixed ends
        already have (a pose settled a little past the bound, a goal on it to the IK's
        tolerance); the path keeps the bound if it is at most ``twin.ik.FEASIBILITY_TOL``,
        the waypoints' own tolerance.
    """
    Q = np.array(joints, dtype=float).reshape(len(joints), 2, 3)
    n = len(Q)
    zp = ZetaPhiConstraint(cfg.manipulator.zeta_phi_bound, i_zeta=0, i_phi=2)
    dt = cfg.servo.period_s if servo_dt is None else servo_dt
    # per manipulator: one standing past the bound does not license the other to cross it
    floor = np.maximum(0.0, np.max(zp.excess(Q[[0, -1]]), axis=0))  # (2,)
    # a waypoint lowered again doubles its next lowering: beside a fixed end on the bound
    # the bulge shrinks only in proportion (seen: 0.11 um left after 12 plain passes)
    gain = np.ones((n, 2))
    for k in range(BOUND_PASSES + 1):
        t, V = time_parametrize(cfg, Q, servo_dt)
        ts, qs, _, _ = sample(t, Q, V, dt)
        ex = zp.excess(qs) - floor  # (M, 2)
        excess = float(np.max(ex))
        # 1 nm (a thousandth of the IK's tolerance) is rounding; the last pass is timed
        # and measured like the others, and returned as it is
        if excess <= 1e-9 or k == BOUND_PASSES:
            break
        seg = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, n - 2)
        per_seg = np.zeros((n - 1, 2))
        np.maximum.at(per_seg, seg, ex)
        lower = np.zeros((n, 2))
        lower[:-1] = np.maximum(lower[:-1], per_seg)
        lower[1:] = np.maximum(lower[1:], per_seg)
        lower[0] = lower[-1] = 0.0
        hit = lower > 1e-9
        Q[:, :, 0] -= np.where(hit, gain * 2.0 * lower + 1e-7, 0.0)
        gain = np.where(hit, 2.0 * gain, gain)
    return t, V, Q, excess


def sample(
    times_s: np.ndarray, joints: np.ndarray, velocities: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cubic Hermite interpolation of PVT waypoints at period ``dt`` (the servo rate).

    Returns
    -------
    t : ndarray, shape (M,)
    q, qd, qdd : ndarray, shape (M, 2, 3)
        Position, velocity and acceleration at ``t``.
    """
    T = np.ascontiguousarray(times_s, dtype=float)
    Q = np.ascontiguousarray(joints, dtype=float).reshape(len(T), -1)
    V = np.ascontiguousarray(velocities, dtype=float).reshape(len(T), -1)
    t = np.arange(0.0, T[-1] + 0.5 * dt, dt)
    t[-1] = min(t[-1], T[-1])
    if len(T) == 1:
        z = np.zeros((len(t), 2, 3))
        return t, np.repeat(Q.reshape(1, 2, 3), len(t), axis=0), z, z.copy()
    m = len(t)
    q = np.empty((m, Q.shape[1]))
    qd = np.empty_like(q)
    qdd = np.empty_like(q)
    hermite_kernel(T, Q, V, t, q, qd, qdd)
    return t, q.reshape(m, 2, 3), qd.reshape(m, 2, 3), qdd.reshape(m, 2, 3)


def plan_rotation(
    cfg: SuiteConfig,
    current: np.ndarray | dict,
    direction,
    magnitude_T: float | None = None,
    point_m=None,
    step_rad: float = math.radians(1.0),
    *,
    offer: bool = True,
    ramp: bool = True,
) -> FieldPath:
    """Plan the field rotation from the field at ``current`` joints to ``direction``.

    Parameters
    ----------
    cfg : SuiteConfig
    current : ndarray (2, 3) or CONTRACT joints dict
    direction : array-like, shape (3,)
        Goal direction (normalized here; zero or non-finite raises ``ValueError``).
    magnitude_T : float, optional
        Goal |B| (default ``cfg.target.field_magnitude_T``).
    point_m : array-like, shape (3,), optional
        Where (default the target).
    step_rad : float
        Largest angle between consecutive waypoint fields.
    ramp : bool
        A start field below the rotation's minimum but with a direction (at least
        ``RAMP_FROM_T``) is first raised along it (False: the direct move; the ramp's own
        turn is planned so).
    offer : bool
        If the arc dead-ends part way, look for the furthest direction along it that can
        be planned from ``current`` (``reachable_direction``): the shares
        :data:`OFFER_FRACTIONS` of the way it went, each checked by a shorter plan.  If
        the goal itself is out of reach, first a weaker field of the configured choices
        in the same direction (``reachable_magnitude_T``; the direction is what steers
        the catheter), and only if none reaches it the IK's nearest feasible direction.

    Returns
    -------
    FieldPath
    """
    q_cur = as_joints(current)
    goal_direct = solve(cfg, direction, magnitude_T, point_m, current=q_cur,
                        nearest_direction=False)  # fmt: skip
    mag1, x = goal_direct.magnitude_target_T, goal_direct.point_m
    B0 = field_at(cfg, q_cur, x)
    m0 = float(np.linalg.norm(B0))
    bmin = cfg.target.min_field_during_rotation_T
    below = m0 < bmin * (1.0 - FIELD_RTOL)  # rounding under the minimum is at it
    if not goal_direct.success and offer:
        weaker = _weaker_choice(cfg, goal_direct, q_cur, step_rad)
        if weaker is not None:  # refused, nothing planned: the start alone
            return FieldPath(False, goal_direct.reason, not below, np.zeros(1), q_cur[None],
                             np.zeros((1, 2, 3)), B0[None], 0.0, goal_direct, None,
                             weaker)  # fmt: skip
        # the nearest direction at this magnitude (the IK's search, 0.2-0.7 s)
        goal_direct = with_nearest_direction(cfg, goal_direct, q_cur)
    if mag1 < bmin * (1.0 - FIELD_RTOL):
        # issue #4: the field never drops below the minimum while it turns; a goal below
        # it would take the turning field down with it
        choices = " or ".join(f"{c * 1e3:.0f}" for c in cfg.target.field_magnitude_choices_T)
        return FieldPath(
            False,
            f"a navigation field of {mag1 * 1e3:.1f} mT is below the {bmin * 1e3:.0f} mT the "
            f"field keeps while it turns: ask {choices} mT",
            not below, np.zeros(1), q_cur[None], np.zeros((1, 2, 3)), B0[None], 0.0, goal_direct,
        )  # fmt: skip
    if ramp and below and m0 >= RAMP_FROM_T and goal_direct.success:
        ramped = _ramp_then_turn(cfg, q_cur, B0, goal_direct, step_rad, offer)
        if ramped is not None:
            return ramped
        # a field with a direction the catheter follows, which cannot be raised along it
        # here: a direct joint move would swing it anywhere, through zero (review)
        return FieldPath(
            False,
            f"the field here, {m0 * 1e3:.1f} mT, cannot be raised along its direction to the "
            f"{bmin * 1e3:.0f} mT it keeps while it turns: no turn from this pose (jog the "
            "magnets to a stronger one)",
            False, np.zeros(1), q_cur[None], np.zeros((1, 2, 3)), B0[None], 0.0, goal_direct,
        )  # fmt: skip
    if below:
        # a straight joint-space line, in enough waypoints for the timing to accelerate
        u = np.linspace(0.0, 1.0, DIRECT_WAYPOINTS)[:, None, None]
        t, V, q, excess = time_within_bound(cfg, (1 - u) * q_cur + u * goal_direct.joints)
        ok, reason = goal_direct.success, "ok" if goal_direct.success else goal_direct.reason
        if ok and excess > FEASIBILITY_TOL:
            ok, reason = False, _bound_words(excess)
        if ok:
            ok, why = _clear_along(cfg, t, q, V)
            reason = reason if ok else f"the direct move from here: {why}"
        return FieldPath(
            ok,
            reason + f"; start field {m0 * 1e3:.1f} mT is below {bmin * 1e3:.0f} mT: direct move",
            False, t, q, V, np.array([field_at(cfg, qi, x) for qi in q]), float(t[-1]), goal_direct,
        )  # fmt: skip
    for margin in FLOOR_RETRIES:
        path, dipped = _turn(cfg, q_cur, B0, goal_direct, step_rad, offer, margin)
        if not dipped:
            break
    return path


def _turn(
    cfg: SuiteConfig,
    q_cur: np.ndarray,
    B0: np.ndarray,
    goal_direct: IKResult,
    step_rad: float,
    offer: bool,
    margin: float,
    head: tuple[list, list] | None = None,
) -> tuple[FieldPath, bool]:
    """The turn along the great circle from the field ``B0`` (at least the minimum, to
    :data:`FIELD_RTOL`) at ``q_cur`` to ``goal_direct``'s, its waypoints between the ends
    aimed ``margin`` (relative) over the minimum at least.  ``head``: the joints and fields
    of a ramp before it (ending at ``q_cur``), timed with it as one path, its field held
    to the start's own |B|.  Returns the path and whether it was refused only because
    its field dipped under the minimum (a larger margin may plan it)."""
    b1, mag1, x = goal_direct.direction, goal_direct.magnitude_target_T, goal_direct.point_m
    bmin = cfg.target.min_field_during_rotation_T
    m0 = float(np.linalg.norm(B0))
    b0 = B0 / m0
    om = math.acos(float(np.clip(b0 @ b1, -1.0, 1.0)))
    # steps of at most step_rad in direction and as much in |B| (relative to the weaker
    # end; a 1 deg turn changes the field vector by 1.7 %): an 80 -> 100 mT change of
    # strength alone was two waypoints 10 mT apart, and the cubic between the two distant
    # IK solutions cut into the envelope's margin, so the change was refused (review
    # 2026-12-21)
    n = max(2, math.ceil(om / step_rad), math.ceil(abs(mag1 - m0) / min(m0, mag1) / step_rad))
    mags = np.linspace(m0, mag1, n + 1)
    if om > 1e-6:  # (a turn of nothing has nothing between its ends to dip: it stays one)
        mags[1:-1] = np.maximum(mags[1:-1], bmin * (1.0 + margin))
    turns = [0.0]
    if math.pi - om < ANTIPODAL_RAD:
        turns = [2 * math.pi * k / ANTIPODAL_TURNS for k in range(ANTIPODAL_TURNS)]
    # the turn that went furthest: waypoint, its slerp, joints and fields so far, why
    furthest: tuple[int, np.ndarray, list, list, str] | None = None
    furthest_turn = 0.0
    for turn in turns:
        dirs = _slerp(b0, b1, n, turn)
        qs = [q_cur]
        fields = [B0]
        res: IKResult = goal_direct
        ok, reason = True, "ok"
        for i in range(1, n + 1):
            res = solve(cfg, dirs[i], mags[i], x, current=qs[-1], restarts=False,
                        nearest_direction=False)  # fmt: skip
            if not res.success:
                ok, reason = False, f"waypoint {i} of {n}: {res.reason}"
                if furthest is None or i - 1 > furthest[0]:
                    furthest = (i - 1, dirs, list(qs), list(fields), res.reason)
                    furthest_turn = turn
                break
            qs.append(res.joints)
            fields.append(res.field_T)
        if ok:
            break
    normal = _arc_normal(b0, b1, turn if ok else furthest_turn)
    if ok and not goal_direct.success:
        ok, reason = False, goal_direct.reason
    q = np.stack(qs)
    if not ok:
        # a failed path is reported, not timed (it may hold fewer than three waypoints)
        z = np.zeros(len(qs))
        reachable = None
        if goal_direct.success and furthest is not None:
            k, dirs_k, qs, fields, why = furthest  # report the turn that went furthest
            q, z = np.stack(qs), np.zeros(len(qs))
            reason = _dead_end_words(cfg, om, k, n, qs[-1], why)
            if offer:
                reachable = _furthest_plannable(cfg, q_cur, dirs_k, k, mag1, x, step_rad)
        return FieldPath(False, reason, True, z, q, np.zeros_like(q), np.stack(fields), 0.0, res,
                         reachable, arc_normal=normal), False  # fmt: skip
    # the floor of the field at each waypoint (a segment's is the lower of its ends'): the
    # minimum, or the start's |B| where that is a rounding under it; the goal's own |B|
    # (the IK's, within its magnitude tolerance) for the last segment; on a ramp the
    # start's |B|
    lo = np.full(n + 1, min(bmin, m0))
    m_end = float(np.linalg.norm(res.field_T))
    if m_end < bmin * (1.0 - FIELD_RTOL):
        # the IK takes a goal within its magnitude tolerance (5 %): at the workspace's edge
        # a 60 mT goal landed at 59.86 mT, and the next turn started below the floor
        # (review); the floor is a bound
        return FieldPath(
            False,
            f"the goal's field here is only {m_end * 1e3:.2f} mT, under the "
            f"{bmin * 1e3:.0f} mT the field keeps while it turns",
            True, np.zeros(len(qs)), q, np.zeros_like(q), np.stack(fields), 0.0, res,
            arc_normal=normal,
        ), False  # fmt: skip
    lo[-1] = min(bmin, m_end)
    if head is not None:
        q = np.concatenate([np.stack(head[0]), q[1:]])
        fields = list(head[1]) + fields[1:]
        lo = np.concatenate([np.full(len(head[0]) - 1, float(np.linalg.norm(head[1][0]))), lo])
    fields_T = np.stack(fields)
    t, V, q_kept, excess = time_within_bound(cfg, q)
    if excess > FEASIBILITY_TOL:
        return FieldPath(False, _bound_words(excess), True, t, q_kept, V, fields_T,
                         float(t[-1]), res, arc_normal=normal), False  # fmt: skip
    clear, why = _clear_along(cfg, t, q_kept, V)
    if not clear:
        return FieldPath(False, f"between the waypoints: {why}", True, t, q_kept, V,
                         fields_T, float(t[-1]), res, arc_normal=normal), False  # fmt: skip
    for w in np.flatnonzero(np.any(q_kept != q, axis=(1, 2))).tolist():
        fields_T[w] = field_at(cfg, q_kept[w], x)  # the lowered waypoints' (um of zeta)
    # the path as the machine runs it, with the model, before it is reported planned:
    # the field at or over its floor and on the arc at every servo sample, the limits
    # at the cubic's exact peaks (review: a turn went down to 20 mT and 24 deg off the arc
    # while it said "ok")
    failed, dipped = _verify_path(cfg, t, q_kept, V, x, lo, b0, b1, normal)
    if failed is not None:
        return FieldPath(False, f"the planned path: {failed}", True, t, q_kept, V, fields_T,
                         float(t[-1]), res, arc_normal=normal), dipped  # fmt: skip
    return FieldPath(True, reason, True, t, q_kept, V, fields_T, float(t[-1]), res,
                     arc_normal=normal), False  # fmt: skip


@njit(cache=True, nogil=True)
def _fields_kernel(Q, x, base_pos, base_rot, d3, L1, dim, pol, out):  # pragma: no cover
    """Field (T) at the point ``x`` (1, 3) for each row of joints ``Q`` (M, 2, 3), into
    ``out`` (M, 3): :func:`twin.magnetics.field_at` over many poses."""
    P = np.empty((2, 3))
    RR = np.empty((2, 3, 3))
    b = np.empty((1, 3))
    for m in range(Q.shape[0]):
        for k in range(2):
            pose_kernel(Q[m, k], base_pos[k], base_rot[k], d3, L1, P[k], RR[k])
        field_points_kernel(P, RR, dim, pol, x, b)
        out[m, 0], out[m, 1], out[m, 2] = b[0, 0], b[0, 1], b[0, 2]


def fields_along(cfg: SuiteConfig, joints: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Field (T) at ``point`` (3,) for each pose of ``joints`` (M, 2, 3): (M, 3)."""
    Q = np.ascontiguousarray(np.asarray(joints, dtype=float).reshape(-1, 2, 3))
    g, ma = kernel_arrays(cfg)
    out = np.empty((len(Q), 3))
    x = np.ascontiguousarray(np.asarray(point, dtype=float).reshape(1, 3))
    _fields_kernel(Q, x, g.base_pos, g.base_rot, g.d3, g.L1, ma.dim, ma.pol, out)
    return out


def _verify_path(
    cfg: SuiteConfig,
    t: np.ndarray,
    q: np.ndarray,
    V: np.ndarray,
    x: np.ndarray,
    lo: np.ndarray,
    b0: np.ndarray,
    b1: np.ndarray,
    normal: np.ndarray | None,
) -> tuple[str | None, bool]:
    """A timed path checked as it will run: at every servo sample |B| at least the floor
    of its segment (``lo`` per waypoint, a segment's the lower of its ends', to
    :data:`FIELD_RTOL`) and the field direction within ``direction_tolerance_rad`` of the
    arc from ``b0`` to ``b1`` (plane ``normal``); the velocity and acceleration limits at
    the cubic's exact peaks.  Returns (None, False) if it holds, else what failed and
    whether the failure was the field under its floor alone."""
    vmax, amax = _limits(cfg)
    rv, ra = peak_ratios(t, q, V, vmax, amax)
    if max(rv, ra) > 1.0 + LIMIT_RTOL:
        words = f"its timing exceeds the limits ({rv:.4f} x velocity, {ra:.4f} x acceleration)"
        return words, False
    ts, qs, _, _ = sample(t, q, V, cfg.servo.period_s)
    B = fields_along(cfg, qs, x)
    mag = np.linalg.norm(B, axis=1)
    seg = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, len(t) - 2)
    floor = np.minimum(lo[seg], lo[seg + 1]) * (1.0 - FIELD_RTOL)
    u = B / np.maximum(mag, 1e-300)[:, None]
    if normal is not None:
        off = off_arc(u, b0, b1, normal)
    else:  # no turn: the direction stays
        off = np.arccos(np.clip(u @ b0, -1.0, 1.0))
    i = int(np.argmax(off))
    if off[i] > cfg.target.direction_tolerance_rad:
        return (f"the field would leave the arc by {math.degrees(off[i]):.2f} deg at "
                f"{ts[i]:.2f} s"), False  # fmt: skip
    under = mag - floor
    i = int(np.argmin(under))
    if under[i] < 0.0:
        return (f"the field would drop to {mag[i] * 1e3:.3f} mT at {ts[i]:.2f} s, under the "
                f"{floor[i] * 1e3:.3f} mT it keeps there"), True  # fmt: skip
    return None, False


def _clear_along(cfg: SuiteConfig, t: np.ndarray, q: np.ndarray, V: np.ndarray) -> tuple[bool, str]:
    """The timed path's clearances (the magnets from the patient envelope, within
    :data:`PATH_CLEARANCE_TOL_M` of its margin, and from each other) every
    :data:`CLEARANCE_DT_S`: (True, "ok") or (False, what failed where).  The limits and
    the zeta-phi bound between waypoints are :func:`time_within_bound`'s."""
    ts, qs, _, _ = sample(t, q, V, CLEARANCE_DT_S)
    return clear_at(cfg, ts, qs)


def clear_at(cfg: SuiteConfig, ts: np.ndarray, qs: np.ndarray) -> tuple[bool, str]:
    """The clearances of the poses ``qs`` (n, 2, 3) at the times ``ts`` (n,), as a
    path's are judged (:func:`_clear_along`): (True, "ok") or (False, what failed where)."""
    margin = cfg.envelope.magnet_clearance_m - PATH_CLEARANCE_TOL_M
    for ti, qi in zip(ts, qs, strict=True):
        c = clearance(cfg, qi)
        for k, m in enumerate(("left", "right")):
            if c.envelope_m[k] < margin:
                mm = c.envelope_m[k] * 1e3
                return False, f"{m} magnet {mm:.1f} mm from the envelope at {ti:.2f} s"
        if not c.magnets_separated:
            return False, f"the magnets within their clearance of each other at {ti:.2f} s"
    return True, "ok"


def _ramp_then_turn(
    cfg: SuiteConfig,
    q_cur: np.ndarray,
    B0: np.ndarray,
    goal_direct: IKResult,
    step_rad: float,
    offer: bool,
) -> FieldPath | None:
    """From a start field weaker than the rotation's minimum but with a direction: raise
    it along that direction to over the minimum (IK waypoints, each from the last), then
    the turn from there, timed as one path.  None if the ramp does not solve (the caller
    makes the direct move)."""
    bmin = cfg.target.min_field_during_rotation_T
    mag1 = goal_direct.magnitude_target_T
    m0 = float(np.linalg.norm(B0))
    b0 = B0 / m0
    for margin in FLOOR_RETRIES:
        # a little over the minimum (at most at the goal's |B|, but strictly over the
        # minimum by the margin: review: a 60-63 mT goal aimed the ramp's end at exactly
        # 60 mT, the IK landed a rounding under it and the turn became a direct move)
        top = max(min(mag1, RAMP_OVER * bmin), bmin * (1.0 + margin))
        n = max(2, math.ceil((top - m0) / RAMP_STEP_T))
        qs, fields = [q_cur], [B0]
        for mag in np.linspace(m0, top, n + 1)[1:]:
            res = solve(cfg, b0, float(mag), goal_direct.point_m, current=qs[-1],
                        restarts=False, nearest_direction=False)  # fmt: skip
            if not res.success:
                return None
            qs.append(res.joints)
            fields.append(res.field_T)
        m_top = float(np.linalg.norm(fields[-1]))
        if m_top < bmin * (1.0 - FIELD_RTOL):  # the IK's magnitude tolerance: not a turn
            return None
        # what fails is the turn; reported from where the ramp ends
        path, dipped = _turn(cfg, qs[-1], fields[-1], goal_direct, step_rad, offer, margin,
                             head=(qs, fields))  # fmt: skip
        if not dipped:
            break
    if not path.success:
        return path
    reason = (f"ok; the start field {m0 * 1e3:.1f} mT is first raised along its direction "
              f"to {top * 1e3:.0f} mT")  # fmt: skip
    return replace(path, reason=reason)


def _dead_end_words(cfg: SuiteConfig, om: float, k: int, n: int, q: np.ndarray, why: str) -> str:
    """Why an arc stopped after ``k`` of its ``n`` steps, for the person who asked: how far
    the field turns continuously, what failed next, and which joints stand at a limit."""
    at = []
    c = clearance(cfg, q)
    for m, name in enumerate(("left", "right")):
        for j, jn in enumerate(JOINTS):
            if c.limit_margin[m, j] < AT_LIMIT[j]:
                at.append(f"{name} {jn} at its soft limit")
        if c.zeta_phi_margin_m[m] < AT_LIMIT[0]:
            at.append(f"{name} zeta on the zeta-phi bound")
    where = f"; {', '.join(at)}" if at else ""
    return (
        f"the field turns continuously only {math.degrees(om * k / n):.0f} of "
        f"{math.degrees(om):.0f} deg toward it from here (then {why}{where})"
    )


def _weaker_choice(
    cfg: SuiteConfig, goal: IKResult, q: np.ndarray, step_rad: float
) -> float | None:
    """The largest of the configured field magnitudes below the goal's whose turn to the
    goal's direction plans from ``q`` (checked by planning it: an offer must be one the
    user can then ask for), or None."""
    for m in sorted(cfg.target.field_magnitude_choices_T, reverse=True):
        if m < goal.magnitude_target_T * (1.0 - 1e-9):
            p = plan_rotation(cfg, q, goal.direction, m, goal.point_m, step_rad, offer=False)
            if p.success:
                return float(m)
    return None


def _furthest_plannable(
    cfg: SuiteConfig,
    q: np.ndarray,
    dirs: np.ndarray,
    k: int,
    mag: float,
    x: np.ndarray,
    step_rad: float,
) -> np.ndarray | None:
    """The furthest of a few directions short of waypoint ``k`` of ``dirs`` that a plan
    from ``q`` at ``mag`` reaches (a direction offered must be one the user can ask for)."""
    for frac in OFFER_FRACTIONS:
        j = int(k * frac)
        if j < 1:
            break
        if plan_rotation(cfg, q, dirs[j], mag, x, step_rad, offer=False).success:
            return dirs[j]
    return None


def _bound_words(excess_m: float) -> str:
    return f"the interpolated path would cross the zeta-phi bound by {excess_m * 1e6:.1f} um"


@dataclass(frozen=True)
class PathCheck:
    """A field path sampled at the servo rate.

    Attributes
    ----------
    t_s : ndarray, shape (M,)
    field_T : ndarray, shape (M, 3)
    min_field_T : float
        Smallest |B| over the samples.
    max_off_arc_rad : float
        Largest angle of the field direction out of the plane the path turns in
        (``FieldPath.arc_normal``; without it the ends' plane, or for opposite ends the
        one through the waypoints), or along it beyond its ends (:func:`off_arc`).
    max_velocity_ratio, max_acceleration_ratio : float
        Largest |qd| / v_max and |qdd| / a_max over joints and times: the cubic's exact
        peaks (:func:`peak_ratios`; samples miss those off their grid).
    zeta_bound_excess_m : float
        Largest zeta - zeta_max(phi) over both manipulators and the samples (<= 0: the
        zeta-phi bound of requirement (vi) holds mid-move).
    soft_limit_excess : float
        Largest distance past a soft limit over joints and samples (m or rad; <= 0: within).
    """

    t_s: np.ndarray
    field_T: np.ndarray
    min_field_T: float
    max_off_arc_rad: float
    max_velocity_ratio: float
    max_acceleration_ratio: float
    zeta_bound_excess_m: float
    soft_limit_excess: float


def check_path(cfg: SuiteConfig, path: FieldPath, dt: float | None = None) -> PathCheck:
    """Sample ``path`` at the servo period (default ``cfg.servo.period_s``) and measure
    the field and the limits along it."""
    dt = cfg.servo.period_s if dt is None else dt
    t, q, qd, qdd = sample(path.times_s, path.joints, path.velocities, dt)
    x = path.goal.point_m
    B = fields_along(cfg, q, x)
    mag = np.linalg.norm(B, axis=1)
    b0 = path.fields_T[0] / np.linalg.norm(path.fields_T[0])
    b1 = path.fields_T[-1] / np.linalg.norm(path.fields_T[-1])
    u = B / mag[:, None]
    ax = path.arc_normal
    if ax is None:  # the ends' plane, or for nearly opposite ends the waypoints' one
        ax = np.cross(b0, b1)
        if np.linalg.norm(ax) <= PLANE_DEFINED or float(b0 @ b1) < -math.cos(ANTIPODAL_RAD):
            f = path.fields_T / np.linalg.norm(path.fields_T, axis=1, keepdims=True)
            c = np.cross(b0, f)
            ax = c[int(np.argmax(np.linalg.norm(c, axis=1)))]
    off = 0.0
    if np.linalg.norm(ax) > PLANE_DEFINED:
        off = float(np.max(off_arc(u, b0, b1, ax / np.linalg.norm(ax))))
    vmax, amax = _limits(cfg)
    zp = ZetaPhiConstraint(cfg.manipulator.zeta_phi_bound, i_zeta=0, i_phi=2)
    soft = np.array([cfg.manipulator.joints[j].limits.soft for j in JOINTS])  # (3, 2)
    rv, ra = peak_ratios(path.times_s, path.joints, path.velocities, vmax, amax)
    return PathCheck(
        t,
        B,
        float(np.min(mag)),
        off,
        max(rv, float(np.max(np.abs(qd.reshape(-1, 6)) / vmax))),
        max(ra, float(np.max(np.abs(qdd.reshape(-1, 6)) / amax))),
        float(np.max(zp.excess(q))),
        float(np.max(np.maximum(soft[:, 0] - q, q - soft[:, 1]))),
    )


# numba's cache tracks this file only; the kinematics and the field are compiled into
# the field kernel
invalidate_on_change(__name__, [_kinematics.__file__, _magnetics.__file__])
