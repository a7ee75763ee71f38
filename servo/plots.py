"""Figures of the experiments in the style of the paper's Figs. 8-11 (matplotlib, Agg).

:func:`plot_experiment` draws three stacked panels: reference, load and motor position
(Fig. 8: blue reference, green at the motor, red at the load), the tracking error
reference - load (Fig. 9) and the motor torque (Fig. 10; with the PID controller it is
the kind of torque Fig. 11 shows).  Angles are shown in degrees, zeta in millimetres.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot_experiment(res: Any, path: str | Path, dpi: int = 90) -> Path:
    """Write the figure of an :class:`~servo.experiments.ExperimentResult` to a PNG.

    Parameters
    ----------
    res : ExperimentResult
    path : str or Path
        Output file (PNG).
    dpi : int
        Resolution; the default keeps the file small (about 50-100 kB).

    Returns
    -------
    Path
    """
    scale, unit = (1e3, "mm") if res.unit == "m" else (180.0 / math.pi, "deg")
    t = res.t_s
    fig, ax = plt.subplots(3, 1, figsize=(7.0, 7.0), sharex=True)
    ax[0].plot(t, res.reference * scale, color="tab:blue", lw=1.0, label="reference")
    ax[0].plot(t, res.reference_planned * scale, color="tab:blue", lw=0.8, ls="--", label="planned")
    ax[0].plot(t, res.position_motor * scale, color="tab:green", lw=1.0, label="at motor")
    ax[0].plot(t, res.position_load * scale, color="tab:red", lw=1.0, label="at load")
    ax[0].set_ylabel(f"{res.joint} [{unit}]")
    ax[0].legend(loc="best", fontsize=8)
    ax[1].plot(t, (res.reference - res.position_load) * scale, color="tab:red", lw=0.8)
    ax[1].set_ylabel(f"error ref - load [{unit}]")
    ax[2].plot(t, res.torque_motor_Nm, color="k", lw=0.6, label="delivered")
    ax[2].set_ylabel("motor torque [N m]")
    ax[2].set_xlabel("t [s]")
    m = res.metrics
    parts = []
    if m.rise_time_s is not None:
        parts.append(f"rise {m.rise_time_s * 1e3:.0f} ms")
    if m.settling_time_s is not None:
        parts.append(f"settle {m.settling_time_s * 1e3:.0f} ms")
    if m.steady_state_error is not None and res.kind == "step":
        parts.append(f"ss err {m.steady_state_error * scale:.3g} {unit}")
    if m.max_tracking_error is not None:
        parts.append(f"max err {m.max_tracking_error * scale:.3g} {unit}")
    if m.torque_hf_rms_Nm is not None:
        parts.append(f"torque hf rms {m.torque_hf_rms_Nm:.3g} N m")
    what = f"{res.kind} {res.manipulator}.{res.joint}, {res.controller.upper()}"
    ax[0].set_title(what + ("\n" + ", ".join(parts) if parts else ""), fontsize=9)
    for a in ax:
        a.grid(True, lw=0.3)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
