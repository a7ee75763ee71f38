"""The linear loop C(s) of eq. (13): transfer function, pole-zero matched C(z), loop analysis.

Every joint of the computed-torque scheme (eqs. (10)-(11)) reduces to the double
integrator P(s) = 1/s^2 closed by a linear feedback filter v = C(s) e, with e = r - q the
joint error (rad or m) and v an acceleration (rad/s^2 or m/s^2).  This module holds that
filter as a plain polynomial pair, its discretization by pole-zero matching at the servo
period (paper Sec. V: 0.5 ms), and the frequency-domain checks of Sec. IV: stability
margins, closed-loop bandwidth and the disturbance-rejection bound on |P S|.

Only numpy and scipy are used here: python-control is a test-time and design-time
reference (:mod:`servo.design`), never a runtime dependency.

Polynomials are coefficient arrays, highest power first (``numpy.polyval`` order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from servo.config import LinearLoop

FloatArray = NDArray[np.float64]

#: P(s) = 1/s^2, the linearized joint of eq. (11), as (numerator, denominator).
DOUBLE_INTEGRATOR: tuple[FloatArray, FloatArray] = (np.array([1.0]), np.array([1.0, 0.0, 0.0]))

#: Coefficients the compiled kernel runs per joint: b0..b3 and a0..a3 (a0 = 1).
FILTER_LENGTH = 4


# --------------------------------------------------------------------------------------
# Continuous C(s)
# --------------------------------------------------------------------------------------
def zpk_to_tf(gain: float, zeros: ArrayLike, poles: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Polynomials of C(s) = gain * prod(s - z_i) / prod(s - p_i).

    Parameters
    ----------
    gain : float
        Root-locus gain (the factor in front of the monic polynomials), e.g. 2.6e6 in
        eq. (13).
    zeros, poles : array_like, shape (m,), (n,)
        Roots in rad/s; complex roots must come in conjugate pairs.

    Returns
    -------
    num, den : ndarray
        Real coefficient arrays, highest power first.
    """
    num = gain * np.poly(np.asarray(zeros, dtype=complex))
    den = np.poly(np.asarray(poles, dtype=complex))
    return _real_poly(num, "zeros"), _real_poly(den, "poles")


def _real_poly(c: np.ndarray, what: str) -> FloatArray:
    """The real coefficients of a polynomial of conjugate-paired roots.  Roots computed
    numerically (a synthesized controller's) pair only to rounding, so np.poly leaves
    imaginary parts of rounding size relative to the coefficients, not absolutely small
    (np.real_if_close's test): 1e-9 relative is rounding, more is unpaired roots."""
    c = np.asarray(c)
    if np.iscomplexobj(c):
        scale = max(float(np.max(np.abs(c))), np.finfo(float).tiny)
        if float(np.max(np.abs(c.imag))) > 1e-9 * scale:
            raise ValueError(f"complex {what} must come in conjugate pairs")
        c = c.real
    return np.asarray(c, dtype=float)


def loop_tf(loop: LinearLoop) -> tuple[FloatArray, FloatArray]:
    """C(s) of a configured joint loop, e.g. eq. (13) from ``[controller.ctc.phi]``.

    Parameters
    ----------
    loop : LinearLoop
        ``gain``, ``zeros`` and ``poles`` (rad/s) of the loop.

    Returns
    -------
    num, den : ndarray
        Coefficients of C(s), highest power first.

    Notes
    -----
    Eq. (13): C(s) = 2.6e6 (s + 10.04)^2 / ((s + 301)(s + 200.1)(s + 2.507)).
    """
    return zpk_to_tf(loop.gain, loop.zeros, loop.poles)


def freqresp(num: ArrayLike, den: ArrayLike, w: ArrayLike) -> NDArray[np.complex128]:
    """G(j w) of the continuous transfer function num/den at angular frequencies w (rad/s)."""
    s = 1j * np.asarray(w, dtype=float)
    n = np.asarray(num, dtype=complex)
    d = np.asarray(den, dtype=complex)
    return np.asarray(np.polyval(n, s) / np.polyval(d, s), dtype=np.complex128)


def series(
    g1: tuple[ArrayLike, ArrayLike], g2: tuple[ArrayLike, ArrayLike]
) -> tuple[FloatArray, FloatArray]:
    """Product G1 G2 of two transfer functions given as (num, den)."""
    return (
        np.polymul(np.asarray(g1[0], float), np.asarray(g2[0], float)),
        np.polymul(np.asarray(g1[1], float), np.asarray(g2[1], float)),
    )


# --------------------------------------------------------------------------------------
# Pole-zero matched C(z)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DiscreteFilter:
    """C(z) = (b0 + b1 z^-1 + ... ) / (1 + a1 z^-1 + ...), sampled at ``Ts``.

    Attributes
    ----------
    b, a : ndarray, shape (4,)
        Numerator and denominator in powers of z^-1, ``a[0] == 1``; padded with zeros
        to :data:`FILTER_LENGTH` so a third-order filter always has b0..b3, a1..a3.
        For eq. (13) ``b[0] == 0``: a strictly proper C(s) keeps one sample of delay
        under pole-zero matching.
    Ts : float
        Sampling period, s.
    """

    b: FloatArray
    a: FloatArray
    Ts: float

    def dcgain(self) -> float:
        """C(z = 1), equal to C(s = 0) by construction."""
        return float(np.sum(self.b) / np.sum(self.a))

    def freqresp(self, w: ArrayLike) -> NDArray[np.complex128]:
        """C(exp(j w Ts)) at angular frequencies w (rad/s)."""
        zinv = np.exp(-1j * np.asarray(w, dtype=float) * self.Ts)
        h = np.polyval(self.b[::-1], zinv) / np.polyval(self.a[::-1], zinv)
        return np.asarray(h, dtype=np.complex128)

    def zpk(self) -> tuple[NDArray[Any], NDArray[Any]]:
        """Zeros and poles in the z plane (trailing padding removed)."""
        return np.roots(np.trim_zeros(self.b, "b")), np.roots(np.trim_zeros(self.a, "b"))


def matched_c2d(
    gain: float,
    zeros: ArrayLike,
    poles: ArrayLike,
    Ts: float,
    length: int = FILTER_LENGTH,
) -> DiscreteFilter:
    """Pole-zero matched discretization of C(s) = gain prod(s - z_i)/prod(s - p_i).

    Parameters
    ----------
    gain : float
        Root-locus gain of C(s).
    zeros, poles : array_like
        Roots of C(s) in rad/s; poles must lie in the open left half plane.
    Ts : float
        Sampling period, s (paper Sec. V: 0.5 ms).
    length : int, optional
        Length to which ``b`` and ``a`` are padded (4 for a third-order loop).

    Returns
    -------
    DiscreteFilter
        ``b``, ``a`` in powers of z^-1 with ``a[0] = 1``.

    Raises
    ------
    ValueError
        If C(s) is improper, a pole is not strictly stable, or the filter does not fit in
        ``length`` coefficients.

    Notes
    -----
    Each finite root maps to z = exp(s Ts); zeros at infinity are *not* mapped to
    z = -1, so m zeros and n poles give numerator degree m over denominator degree n
    in z, i.e. n - m samples of delay (b0 = 0 for eq. (13)), exactly as python-control
    0.10's ``c2d(..., method="matched")`` does.  The gain is fixed so
    that C(z = 1) = C(s = 0).  A zero at s = 0 (C(0) = 0) is handled by matching the
    remaining factors at DC and mapping each such factor s to (z - 1)/Ts, its
    low-frequency equivalent (python-control gives NaN coefficients for that case).

    For eq. (13) at Ts = 0.5 ms (reference NOTES):
    C(z) = (1153.5465 z^2 - 2295.5404 z + 1142.0228) /
    (z^3 - 2.763817 z^2 + 2.541231 z - 0.777397).
    """
    z_s = np.asarray(zeros, dtype=complex).ravel()
    p_s = np.asarray(poles, dtype=complex).ravel()
    if not Ts > 0:
        raise ValueError(f"Ts must be > 0; got {Ts}")
    if z_s.size > p_s.size:
        raise ValueError(f"C(s) must be proper; got {z_s.size} zeros > {p_s.size} poles")
    if np.any(p_s.real >= 0):
        raise ValueError(f"poles must lie in the open left half plane; got {p_s}")
    if p_s.size + 1 > length:
        raise ValueError(f"{p_s.size} poles do not fit in {length} coefficients")
    at_origin = np.abs(z_s) == 0.0
    z_rest = z_s[~at_origin]
    n_origin = int(np.count_nonzero(at_origin))
    z_z = np.exp(z_s * Ts)
    z_p = np.exp(p_s * Ts)
    # DC gain of the factors not at the origin, continuous and discrete.
    dc_s = gain * np.prod(-z_rest) / np.prod(-p_s)
    dc_z = np.prod(1.0 - np.exp(z_rest * Ts)) / np.prod(1.0 - z_p)
    k = (dc_s / dc_z).real / Ts**n_origin
    num_z = np.real_if_close(k * np.poly(z_z)).astype(float)
    den_z = np.real_if_close(np.poly(z_p)).astype(float)
    # Powers of z -> powers of z^-1: divide by z^n; the numerator starts n - m places later.
    b = np.zeros(length)
    a = np.zeros(length)
    delay = p_s.size - z_s.size
    b[delay : delay + num_z.size] = num_z
    a[: den_z.size] = den_z
    return DiscreteFilter(b=b, a=a, Ts=float(Ts))


def discretize(loop: LinearLoop, Ts: float) -> DiscreteFilter:
    """Pole-zero matched C(z) of a configured joint loop (see :func:`matched_c2d`)."""
    return matched_c2d(loop.gain, loop.zeros, loop.poles, Ts)


def df2t_filter(filt: DiscreteFilter, e: ArrayLike) -> FloatArray:
    """Run C(z) over an error sequence in direct form II transposed, as the kernel does.

    Parameters
    ----------
    filt : DiscreteFilter
        Coefficients b0..b3, a0..a3 (a0 = 1).
    e : array_like, shape (n,)
        Error samples e[k], rad or m.

    Returns
    -------
    v : ndarray, shape (n,)
        Filter output, rad/s^2 or m/s^2, from zero initial state.

    Notes
    -----
    With states s1, s2, s3 (zero at start), for each k::

        v[k]  = b0 e[k] + s1
        s1    = b1 e[k] - a1 v[k] + s2
        s2    = b2 e[k] - a2 v[k] + s3
        s3    = b3 e[k] - a3 v[k]

    A reference implementation for tests (equal to ``scipy.signal.lfilter``).
    """
    b, a = filt.b, filt.a
    x = np.asarray(e, dtype=float)
    v = np.empty_like(x)
    s1 = s2 = s3 = 0.0
    for k, ek in enumerate(x):
        vk = b[0] * ek + s1
        s1 = b[1] * ek - a[1] * vk + s2
        s2 = b[2] * ek - a[2] * vk + s3
        s3 = b[3] * ek - a[3] * vk
        v[k] = vk
    return v


# --------------------------------------------------------------------------------------
# Loop analysis
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Margins:
    """Stability margins of an open loop L = P C (negative unit feedback).

    Attributes
    ----------
    gain_margin : float
        Factor by which the loop gain may grow before instability (at the phase
        crossover above the gain crossover); ``inf`` if none.
    gain_margin_db : float
        The same in dB.
    phase_crossover_hz : float
        Where that gain margin is read, Hz (nan if none).
    lower_gain_margin : float
        Factor (< 1) by which the gain may *shrink* before instability, for a
        conditionally stable loop (phase crossover below the gain crossover); 0 if none.
    lower_phase_crossover_hz : float
        Where it is read, Hz (nan if none).
    phase_margin_deg : float
        Smallest phase margin over all gain crossovers, degrees.
    gain_crossover_hz : float
        Where it is read, Hz.
    closed_loop_stable : bool
        All roots of den_L + num_L in the open left half plane.
    """

    gain_margin: float
    gain_margin_db: float
    phase_crossover_hz: float
    lower_gain_margin: float
    lower_phase_crossover_hz: float
    phase_margin_deg: float
    gain_crossover_hz: float
    closed_loop_stable: bool


def _positive_real_roots(poly: FloatArray, tol: float = 1e-7) -> FloatArray:
    r = np.roots(np.trim_zeros(poly, "f")) if np.any(poly) else np.array([])
    keep = (np.abs(r.imag) <= tol * np.maximum(1.0, np.abs(r.real))) & (r.real > 0)
    return np.sort(r.real[keep])


def _jw_parts(p: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Real polynomials R(w), I(w) with p(j w) = R(w) + j I(w)."""
    n = p.size - 1
    coeffs = p * (1j ** np.arange(n, -1, -1))  # coefficient of w^(n-i)
    return coeffs.real.copy(), coeffs.imag.copy()


def margins(num_L: ArrayLike, den_L: ArrayLike) -> Margins:
    """Gain and phase margins of the open loop L(s) = num_L/den_L, exactly.

    Parameters
    ----------
    num_L, den_L : array_like
        Open-loop polynomials, e.g. from ``series(DOUBLE_INTEGRATOR, loop_tf(loop))``.

    Returns
    -------
    Margins

    Notes
    -----
    Crossovers are the positive real roots of polynomials in w, not a frequency grid:
    phase crossovers solve Im(N(jw) conj(D(jw))) = 0 with Re(...) < 0; gain crossovers
    solve |N(jw)|^2 - |D(jw)|^2 = 0.  For eq. (13) on 1/s^2 (reference NOTES,
    python-control ``stability_margins``): phase margin 46.8 deg at 7.0 Hz, gain margin
    9.9 at 36 Hz, lower gain margin 0.072 at 1.25 Hz (conditionally stable).
    """
    n = np.asarray(num_L, dtype=float)
    d = np.asarray(den_L, dtype=float)
    nr, ni = _jw_parts(n)
    dr, di = _jw_parts(d)
    # N conj(D) = (nr + j ni)(dr - j di)
    re = np.polysub(np.polymul(nr, dr), np.polymul(-ni, di))
    im = np.polysub(np.polymul(ni, dr), np.polymul(nr, di))
    mag2: FloatArray = np.polysub(
        np.polyadd(np.polymul(nr, nr), np.polymul(ni, ni)),
        np.polyadd(np.polymul(dr, dr), np.polymul(di, di)),
    )

    wc = _positive_real_roots(mag2)
    L_wc = freqresp(n, d, wc)
    pm_all = (np.degrees(np.angle(L_wc)) + 180.0) % 360.0
    pm_all = np.where(pm_all > 180.0, pm_all - 360.0, pm_all)
    if wc.size:
        i = int(np.argmin(pm_all))
        pm, f_pm = float(pm_all[i]), float(wc[i] / (2 * math.pi))
    else:
        pm, f_pm = math.inf, math.nan

    w180 = _positive_real_roots(im)
    w180 = w180[np.polyval(re, w180) < 0]
    L180 = np.abs(freqresp(n, d, w180))
    upper = L180 < 1.0
    gm, f_gm = math.inf, math.nan
    if np.any(upper):
        j = int(np.argmax(np.where(upper, L180, -np.inf)))
        gm, f_gm = float(1.0 / L180[j]), float(w180[j] / (2 * math.pi))
    gm_lo, f_lo = 0.0, math.nan
    if np.any(~upper):
        j = int(np.argmin(np.where(~upper, L180, np.inf)))
        gm_lo, f_lo = float(1.0 / L180[j]), float(w180[j] / (2 * math.pi))

    char = np.polyadd(d, n)
    stable = bool(np.all(np.roots(np.trim_zeros(char, "f")).real < 0))
    return Margins(
        gain_margin=gm,
        gain_margin_db=20 * math.log10(gm) if math.isfinite(gm) else math.inf,
        phase_crossover_hz=f_gm,
        lower_gain_margin=gm_lo,
        lower_phase_crossover_hz=f_lo,
        phase_margin_deg=pm,
        gain_crossover_hz=f_pm,
        closed_loop_stable=stable,
    )


def closed_loop_bandwidth(num_L: ArrayLike, den_L: ArrayLike, dbdrop: float = -3.0) -> float:
    """Bandwidth of T = L/(1 + L) in Hz: the first frequency where |T| falls ``dbdrop`` dB
    below |T(0)| (python-control's ``bandwidth`` definition).

    Notes
    -----
    Solved exactly as the smallest positive root of |N|^2 - g^2 |N + D|^2 = 0 in w with
    g = |T(0)| 10^(dbdrop/20).  Eq. (13) on 1/s^2: about 12.6 Hz (reference NOTES).
    """
    n = np.asarray(num_L, dtype=float)
    d = np.polyadd(np.asarray(den_L, dtype=float), n)
    t0 = abs(np.polyval(n, 0.0) / np.polyval(d, 0.0))
    g2 = (t0 * 10 ** (dbdrop / 20)) ** 2
    nr, ni = _jw_parts(n)
    dr, di = _jw_parts(d)
    poly = np.polysub(
        np.polyadd(np.polymul(nr, nr), np.polymul(ni, ni)),
        g2 * np.polyadd(np.polymul(dr, dr), np.polymul(di, di)),
    )
    roots = _positive_real_roots(poly)
    return float(roots[0] / (2 * math.pi)) if roots.size else math.inf


def max_ps_db(
    num_C: ArrayLike,
    den_C: ArrayLike,
    f_max_hz: float = 0.5,
    plant: tuple[ArrayLike, ArrayLike] = DOUBLE_INTEGRATOR,
    n_grid: int = 2001,
) -> tuple[float, float]:
    """max |P S| over 0..f_max_hz in dB, and where it is (Hz).

    Parameters
    ----------
    num_C, den_C : array_like
        C(s).
    f_max_hz : float, optional
        Upper edge of the band, Hz (Sec. IV: 0.5 Hz, requirement (iv)).
    plant : (num, den), optional
        P(s); default 1/s^2.
    n_grid : int, optional
        Linear grid points over the band, refined by a bounded scalar search.

    Returns
    -------
    peak_db, f_peak_hz : float

    Notes
    -----
    P S = N_P D_C / (D_P D_C + N_P N_C) is the transfer from the disturbance d of
    eq. (11) to -e.  Sec. IV asks |P S| <= -56 dB over 0-0.5 Hz; eq. (13) gives
    -61.4 dB (reference NOTES).
    """
    from scipy.optimize import minimize_scalar

    num = np.polymul(np.asarray(plant[0], float), np.asarray(den_C, float))
    den = np.polyadd(
        np.polymul(np.asarray(plant[1], float), np.asarray(den_C, float)),
        np.polymul(np.asarray(plant[0], float), np.asarray(num_C, float)),
    )
    f = np.linspace(0.0, f_max_hz, n_grid)
    mag = np.abs(freqresp(num, den, 2 * math.pi * f))
    i = int(np.argmax(mag))
    lo, hi = f[max(i - 1, 0)], f[min(i + 1, n_grid - 1)]
    best_f, best = float(f[i]), float(mag[i])
    if hi > lo:
        res = minimize_scalar(
            lambda x: -abs(freqresp(num, den, 2 * math.pi * x)[()]),
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-9},
        )
        if -res.fun > best:
            best_f, best = float(res.x), float(-res.fun)
    return 20 * math.log10(best), best_f


@dataclass(frozen=True)
class LoopAnalysis:
    """Frequency-domain figures of a joint loop on P(s) (default 1/s^2).

    Attributes
    ----------
    margins : Margins
    bandwidth_hz : float
        -3 dB bandwidth of T, Hz.
    ps_max_db : float
        max |P S| over 0..``ps_band_hz``, dB.
    ps_max_at_hz : float
    ps_band_hz : float
    ps_bound_db : float
        The requirement (Sec. IV: -56 dB).
    ps_ok : bool
        ``ps_max_db <= ps_bound_db``.
    """

    margins: Margins
    bandwidth_hz: float
    ps_max_db: float
    ps_max_at_hz: float
    ps_band_hz: float
    ps_bound_db: float
    ps_ok: bool


def analyze(
    num_C: ArrayLike,
    den_C: ArrayLike,
    plant: tuple[ArrayLike, ArrayLike] = DOUBLE_INTEGRATOR,
    ps_band_hz: float = 0.5,
    ps_bound_db: float = -56.0,
) -> LoopAnalysis:
    """Margins, bandwidth and the |P S| check of Sec. IV for C(s) on P(s)."""
    nL, dL = series(plant, (num_C, den_C))
    ps, f_ps = max_ps_db(num_C, den_C, ps_band_hz, plant)
    return LoopAnalysis(
        margins=margins(nL, dL),
        bandwidth_hz=closed_loop_bandwidth(nL, dL),
        ps_max_db=ps,
        ps_max_at_hz=f_ps,
        ps_band_hz=ps_band_hz,
        ps_bound_db=ps_bound_db,
        ps_ok=ps <= ps_bound_db,
    )


def analyze_loop(loop: LinearLoop, **kwargs: float) -> LoopAnalysis:
    """:func:`analyze` for a configured joint loop."""
    return analyze(*loop_tf(loop), **kwargs)  # type: ignore[arg-type]


def double_integrator_zoh(Ts: float) -> tuple[FloatArray, FloatArray]:
    """State transition of q'' = u under zero-order hold: x[k+1] = A x[k] + B u[k].

    Returns
    -------
    A : ndarray, shape (2, 2)
    B : ndarray, shape (2,)
        State x = (q, q_dot).
    """
    return np.array([[1.0, Ts], [0.0, 1.0]]), np.array([0.5 * Ts * Ts, Ts])


def simulate_sampled_loop(
    filt: DiscreteFilter,
    r: ArrayLike,
    r_dot: ArrayLike,
    r_ddot: ArrayLike,
    feedforward: bool = True,
    disturbance: ArrayLike | float = 0.0,
    q0: float = 0.0,
    v0: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """Sampled-data loop of eq. (11) on the exact double integrator, a kernel reference.

    Parameters
    ----------
    filt : DiscreteFilter
        C(z) at period ``filt.Ts``.
    r, r_dot, r_ddot : array_like, shape (n,)
        Reference at the servo ticks k Ts (r_dot is unused; kept for the kernel's
        signature).
    feedforward : bool, optional
        Add r_ddot to the acceleration command (eq. (10)).
    disturbance : array_like or float, optional
        d of eq. (11), held over each period, rad/s^2.
    q0, v0 : float, optional
        Initial position and velocity.

    Returns
    -------
    q, u : ndarray, shape (n,)
        Joint position at each tick (before the command of that tick acts) and the
        commanded acceleration u[k] = r_ddot[k] + v[k].

    Notes
    -----
    u[k] = r_ddot[k] + C(z) e[k], e[k] = r[k] - q[k], held for one period on
    q'' = u + d (exact zero-order-hold transition).
    """
    del r_dot
    rr = np.asarray(r, dtype=float)
    aa = np.asarray(r_ddot, dtype=float)
    dd = np.broadcast_to(np.asarray(disturbance, dtype=float), rr.shape)
    A, B = double_integrator_zoh(filt.Ts)
    b, a = filt.b, filt.a
    q = np.empty_like(rr)
    u = np.empty_like(rr)
    x = np.array([q0, v0])
    s1 = s2 = s3 = 0.0
    for k in range(rr.size):
        q[k] = x[0]
        ek = rr[k] - x[0]
        vk = b[0] * ek + s1
        s1 = b[1] * ek - a[1] * vk + s2
        s2 = b[2] * ek - a[2] * vk + s3
        s3 = b[3] * ek - a[3] * vk
        u[k] = vk + (aa[k] if feedforward else 0.0)
        x = A @ x + B * (u[k] + dd[k])
    return q, u
