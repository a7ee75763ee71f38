"""Estimators of the paper's Sec. III: gain, compliance, frequency response, stiction, friction.

Every function here reads signals only (time, positions, torques) and the few data-sheet
constants a service engineer has on paper: a motor's rated torque and speed, a drive's
gear ratio (motor rad per joint unit), the inertia of a test disk.  None of them reads a
twin's configuration, so they work the same on a simulated run (:mod:`servo.id_experiments`)
and on a log recorded from a real drive (:func:`read_recording_csv`).

Conventions: SI throughout; "motor" quantities are at the motor shaft (rad, rad/s, N·m);
percentages (``*_pct``) are of the motor's rated torque.  Results are frozen dataclasses;
estimators report (``ok``, ``reason``) rather than raise on data they cannot use.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

JOINTS = ("zeta", "theta", "phi")
CSV_SIGNALS = (
    "reference",
    "position_motor",
    "position_load",
    "torque_command_Nm",
    "torque_motor_Nm",
)
CSV_FIELD = ("field_x_T", "field_y_T", "field_z_T")


# --------------------------------------------------------------------------------------
# Differentiation
# --------------------------------------------------------------------------------------
def algebraic_kernel(
    order: int, half_width: int, alpha: float = 1.0, beta: float = 1.0, degree: int | None = None
) -> FloatArray:
    """Convolution weights of the central algebraic (Jacobi) differentiator.

    Parameters
    ----------
    order : int
        Derivative order (1 velocity, 2 acceleration).
    half_width : int
        Samples on each side of the estimation point (window ``2 half_width + 1``).
    alpha, beta : float
        Jacobi weight exponents: the estimate is the ``order``-th derivative, at the
        window centre, of the polynomial fitted by least squares with the weight
        ``(1 - tau)**alpha (1 + tau)**beta`` over ``tau`` in [-1, 1].
    degree : int, optional
        Degree of the local polynomial (default ``order + 1``).

    Returns
    -------
    h : ndarray, shape (2 half_width + 1,)
        Weights in samples; the derivative at sample ``i`` is
        ``sum_k h[k] x[i - half_width + k] / dt**order``.

    Notes
    -----
    This is the generalized-derivative ("algebraic") differentiator of Mboup, Join and
    Fliess in its central, non-causal form: the algebraic estimate of a derivative with
    Jacobi parameters (alpha, beta) equals the derivative of the Jacobi-weighted least-squares
    polynomial approximation.  With alpha = beta = 0 it is the Savitzky-Golay filter.  Noise
    is averaged over the whole window, where central differences amplify it by
    ``1/dt**order`` (paper Sec. III, ref. [6]).
    """
    if half_width < order:
        raise ValueError(f"half_width must be >= order; got {half_width} < {order}")
    deg = order + 1 if degree is None else degree
    k = np.arange(-half_width, half_width + 1, dtype=float)
    tau = k / (half_width + 1)
    w = (1.0 - tau) ** alpha * (1.0 + tau) ** beta
    V = np.vander(k, deg + 1, increasing=True)  # columns k**0 .. k**deg (sample units)
    A = V.T @ (w[:, None] * V)
    # coefficient c_order of the fit gives x^(order)(0) = order! c_order
    e = np.zeros(deg + 1)
    e[order] = math.factorial(order)
    coef_rows = np.linalg.solve(A, e)
    return (V @ coef_rows) * w


def algebraic_derivative(
    x: ArrayLike,
    dt: float,
    order: int = 2,
    window_s: float = 0.02,
    alpha: float = 1.0,
    beta: float = 1.0,
) -> FloatArray:
    """Derivative of a sampled signal by the central algebraic differentiator.

    Parameters
    ----------
    x : array_like, shape (n,)
        Samples at the constant period ``dt`` (s), e.g. a quantized encoder angle (rad).
    dt : float
        Sampling period, s.
    order : int
        1 for velocity, 2 for acceleration.
    window_s : float
        Window length, s (the estimate is smoothed over it).
    alpha, beta : float
        Jacobi weight exponents (see :func:`algebraic_kernel`).

    Returns
    -------
    d : ndarray, shape (n,)
        The derivative (units of x per s**order); NaN within half a window of the ends.
    """
    x = np.asarray(x, dtype=float)
    hw = max(order, int(round(0.5 * window_s / dt)))
    h = algebraic_kernel(order, hw, alpha, beta)
    out = np.full(x.shape, np.nan)
    if x.size > 2 * hw:
        out[hw:-hw] = np.correlate(x, h, mode="valid") / dt**order
    return out


def central_difference(x: ArrayLike, dt: float, order: int = 2) -> FloatArray:
    """Central finite differences (first or second derivative); NaN at the ends."""
    x = np.asarray(x, dtype=float)
    out = np.full(x.shape, np.nan)
    if order == 1:
        out[1:-1] = (x[2:] - x[:-2]) / (2 * dt)
    elif order == 2:
        out[1:-1] = (x[2:] - 2 * x[1:-1] + x[:-2]) / dt**2
    else:
        raise ValueError(f"order must be 1 or 2; got {order}")
    return out


# --------------------------------------------------------------------------------------
# Gain (Sec. III: inertia disk, constant accelerations)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GainResult:
    """Amplifier-motor gain: delivered / commanded torque as a function of |command|.

    ``torque_command_Nm`` and ``ratio`` are one point per constant-acceleration segment,
    sorted by |commanded torque|; ``table_torque_Nm``/``table_ratio`` the same resampled on
    a requested grid (for a config's gain table).
    """

    torque_command_Nm: tuple[float, ...]
    ratio: tuple[float, ...]
    table_torque_Nm: tuple[float, ...]
    table_ratio: tuple[float, ...]
    ok: bool = True
    reason: str = ""


def estimate_gain(
    t: ArrayLike,
    angle_motor_rad: ArrayLike,
    torque_command_Nm: ArrayLike,
    inertia_kg_m2: float,
    grid_Nm: Sequence[float] | None = None,
    window_s: float = 0.02,
    min_torque_Nm: float = 0.2,
    min_segment_s: float = 0.05,
) -> GainResult:
    """Gain table from a disk test: delivered torque = inertia x measured acceleration.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times, s (constant period).
    angle_motor_rad : array_like, shape (n,)
        Motor encoder angle, rad.
    torque_command_Nm : array_like, shape (n,)
        Torque commanded to the amplifier, N·m.
    inertia_kg_m2 : float
        Rotor plus disk inertia, kg·m² (the rotor from the motor's data sheet, the disk
        from its drawing: test equipment, not a machine parameter).
    grid_Nm : sequence of float, optional
        |Command| values at which to report the table (default: the measured points).
    window_s : float
        Window of the algebraic differentiator, s.
    min_torque_Nm, min_segment_s : float
        Segments with smaller |command| or shorter plateaus are ignored.

    Notes
    -----
    Segments are runs of constant sign and nearly constant command (a constant-acceleration
    profile under closed-loop control).  Each gives ``ratio = J median(a) / median(u)``
    over its interior (half a window in from each end).
    """
    t = np.asarray(t, float)
    th = np.asarray(angle_motor_rad, float)
    u = np.asarray(torque_command_Nm, float)
    dt = float(np.median(np.diff(t)))
    acc = algebraic_derivative(th, dt, 2, window_s)
    # plateaus: sign of command constant and acceleration estimate finite
    su = np.sign(u)
    edges = np.flatnonzero(np.diff(su) != 0) + 1
    bounds = np.concatenate([[0], edges, [u.size]])
    pad = int(math.ceil(window_s / dt))
    pts: list[tuple[float, float]] = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=False):
        a2, b2 = a + pad, b - pad
        if (b2 - a2) * dt < min_segment_s:
            continue
        uu = u[a2:b2]
        aa = acc[a2:b2]
        good = np.isfinite(aa)
        if good.sum() < 10:
            continue
        um = float(np.median(uu[good]))
        if abs(um) < min_torque_Nm:
            continue
        pts.append((abs(um), inertia_kg_m2 * float(np.median(aa[good])) / um))
    if not pts:
        return GainResult((), (), (), (), ok=False, reason="no constant-acceleration segments")
    pts.sort()
    # merge the +/- segments of one level
    tq = np.array([p[0] for p in pts])
    rt = np.array([p[1] for p in pts])
    levels: list[tuple[float, float]] = []
    i = 0
    while i < tq.size:
        j = i
        while j + 1 < tq.size and tq[j + 1] < tq[i] * 1.03 + 1e-3:
            j += 1
        levels.append((float(np.mean(tq[i : j + 1])), float(np.mean(rt[i : j + 1]))))
        i = j + 1
    lt = np.array([x[0] for x in levels])
    lr = np.array([x[1] for x in levels])
    grid = lt if grid_Nm is None else np.asarray(grid_Nm, float)
    tr = np.interp(grid, lt, lr)
    return GainResult(
        tuple(lt.tolist()), tuple(lr.tolist()), tuple(grid.tolist()), tuple(tr.tolist())
    )


# --------------------------------------------------------------------------------------
# Compliance (Sec. III: load locked, torque steps)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ComplianceResult:
    """Motor-shaft rotation per N·m of motor torque with the load locked.

    ``torque_Nm`` and ``angle_motor_rad`` are the settled plateau values (one per step);
    ``residual_rms_deg`` the rms deviation from the fitted line.
    """

    compliance_deg_per_Nm: float
    offset_deg: float
    residual_rms_deg: float
    torque_Nm: tuple[float, ...]
    angle_motor_deg: tuple[float, ...]
    ok: bool = True
    reason: str = ""


def plateaus(x: ArrayLike, tol: float) -> list[tuple[int, int]]:
    """Index ranges [a, b) where ``x`` stays within ``tol`` of its first value."""
    x = np.asarray(x, float)
    out = []
    a = 0
    for i in range(1, x.size + 1):
        if i == x.size or abs(x[i] - x[a]) > tol:
            out.append((a, i))
            a = i
    return out


def estimate_compliance(
    t: ArrayLike, angle_motor_rad: ArrayLike, torque_Nm: ArrayLike, settle_fraction: float = 0.5
) -> ComplianceResult:
    """Compliance from a static loading test: a line through the settled (torque, angle).

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times, s.
    angle_motor_rad : array_like, shape (n,)
        Motor shaft angle, rad (encoder).
    torque_Nm : array_like, shape (n,)
        Motor torque, N·m, raised (and lowered) in steps.
    settle_fraction : float
        The last fraction of each step that is averaged (the rest is the transient).

    Notes
    -----
    Up and down branches are both fitted: friction holds the shaft a little short of the
    spring's rest angle on either branch, and a symmetric staircase (up, then down) makes
    that offset cancel in the slope.
    """
    tq = np.asarray(torque_Nm, float)
    th = np.asarray(angle_motor_rad, float)
    span = float(np.ptp(tq)) if tq.size else 0.0
    steps = [(a, b) for a, b in plateaus(tq, 1e-3 * max(span, 1e-9)) if b - a >= 10]
    if len(steps) < 3:
        return ComplianceResult(
            math.nan, math.nan, math.nan, (), (), ok=False, reason="fewer than 3 torque steps"
        )
    T = []
    A = []
    for a, b in steps:
        a2 = a + int((b - a) * (1 - settle_fraction))
        T.append(float(np.mean(tq[a2:b])))
        A.append(float(np.mean(th[a2:b])))
    Ta = np.array(T)
    Aa = np.rad2deg(np.array(A))
    slope, off = np.polyfit(Ta, Aa, 1)
    res = Aa - (slope * Ta + off)
    return ComplianceResult(
        float(slope), float(off), float(np.sqrt(np.mean(res**2))), tuple(T), tuple(Aa.tolist())
    )


# --------------------------------------------------------------------------------------
# Frequency response (Sec. III: small sine on a ramp, Fig. 4)
# --------------------------------------------------------------------------------------
def fourier_at(
    t: ArrayLike, x: ArrayLike, f_hz: float, trend_degree: int = 5
) -> complex | NDArray[np.complex128]:
    """Complex amplitude of ``x`` at ``f_hz``: the least-squares fit ``Re(X e^{j w t})``
    after removing a polynomial trend (the ramp and slow disturbances).

    ``x`` may be shape (n,) or (n, k) (k signals fitted at once, k amplitudes returned).
    """
    t = np.asarray(t, float)
    x = np.asarray(x, float)
    tc = (t - t.mean()) / max(float(np.ptp(t)) / 2, 1e-12)
    w = 2 * math.pi * f_hz
    B = np.empty((t.size, trend_degree + 3))
    B[:, : trend_degree + 1] = np.polynomial.legendre.legvander(tc, trend_degree)
    B[:, -2] = np.cos(w * t)
    B[:, -1] = -np.sin(w * t)
    c = np.linalg.solve(B.T @ B, B.T @ x)
    z = c[-2] + 1j * c[-1]
    return complex(z) if np.ndim(z) == 0 else np.asarray(z)


@dataclass(frozen=True)
class FrequencyResponse:
    """Measured closed-loop response (reference to measured position) over a sweep.

    ``magnitude_db`` and ``phase_deg`` per ``frequency_hz``; ``bandwidth_hz`` where the
    magnitude first falls 3 dB below its low-frequency value; ``resonance_hz`` the cable
    mode: the peak of the loop's deviation from the nominal springless loop (see
    :func:`estimate_frequency_response`), or of the magnitude itself above the bandwidth
    when no nominal is given; ``peak_db`` the closed loop's own peak near it (within
    :data:`PEAK_BAND` of it), at ``peak_hz``.
    """

    frequency_hz: tuple[float, ...]
    magnitude_db: tuple[float, ...]
    phase_deg: tuple[float, ...]
    bandwidth_hz: float
    resonance_hz: float
    peak_db: float
    nominal_magnitude_db: tuple[float, ...] = ()
    nominal_phase_deg: tuple[float, ...] = ()
    ok: bool = True
    reason: str = ""
    #: where the closed loop peaks near the resonance (``peak_db`` is its height)
    peak_hz: float = math.nan


#: where the closed-loop peak is looked for, as multiples of the resonance
PEAK_BAND = (0.7, 1.3)


def response_point(
    t: ArrayLike, reference: ArrayLike, measured: ArrayLike, f_hz: float, trend_degree: int = 5
) -> complex:
    """Y(f) / R(f) from one run (both signals detrended by the same polynomial)."""
    z = np.asarray(fourier_at(t, np.column_stack([reference, measured]), f_hz, trend_degree))
    return complex(z[1] / z[0])


def bandwidth_hz(freq: ArrayLike, mag_db: ArrayLike, drop_db: float = -3.0) -> float:
    """First frequency where the magnitude falls ``drop_db`` below its low-frequency value
    (the first point), interpolated linearly in log frequency."""
    f = np.asarray(freq, float)
    m = np.asarray(mag_db, float)
    ref = m[0]
    below = np.flatnonzero(m < ref + drop_db)
    if below.size == 0 or below[0] == 0:
        return math.nan
    i = below[0]
    lf0, lf1 = math.log(f[i - 1]), math.log(f[i])
    y0, y1 = m[i - 1] - ref - drop_db, m[i] - ref - drop_db
    return float(math.exp(lf0 + (lf1 - lf0) * y0 / (y0 - y1)))


def _parabolic_peak(f: FloatArray, y: FloatArray) -> tuple[float, float]:
    i = int(np.argmax(y))
    if 0 < i < f.size - 1:
        x = np.log(f[i - 1 : i + 2])
        c = np.polyfit(x, y[i - 1 : i + 2], 2)
        if c[0] < 0:
            xp = -c[1] / (2 * c[0])
            if x[0] <= xp <= x[2]:
                return float(math.exp(xp)), float(np.polyval(c, xp))
    return float(f[i]), float(y[i])


def estimate_frequency_response(
    freq_hz: ArrayLike,
    response: ArrayLike,
    nominal: ArrayLike | None = None,
    min_resonance_hz: float | None = None,
) -> FrequencyResponse:
    """Bandwidth and resonance from a measured closed-loop response.

    Parameters
    ----------
    freq_hz : array_like, shape (k,)
        Sweep frequencies, Hz, increasing.
    response : array_like of complex, shape (k,)
        Measured Y/R at each frequency (:func:`response_point`).
    nominal : array_like of complex, shape (k,), optional
        The nominal closed loop T_n at the same frequencies (springless plant and the
        controller as designed, :func:`nominal_closed_loop`).
    min_resonance_hz : float, optional
        Search the resonance above this frequency (default: the bandwidth).

    Notes
    -----
    With a nominal, the measured loop gain is ``L = T / (1 - T)`` and the plant's deviation
    from the springless model is ``F = L / L_n``: for a two-mass drive measured at the
    motor, ``F = (1 + s^2/w_z^2) / (1 + s^2/w_p^2)`` (damping aside), whose peak is the
    cable mode w_p independent of the controller.  The closed-loop peak of Fig. 4 lies a
    few Hz off w_p because the loop shifts it (the paper's 50 Hz against 54 Hz).
    """
    f = np.asarray(freq_hz, float)
    H = np.asarray(response, complex)
    mag = 20 * np.log10(np.abs(H))
    ph = np.rad2deg(np.unwrap(np.angle(H)))
    bw = bandwidth_hz(f, mag)
    lo = min_resonance_hz if min_resonance_hz is not None else (bw if math.isfinite(bw) else f[0])
    sel = f > lo
    nm: tuple[float, ...] = ()
    npd: tuple[float, ...] = ()
    if nominal is not None:
        Tn = np.asarray(nominal, complex)
        nm = tuple((20 * np.log10(np.abs(Tn))).tolist())
        npd = tuple(np.rad2deg(np.unwrap(np.angle(Tn))).tolist())
        F = (H / (1 - H)) / (Tn / (1 - Tn))
        score = 20 * np.log10(np.abs(F))
    else:
        score = mag
    if sel.sum() < 3:
        return FrequencyResponse(
            tuple(f.tolist()),
            tuple(mag.tolist()),
            tuple(ph.tolist()),
            bw,
            math.nan,
            math.nan,
            nm,
            npd,
            ok=False,
            reason="too few frequencies above the bandwidth",
        )
    fr, _ = _parabolic_peak(f[sel], score[sel])
    # the closed loop's own peak near the mode (Fig. 4's), which the loop shifts a few
    # Hz off it: its value at the mode read 2.8 dB under it (review 2026-12-21)
    near = sel & (f >= PEAK_BAND[0] * fr) & (f <= PEAK_BAND[1] * fr)
    if near.sum() >= 3:
        peak_hz, peak_db = _parabolic_peak(f[near], mag[near])
    else:
        peak_hz, peak_db = fr, float(np.interp(math.log(fr), np.log(f), mag))
    return FrequencyResponse(
        tuple(f.tolist()), tuple(mag.tolist()), tuple(ph.tolist()), bw, fr, peak_db, nm, npd,
        peak_hz=peak_hz,
    )  # fmt: skip


def nominal_closed_loop(
    b: ArrayLike, a: ArrayLike, period_s: float, freq_hz: ArrayLike
) -> NDArray[np.complex128]:
    """T_n(e^{jwT}) of the designed loop C(z) on the springless joint P = 1/s^2.

    Parameters
    ----------
    b, a : array_like
        C(z) numerator and denominator, highest power of z first (the controller as
        designed: an input, not a machine parameter).
    period_s : float
        Servo period, s.
    freq_hz : array_like
        Frequencies, Hz.

    Notes
    -----
    The plant is the zero-order-hold equivalent of 1/s^2, ``T^2 (z + 1) / (2 (z - 1)^2)``;
    no acceleration feedforward (paper Fig. 4's nominal).
    """
    z = np.exp(1j * 2 * math.pi * np.asarray(freq_hz, float) * period_s)
    C = np.polyval(np.asarray(b, float), z) / np.polyval(np.asarray(a, float), z)
    G = period_s**2 * (z + 1) / (2 * (z - 1) ** 2)
    L = C * G
    return L / (1 + L)


# --------------------------------------------------------------------------------------
# Stiction (Sec. III: small slow triangle, breakaway both ways)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BreakawayResult:
    """Breakaway torque per direction at one or more positions.

    ``positive_Nm``/``negative_Nm`` are magnitudes, averaged over the half-cycles at each
    position in ``position``; ``offset_Nm`` the midpoint of the two (a load torque, plus
    half the directional asymmetry); ``breakaway_pct`` the means over positions in % of
    rated torque.  ``directions_split`` false: the joint carried an unknown load, which
    adds to one direction's breakaway what it takes from the other's, so both directions
    of ``breakaway_pct`` are their mean (the per-position values stay as measured).
    """

    position: tuple[float, ...]
    positive_Nm: tuple[float, ...]
    negative_Nm: tuple[float, ...]
    offset_Nm: tuple[float, ...]
    breakaway_pct: dict[str, float]
    ok: bool = True
    reason: str = ""
    directions_split: bool = True


def half_cycles(x: ArrayLike, min_travel: float) -> list[tuple[int, int, int]]:
    """Runs of monotonic motion: (start, end, direction +1/-1) between reversals of the
    slowly varying ``x`` that travel at least ``min_travel``."""
    x = np.asarray(x, float)
    out: list[tuple[int, int, int]] = []
    if x.size < 3:
        return out
    # turning points with hysteresis h: a reversal counts once x has come back by h
    h = min_travel / 4
    turns = [0]
    d = 0
    ext = 0
    for i in range(1, x.size):
        if d == 0:
            if abs(x[i] - x[0]) > h:
                d = 1 if x[i] > x[0] else -1
                ext = i
        elif d == 1:
            if x[i] >= x[ext]:
                ext = i
            elif x[ext] - x[i] > h:
                turns.append(ext)
                d, ext = -1, i
        else:
            if x[i] <= x[ext]:
                ext = i
            elif x[i] - x[ext] > h:
                turns.append(ext)
                d, ext = 1, i
    if ext != turns[-1]:
        turns.append(ext)
    for a, b in zip(turns[:-1], turns[1:], strict=False):
        out.append((a, b, 1 if x[b] > x[a] else -1))
    return [(a, b, s) for a, b, s in out if abs(x[b] - x[a]) >= min_travel]


def breakaway_half_cycles(
    position: ArrayLike,
    torque_Nm: ArrayLike,
    min_travel: float,
    max_travel: float,
    skip_fraction: float = 0.2,
) -> list[tuple[float, int, float]]:
    """Breakaway torque of each half-cycle of a slow triangle.

    The triangle is slow (motor speed well below the Stribeck velocity), so the friction
    while sliding is the breakaway level itself; the first ``skip_fraction`` of each
    half-cycle (the reversal, where the torque swings through the presliding range) is
    skipped and the median over the rest is taken.  Half-cycles that travel less than
    ``min_travel`` or more than ``max_travel`` (moves between positions) are ignored.

    Returns
    -------
    list of (mean position, direction +1/-1, torque N·m signed as measured)
    """
    x = np.asarray(position, float)
    tq = np.asarray(torque_Nm, float)
    out: list[tuple[float, int, float]] = []
    for a, b, s in half_cycles(x, min_travel):
        if abs(x[b] - x[a]) > max_travel:
            continue
        a2 = a + int((b - a) * skip_fraction)
        b2 = b - int((b - a) * 0.05)
        if b2 - a2 < 5:
            continue
        out.append((float(np.mean(x[a:b])), s, float(np.median(tq[a2:b2]))))
    return out


def estimate_breakaway(
    position: ArrayLike,
    torque_Nm: ArrayLike,
    rated_torque_Nm: float,
    amplitude: float,
    load_Nm: ArrayLike | None = None,
    loaded: bool = False,
) -> BreakawayResult:
    """Breakaway (stiction) torque per direction at each triangle position.

    Parameters
    ----------
    position : array_like, shape (n,)
        Joint position from the motor encoder (rad or m): one or more small triangles,
        possibly at several positions with moves in between.
    torque_Nm : array_like, shape (n,)
        Motor torque, N·m.
    rated_torque_Nm : float
        The motor's rated torque from its data sheet, N·m (the percentage base).
    amplitude : float
        The triangles' peak amplitude (joint units): half-cycles travel about twice it.
    load_Nm : array_like, optional
        A known load torque at the motor shaft to subtract.
    loaded : bool
        The joint carried a load not given in ``load_Nm`` (the fixture's air piston under
        pressure; on the suite gravity off home and the other magnet): a constant load
        and a directional asymmetry look alike, so the directions are not split and
        both get their mean (``directions_split`` false; review 2026-12-21: at 36 psi
        the split read +65.7 / -87.2 % for a truth of 8.0 / 7.5).

    Notes
    -----
    Half-cycles are grouped by position (within one amplitude); per group the positive and
    negative breakaways are the means over its up and down half-cycles, the offset their
    midpoint (a load, plus half the directional asymmetry).
    """
    tq = np.asarray(torque_Nm, float)
    if load_Nm is not None:
        tq = tq - np.asarray(load_Nm, float)
    hc = breakaway_half_cycles(position, tq, 1.0 * amplitude, 3.0 * amplitude)
    groups: list[list[tuple[float, int, float]]] = []
    for h in hc:
        if groups and abs(h[0] - np.mean([g[0] for g in groups[-1]])) < amplitude:
            groups[-1].append(h)
        else:
            groups.append([h])
    C: list[float] = []
    P: list[float] = []
    N: list[float] = []
    O: list[float] = []
    for g in groups:
        pos = [v for _, s, v in g if s > 0]
        neg = [v for _, s, v in g if s < 0]
        if not pos or not neg:
            continue
        tp, tn = float(np.mean(pos)), float(np.mean(neg))
        C.append(float(np.mean([x for x, _, _ in g])))
        P.append(tp)
        N.append(-tn)
        O.append(0.5 * (tp + tn))
    if not C:
        return BreakawayResult(
            (),
            (),
            (),
            (),
            {"positive": math.nan, "negative": math.nan},
            ok=False,
            reason="no triangle reversals found in the log",
        )
    pct = {
        "positive": 100 * float(np.mean(P)) / rated_torque_Nm,
        "negative": 100 * float(np.mean(N)) / rated_torque_Nm,
    }
    split = not (loaded and load_Nm is None)
    if not split:
        mean = 0.5 * (pct["positive"] + pct["negative"])
        pct = {"positive": mean, "negative": mean}
    return BreakawayResult(tuple(C), tuple(P), tuple(N), tuple(O), pct, directions_split=split)


def _nearest(table: dict[float, float], x: float) -> float:
    if not table:
        return 0.0
    k = min(table, key=lambda c: abs(c - x))
    return table[k]


@dataclass(frozen=True)
class LoadDependence:
    """Breakaway against load (Phi, Sec. III): half the breakaway width per position
    against the load found as the breakaway midpoint, and the fitted slope."""

    load_Nm: tuple[float, ...]
    mean_breakaway_Nm: tuple[float, ...]
    coefficient: float
    breakaway_at_zero_load_Nm: float


def estimate_load_dependence(
    runs: Sequence[BreakawayResult], reference: BreakawayResult
) -> LoadDependence:
    """Slope of the mean breakaway against |load| over loaded runs.

    ``reference`` is a run with the load removed (air piston vented): its midpoints are
    the directional asymmetry alone, which is subtracted from each loaded run's midpoint to
    leave the load torque.
    """
    loads: list[float] = []
    means: list[float] = []
    asym = {c: o for c, o in zip(reference.position, reference.offset_Nm, strict=False)}
    for p, n in zip(reference.positive_Nm, reference.negative_Nm, strict=False):
        loads.append(0.0)
        means.append(0.5 * (p + n))
    for r in runs:
        for c, p, n, o in zip(r.position, r.positive_Nm, r.negative_Nm, r.offset_Nm, strict=False):
            a0 = _nearest(asym, c)
            loads.append(abs(o - a0))
            means.append(0.5 * (p + n))
    L = np.array(loads)
    M = np.array(means)
    if np.ptp(L) <= 0:
        return LoadDependence(tuple(L.tolist()), tuple(M.tolist()), math.nan, float(M.mean()))
    slope, icpt = np.polyfit(L, M, 1)
    return LoadDependence(tuple(L.tolist()), tuple(M.tolist()), float(slope), float(icpt))


# --------------------------------------------------------------------------------------
# Coulomb and viscous friction (Sec. III: large sines, Fig. 5)
# --------------------------------------------------------------------------------------
REGIMES = ("positive", "negative", "positive_backdriven", "negative_backdriven")


#: a driving regime's viscous friction below minus this (% of rated torque at rated speed)
#: is no fit (a small negative one is the fit's noise about 0, written as 0)
VISCOUS_NEGATIVE_PCT = 1.0


@dataclass(frozen=True)
class FrictionResult:
    """Coulomb and viscous friction per direction of motion and of power flow.

    Percentages of rated torque; ``viscous_pct_at_rated_speed`` is the viscous torque at
    rated motor speed.  Regimes: ``positive``/``negative`` motion with the motor driving
    the load (power from motor to load), ``*_backdriven`` with the load driving the motor
    (torque opposing motion, the deceleration half of Fig. 5's loops).  ``inertia_kg_m2``
    is the fitted inertia at the motor shaft; ``velocity_motor_rad_s`` and ``friction_Nm``
    the samples of the friction-velocity plot (torque minus inertia x acceleration minus the
    fitted load), ``regime`` their regime index into :data:`REGIMES`.
    """

    coulomb_pct: dict[str, float]
    viscous_pct_at_rated_speed: dict[str, float]
    inertia_kg_m2: float
    backdrive_factor: float
    residual_rms_Nm: float
    velocity_motor_rad_s: tuple[float, ...] = field(default=(), repr=False)
    friction_Nm: tuple[float, ...] = field(default=(), repr=False)
    regime: tuple[int, ...] = field(default=(), repr=False)
    #: whether the Coulomb values per direction are each direction's own: not where a
    #: load in position was fitted beside them (``load_degree`` >= 1, a live joint's
    #: gravity and magnetics), whose constant goes into the split (+L one way, -L the
    #: other); their mean is the Coulomb level then, and a fragment writes it to both
    directions_split: bool = True
    ok: bool = True
    reason: str = ""


def regimes(v: ArrayLike, torque: ArrayLike) -> np.ndarray:
    """Index into :data:`REGIMES` per sample: the direction of motion, and back-driven
    where the motor torque opposes the motion (``T v < 0``, as the plant's friction has it)."""
    v = np.asarray(v, float)
    back = np.asarray(torque, float) * v < 0
    return np.where(v > 0, np.where(back, 2, 0), np.where(back, 3, 1))


def _motion(t: FloatArray, x: FloatArray, window_s: float) -> tuple[FloatArray, FloatArray]:
    dt = float(np.median(np.diff(t)))
    v = algebraic_derivative(x, dt, 1, window_s)
    a = algebraic_derivative(x, dt, 2, window_s)
    return v, a


def estimate_friction(
    segments: Sequence[tuple[ArrayLike, ArrayLike, ArrayLike]],
    gear_ratio: float,
    rated_torque_Nm: float,
    rated_speed_rad_s: float,
    min_speed_rad_s: float | None = None,
    window_s: float = 0.02,
    load_degree: int = -1,
    keep_samples: int = 4000,
) -> FrictionResult:
    """Coulomb and viscous friction by least squares over large-sine runs.

    Parameters
    ----------
    segments : sequence of (t, position, torque)
        One tuple per run (e.g. the 0.05, 0.25 and 0.4 Hz sines): times (s), the joint
        position from the motor encoder (rad or m), the motor torque (N·m).
    gear_ratio : float
        Motor rad per joint unit (the drive's data sheet).
    rated_torque_Nm, rated_speed_rad_s : float
        From the motor's data sheet: the bases of the percentages.
    min_speed_rad_s : float, optional
        Samples slower than this (motor shaft) are left out: the Stribeck and presliding
        range around reversals.  Default 2 % of rated speed.
    window_s : float
        Window of the algebraic differentiator, s.
    load_degree : int
        -1: no load term (the load removed, e.g. the air piston vented and the joint
        balanced); d >= 1: a polynomial load in position of degree d without its constant
        (a constant load is indistinguishable from a directional asymmetry: report it
        with a vented run).
    keep_samples : int
        Samples kept for the plot (decimated evenly).

    Notes
    -----
    The model per sample is ``T = J a + L(x) + Fc_r + Fv_r |v|`` with the sign of the
    motion, where ``r`` is the regime of the sample: direction of motion times direction of
    power flow (``T v > 0`` motor driving, ``T v < 0`` back-driven).  Its linear least
    squares gives J, the four Coulomb and four viscous values.  The backdrive factor is the
    ratio of the back-driven to the driving Coulomb-plus-viscous loss at the mean speed.
    """
    vmin = 0.02 * rated_speed_rad_s if min_speed_rad_s is None else min_speed_rad_s
    V: list[FloatArray] = []
    A: list[FloatArray] = []
    T: list[FloatArray] = []
    X: list[FloatArray] = []
    for tt, xx, tq in segments:
        t = np.asarray(tt, float)
        x = np.asarray(xx, float) * gear_ratio
        v, a = _motion(t, x, window_s)
        ok = np.isfinite(v) & np.isfinite(a)
        V.append(v[ok])
        A.append(a[ok])
        T.append(np.asarray(tq, float)[ok])
        X.append(np.asarray(xx, float)[ok])
    v = np.concatenate(V)
    a = np.concatenate(A)
    tq = np.concatenate(T)
    xj = np.concatenate(X)
    use = np.abs(v) > vmin
    if use.sum() < 50:
        return FrictionResult(
            {},
            {},
            math.nan,
            math.nan,
            math.nan,
            ok=False,
            reason="too few samples above the minimum speed",
        )
    sgn = np.sign(v)
    reg = regimes(v, tq)
    cols = [a]
    for r in range(4):
        m = (reg == r).astype(float)
        cols.append(m * sgn)
        cols.append(m * v)
    if load_degree >= 1:
        xs = (xj - xj.mean()) / max(float(np.ptp(xj)) / 2, 1e-12)
        for d in range(1, load_degree + 1):
            cols.append(np.polynomial.legendre.legval(xs, np.eye(load_degree + 1)[d]))
    B = np.column_stack(cols)
    Bu = B[use]
    # regimes without data would make the system singular: drop their columns
    present = [True] + [bool(np.any(reg[use] == r)) for r in range(4) for _ in range(2)]
    present += [True] * (B.shape[1] - len(present))
    idx = np.flatnonzero(present)
    c_sub, *_ = np.linalg.lstsq(Bu[:, idx], tq[use], rcond=None)
    c = np.full(B.shape[1], np.nan)
    c[idx] = c_sub
    resid = tq[use] - Bu[:, idx] @ c_sub
    J = float(c[0])
    fc = {REGIMES[r]: float(c[1 + 2 * r]) for r in range(4)}
    fv = {REGIMES[r]: float(c[2 + 2 * r]) for r in range(4)}
    # fv columns multiply v (signed): viscous loss is fv * v with fv > 0 for both signs
    coul = {k: 100 * val / rated_torque_Nm for k, val in fc.items()}
    visc = {k: 100 * val * rated_speed_rad_s / rated_torque_Nm for k, val in fv.items()}
    vm = float(np.mean(np.abs(v[use])))
    drive = np.nanmean([fc["positive"] + fv["positive"] * vm, fc["negative"] + fv["negative"] * vm])
    bd = np.nanmean(
        [
            fc["positive_backdriven"] + fv["positive_backdriven"] * vm,
            fc["negative_backdriven"] + fv["negative_backdriven"] * vm,
        ]
    )
    load_fit = np.zeros_like(tq)
    if load_degree >= 1:
        load_fit = B[:, 9:] @ c[9:]
    fr = tq - J * a - load_fit
    step = max(1, int(v.size // keep_samples))
    fit_ok, why = True, ""
    split = load_degree < 1  # else the load's constant is in the split (module notes)
    mean_c = 0.5 * (coul["positive"] + coul["negative"])
    for rg in ("positive", "negative"):  # the motor driving the load: what the model needs
        c_r = coul[rg] if split else mean_c
        if not (math.isfinite(coul[rg]) and math.isfinite(visc[rg])):
            fit_ok, why = False, f"no samples of {rg} motion driven by the motor"
        elif c_r <= 0.0 or visc[rg] < -VISCOUS_NEGATIVE_PCT:
            # friction opposes the motion: a negative value is a log whose torque and
            # encoder signs disagree, or no friction fit at all (it was written as 0)
            fit_ok, why = (
                False,
                (
                    f"{rg} motion: Coulomb {c_r:.3g} %, viscous {visc[rg]:.3g} % of rated "
                    "torque; friction cannot be negative (the torque's sign against the encoder's?)"
                ),
            )
        if not fit_ok:
            break
    return FrictionResult(
        coulomb_pct=coul,
        viscous_pct_at_rated_speed=visc,
        inertia_kg_m2=J,
        backdrive_factor=float(bd / drive) if drive > 0 else math.nan,
        residual_rms_Nm=float(np.sqrt(np.mean(resid**2))),
        velocity_motor_rad_s=tuple(v[::step].tolist()),
        friction_Nm=tuple(fr[::step].tolist()),
        regime=tuple(reg[::step].astype(int).tolist()),
        directions_split=split,
        ok=fit_ok,
        reason=why,
    )


@dataclass(frozen=True)
class LoadResult:
    """A position-dependent load on a joint (the fixture's air piston on Phi), measured.

    ``position`` (joint rad) and ``torque_joint_Nm``: a table of the external torque on the
    joint (positive pushes the joint positive), what a computed-torque loop's T_m-hat
    takes; ``residual_rms_Nm`` the fit's residual at the motor shaft.
    """

    position: tuple[float, ...]
    torque_joint_Nm: tuple[float, ...]
    residual_rms_Nm: float
    samples: int
    ok: bool = True
    reason: str = ""


def estimate_load(
    segments: Sequence[tuple[ArrayLike, ArrayLike, ArrayLike]],
    gear_ratio: float,
    friction: FrictionResult,
    rated_torque_Nm: float,
    rated_speed_rad_s: float,
    degree: int = 6,
    points: int = 13,
    min_speed_rad_s: float | None = None,
    window_s: float = 0.02,
) -> LoadResult:
    """The load torque as a function of position, from slow runs across the range with the
    load on, given the joint's friction identified with the load removed.

    Per sample (motor shaft): ``T - F(v, regime) = J a - L(x) / N`` with the friction
    model ``F`` of :func:`estimate_friction` in the sample's regime (direction of motion
    and of power flow, from the measured torque) and ``N`` the gear ratio; the inertia
    ``J`` and ``L``, a Legendre series of ``degree`` in position (constant included: the
    vented run fixed the friction's asymmetry), are fitted together by least squares over
    the samples faster than ``min_speed_rad_s`` (default 2 % of rated speed), and ``L`` is
    tabulated at ``points`` positions evenly over the measured range.  Reads only the
    signals, the data-sheet constants and ``friction`` (so a friction fragment serves as
    well as the vented run's result: its inertia is not used).
    """
    if not friction.ok:
        return LoadResult((), (), math.nan, 0, ok=False, reason=f"no friction: {friction.reason}")
    vmin = 0.02 * rated_speed_rad_s if min_speed_rad_s is None else min_speed_rad_s
    X, R, Acc = [], [], []
    for tt, xx, tq in segments:
        t = np.asarray(tt, float)
        xj = np.asarray(xx, float)
        T = np.asarray(tq, float)
        v, a = _motion(t, xj * gear_ratio, window_s)
        ok = np.isfinite(v) & np.isfinite(a) & (np.abs(v) > vmin)
        F = friction_model(v, regimes(v, T), friction, rated_torque_Nm, rated_speed_rad_s)
        if np.any(ok & ~np.isfinite(F)):
            return LoadResult((), (), math.nan, 0, ok=False,
                              reason="the friction has no values for a regime the sweeps "
                              "pass through (identify friction with more cycles)")  # fmt: skip
        X.append(xj[ok])
        R.append((T - F)[ok])
        Acc.append(a[ok])
    x = np.concatenate(X)
    r = np.concatenate(R)
    acc = np.concatenate(Acc)
    if x.size < 10 * (degree + 1):
        return LoadResult((), (), math.nan, int(x.size), ok=False,
                          reason="too few samples above the minimum speed")  # fmt: skip
    lo, hi = float(x.min()), float(x.max())
    s = (x - 0.5 * (lo + hi)) / max(0.5 * (hi - lo), 1e-12)
    basis = np.polynomial.legendre.legvander(s, degree)
    coef, *_ = np.linalg.lstsq(np.column_stack([acc, basis]), r, rcond=None)
    c = coef[1:]
    resid = r - np.column_stack([acc, basis]) @ coef
    grid = np.linspace(lo, hi, points)
    sg = (grid - 0.5 * (lo + hi)) / max(0.5 * (hi - lo), 1e-12)
    tab = -gear_ratio * np.polynomial.legendre.legval(sg, c)
    return LoadResult(
        position=tuple(grid.tolist()),
        torque_joint_Nm=tuple(tab.tolist()),
        residual_rms_Nm=float(np.sqrt(np.mean(resid**2))),
        samples=int(x.size),
    )


def friction_from_values(
    coulomb_pct: Sequence[float], viscous_pct: Sequence[float], backdrive_factor: float
) -> FrictionResult:
    """A friction model from identified values as a fragment holds them (Coulomb and
    viscous per direction of motion, % of rated; the back-driven regimes those times
    ``backdrive_factor``), for :func:`estimate_load` on a log."""
    cp, cn = (float(x) for x in coulomb_pct)
    vp, vn = (float(x) for x in viscous_pct)
    bd = float(backdrive_factor)
    return FrictionResult(
        coulomb_pct={"positive": cp, "negative": cn, "positive_backdriven": bd * cp,
                     "negative_backdriven": bd * cn},
        viscous_pct_at_rated_speed={"positive": vp, "negative": vn,
                                    "positive_backdriven": bd * vp,
                                    "negative_backdriven": bd * vn},
        inertia_kg_m2=math.nan,
        backdrive_factor=bd,
        residual_rms_Nm=math.nan,
    )  # fmt: skip


def friction_model(
    v: ArrayLike,
    regime: ArrayLike,
    res: FrictionResult,
    rated_torque_Nm: float,
    rated_speed_rad_s: float,
) -> FloatArray:
    """The fitted friction torque (N·m) at motor speeds ``v`` in the given regimes."""
    v = np.asarray(v, float)
    rg = np.asarray(regime, int)
    out = np.zeros_like(v)
    for r, name in enumerate(REGIMES):
        m = rg == r
        fc = res.coulomb_pct[name] * rated_torque_Nm / 100
        fv = res.viscous_pct_at_rated_speed[name] * rated_torque_Nm / 100 / rated_speed_rad_s
        out[m] = fc * np.sign(v[m]) + fv * v[m]
    return out


# --------------------------------------------------------------------------------------
# Recordings CSV (CONTRACT.md: GET /recordings/{id}.csv, mns identify --from-csv)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Recording:
    """A recorded session: ``t_s`` shape (n,), ``signals[(manipulator, joint, name)]`` shape
    (n,), ``field_T`` shape (n, 3)."""

    t_s: FloatArray
    signals: dict[tuple[str, str, str], FloatArray]
    field_T: FloatArray

    @property
    def manipulators(self) -> tuple[str, ...]:
        seen: list[str] = []
        for m, _, _ in self.signals:
            if m not in seen:
                seen.append(m)
        return tuple(seen)

    def joint(self, manipulator: str, joint: str) -> dict[str, FloatArray]:
        """The five signals of one joint, keyed by name (CSV_SIGNALS)."""
        try:
            return {s: self.signals[(manipulator, joint, s)] for s in CSV_SIGNALS}
        except KeyError as exc:
            name = ".".join(exc.args[0])
            raise ValueError(f"the recording has no column {name}") from None


def csv_header(manipulators: Sequence[str]) -> list[str]:
    """The recordings' column order: t_s, per manipulator and joint the five signals,
    then the field."""
    cols = ["t_s"]
    for m in manipulators:
        for j in JOINTS:
            cols += [f"{m}.{j}.{s}" for s in CSV_SIGNALS]
    return cols + list(CSV_FIELD)


def write_recording_csv(
    path: str | Path,
    t_s: ArrayLike,
    signals: dict[tuple[str, str, str], ArrayLike],
    manipulators: Sequence[str],
    field_T: ArrayLike | None = None,
) -> None:
    """Write a log in the recordings layout; absent signals are written as 0."""
    t = np.asarray(t_s, float)
    cols = csv_header(manipulators)
    data = np.zeros((t.size, len(cols)))
    data[:, 0] = t
    for i, c in enumerate(cols[1:-3], start=1):
        m, j, s = c.split(".", 2)
        if (m, j, s) in signals:
            data[:, i] = np.asarray(signals[(m, j, s)], float)
    if field_T is not None:
        data[:, -3:] = np.asarray(field_T, float).reshape(t.size, 3)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for row in data:
            w.writerow([repr(float(x)) for x in row])


def read_recording_csv(path: str | Path) -> Recording:
    """Read a log in the recordings layout (CONTRACT.md).

    Raises
    ------
    ValueError
        A missing ``t_s`` column, an unknown column name, a non-numeric value, or a
        ``t_s`` not finite or not increasing (:func:`check_time`); the message names the
        column or line.
    """
    with open(path, newline="", encoding="utf-8") as fh:
        try:
            rows = list(csv.reader(fh))
        except csv.Error as exc:  # e.g. a field past the csv module's limit
            raise ValueError(f"{path}: not a CSV log ({exc})") from None
    if not rows:
        raise ValueError(f"{path}: empty file")
    head = [h.strip() for h in rows[0]]
    if not head or head[0] != "t_s":
        raise ValueError(f"{path}: the first column must be t_s; got {head[:1]}")
    lines = [k + 1 for k, r in enumerate(rows) if k > 0 and r]  # the file's, 1 the header
    try:
        arr = np.array([[float(x) for x in r] for r in rows[1:] if r], dtype=float)
    except ValueError as exc:
        raise ValueError(f"{path}: non-numeric value ({exc})") from None
    return recording_from_columns(head, arr, str(path), lines=lines)


def check_time(t: ArrayLike, where: str, lines: Sequence[int] | None = None) -> None:
    """A log's ``t_s``: finite, and strictly increasing within each run (a log may hold
    runs one after another, each starting its time again: a step back begins a run, and
    most steps go forward).  Raises ValueError naming the column and the row (0 the
    first data row; and the file's line when ``lines`` gives them)."""
    t = np.asarray(t, dtype=float)

    def at(i: int) -> str:
        line = f" (line {lines[i]})" if lines is not None and i < len(lines) else ""
        return f"row {i}{line}"

    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise ValueError(f"{where}: t_s is not finite at {at(int(bad[0]))}")
    d = np.diff(t)
    same = np.flatnonzero(d == 0)
    if same.size:
        i = int(same[0]) + 1
        raise ValueError(
            f"{where}: t_s does not strictly increase at {at(i)} ({t[i]!r} s again; "
            f"{same.size} such rows)"
        )
    back = np.flatnonzero(d < 0)
    if d.size and not float(np.median(d)) > 0:
        i = int(back[0]) + 1
        raise ValueError(
            f"{where}: t_s does not increase: it goes back at {back.size} of {d.size} rows, "
            f"first at {at(i)} ({t[i]!r} s after {t[i - 1]!r} s)"
        )


def recording_from_columns(
    head: Sequence[str], arr: FloatArray, where: str, lines: Sequence[int] | None = None
) -> Recording:
    """A :class:`Recording` from the recordings layout's column names and rows (shape
    (n, len(head))); ``where`` names the source in errors, ``lines`` the rows' lines in
    it (a CSV's).  Raises ValueError for a ``t_s`` not finite, or not increasing
    (:func:`check_time`)."""
    path = where
    if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] != len(head):
        raise ValueError(f"{path}: expected {len(head)} columns and at least 2 rows")
    if head[0] != "t_s":
        raise ValueError(f"{path}: the first column must be t_s; got {list(head[:1])}")
    check_time(arr[:, 0], path, lines)
    sig: dict[tuple[str, str, str], FloatArray] = {}
    fieldv = np.zeros((arr.shape[0], 3))
    for i, h in enumerate(head[1:], start=1):
        if h in CSV_FIELD:
            fieldv[:, CSV_FIELD.index(h)] = arr[:, i]
            continue
        parts = h.split(".", 2)
        if len(parts) != 3 or parts[1] not in JOINTS or parts[2] not in CSV_SIGNALS:
            raise ValueError(f"{path}: unknown column {h!r}")
        sig[(parts[0], parts[1], parts[2])] = arr[:, i]
    return Recording(arr[:, 0], sig, fieldv)
