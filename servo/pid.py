"""The PID baseline of Sec. V as a plain reference law (documentation and kernel tests).

The paper compares its computed-torque design with a PID tuned on the fixture (Sec. V,
Fig. 11).  This module states that law once, in the discrete form the compiled kernel
implements, so the kernel can be tested sample by sample against it:

* parallel form on the joint error e = r - q (rad or m), output motor torque (N·m)::

      U(s) = kp E(s) + ki E(s)/s + kd s/(tau s + 1) E(s)

* derivative filtered with tau = ``derivative_filter_s`` (issue #3: 1 ms);
* integrator clamped to +-``integrator_limit_Nm`` (anti-windup);
* discretized at the servo period Ts, each part on its own:

  - integral by backward Euler: I[k] = clip(I[k-1] + ki Ts e[k], -I_max, +I_max);
  - derivative by pole-zero matching (as the paper discretizes C(s), Sec. V):
    pole s = -1/tau -> z = alpha = exp(-Ts/tau), zero s = 0 -> z = 1, gain set so the
    low-frequency slope equals kd:
    D[k] = alpha D[k-1] + kd (1 - alpha)/Ts (e[k] - e[k-1]);
  - u[k] = kp e[k] + I[k] + D[k].

At Ts = 0.5 ms and tau = 1 ms: alpha = exp(-0.5) = 0.606531, (1 - alpha)/Ts = 786.94 s^-1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from servo.config import PIDGains


@dataclass(frozen=True)
class PIDCoefficients:
    """Discrete coefficients of the PID law at period ``Ts``.

    Attributes
    ----------
    kp : float
        Proportional gain, N·m per rad (or per m).
    ki_Ts : float
        ki Ts, the integrator increment per unit error, N·m per rad.
    alpha : float
        Derivative filter pole exp(-Ts/tau), dimensionless.
    kd_gain : float
        kd (1 - alpha)/Ts, N·m per rad of error difference.
    integrator_limit_Nm : float
        Clamp of the integral term, N·m.
    Ts : float
        Period, s.
    """

    kp: float
    ki_Ts: float
    alpha: float
    kd_gain: float
    integrator_limit_Nm: float
    Ts: float


@dataclass(frozen=True)
class PIDState:
    """Controller memory: integral term I (N·m), derivative term D (N·m), last error."""

    integral: float = 0.0
    derivative: float = 0.0
    last_error: float = 0.0


def pid_coefficients(gains: PIDGains, Ts: float) -> PIDCoefficients:
    """Discrete coefficients of the parallel PID at period ``Ts`` (module docstring).

    Parameters
    ----------
    gains : PIDGains
        ``kp``, ``ki``, ``kd``, ``derivative_filter_s`` (tau) and
        ``integrator_limit_Nm`` from ``[controller.pid.<joint>]``.
    Ts : float
        Servo period, s.

    Returns
    -------
    PIDCoefficients
    """
    if not Ts > 0:
        raise ValueError(f"Ts must be > 0; got {Ts}")
    alpha = math.exp(-Ts / gains.derivative_filter_s)
    return PIDCoefficients(
        kp=gains.kp,
        ki_Ts=gains.ki * Ts,
        alpha=alpha,
        kd_gain=gains.kd * (1.0 - alpha) / Ts,
        integrator_limit_Nm=gains.integrator_limit_Nm,
        Ts=Ts,
    )


def pid_step(c: PIDCoefficients, state: PIDState, e: float) -> tuple[float, PIDState]:
    """One servo tick of the PID law.

    Parameters
    ----------
    c : PIDCoefficients
    state : PIDState
        Memory after tick k - 1.
    e : float
        Error e[k] = r[k] - q[k], rad or m.

    Returns
    -------
    u : float
        Motor torque command, N·m (before saturation and the amplifier inverse).
    state : PIDState
        Memory after tick k.

    Notes
    -----
    I[k] = clip(I[k-1] + ki Ts e[k], -I_max, I_max);
    D[k] = alpha D[k-1] + kd (1 - alpha)/Ts (e[k] - e[k-1]);
    u[k] = kp e[k] + I[k] + D[k].
    """
    i = min(max(state.integral + c.ki_Ts * e, -c.integrator_limit_Nm), c.integrator_limit_Nm)
    d = c.alpha * state.derivative + c.kd_gain * (e - state.last_error)
    return c.kp * e + i + d, PIDState(integral=i, derivative=d, last_error=e)


def pid_run(
    c: PIDCoefficients, e: ArrayLike, state: PIDState | None = None
) -> tuple[NDArray[np.float64], PIDState]:
    """Run the PID law over an error sequence.

    Parameters
    ----------
    c : PIDCoefficients
    e : array_like, shape (n,)
        Errors at successive ticks, rad or m.
    state : PIDState, optional
        Initial memory (default zeros: e[-1] = 0, so a nonzero e[0] kicks the derivative).

    Returns
    -------
    u : ndarray, shape (n,)
        Torque commands, N·m.
    state : PIDState
        Memory after the last tick.
    """
    st = state if state is not None else PIDState()
    x = np.asarray(e, dtype=float)
    u = np.empty_like(x)
    for k, ek in enumerate(x):
        u[k], st = pid_step(c, st, float(ek))
    return u, st
