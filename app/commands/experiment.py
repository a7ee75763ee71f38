"""``mns experiment step|sine``: the paper's Sec. V experiments on the twin (CONTRACT.md).

Bad arguments exit 2 with one line naming what was wrong; with ``--json`` exactly one
JSON object goes to stdout (progress goes to stderr).  The default config is
``configs/fixture.toml``, the paper's test fixture (CONTRACT.md names no default for this
command; the experiments of Sec. V were run on the fixture).
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
from pathlib import Path

from app.commands import plot_path
from servo.sources import ConfigError

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "fixture.toml"
#: Runs longer than this (simulated seconds) print their progress on stderr.
PROGRESS_AFTER_S = 2.0


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--joint", required=True, choices=("zeta", "theta", "phi"), help="the moving joint"
    )
    amp = p.add_mutually_exclusive_group(required=True)
    amp.add_argument(
        "--amplitude-deg",
        type=float,
        metavar="A",
        help="step size or sine peak, degrees (theta, phi)",
    )
    amp.add_argument(
        "--amplitude-mm", type=float, metavar="A", help="step size or sine peak, millimetres (zeta)"
    )
    p.add_argument(
        "--manipulator",
        default="left",
        choices=("left", "right"),
        help="the manipulator (default left; the fixture has only left)",
    )
    p.add_argument(
        "--controller",
        default="ctc",
        choices=("ctc", "pid"),
        help="computed torque with C(z) of eq. (13) (default) or the PID baseline",
    )
    p.add_argument(
        "--move-time",
        type=float,
        metavar="S",
        help="step: the shaped move's duration, s (default: the fastest the "
        "joint's velocity and acceleration limits allow)",
    )
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="run length after t = 0, s (step default 1 s; sine default cycles / frequency)",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="fixture or suite TOML (default configs/fixture.toml)",
    )
    p.add_argument(
        "--sample-rate",
        type=float,
        metavar="HZ",
        help="rate of the reported samples, Hz (default the servo rate); taken as the "
        "servo rate over the nearest whole number, which the JSON's sample_rate_hz says",
    )
    p.add_argument(
        "--json", action="store_true", help="print one JSON object (CONTRACT.md) on stdout"
    )
    p.add_argument(
        "--plot",
        type=plot_path,
        metavar="PNG",
        help="draw reference/load/motor, error and motor torque (Figs. 8-11)",
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "experiment",
        help="run the paper's step and sine experiments on the twin",
        description="Step and sine experiments of Sec. V on the simulated twin.",
    )
    kinds = p.add_subparsers(dest="kind", required=True, parser_class=type(p))
    step = kinds.add_parser("step", help="a step, shaped by the planner like any move")
    _add_common(step)
    step.set_defaults(func=run)
    sine = kinds.add_parser("sine", help="tracking q0 + A sin(2 pi f t)")
    _add_common(sine)
    sine.add_argument("--frequency", type=float, required=True, metavar="HZ", help="Hz")
    sine.add_argument("--cycles", type=int, default=3, metavar="N", help="periods (default 3)")
    sine.set_defaults(func=run)


def _amplitude_si(args: argparse.Namespace) -> float:
    if args.joint == "zeta":
        if args.amplitude_mm is None:
            raise ConfigError("--joint zeta takes --amplitude-mm, not --amplitude-deg")
        a = args.amplitude_mm * 1e-3
    else:
        if args.amplitude_deg is None:
            raise ConfigError(f"--joint {args.joint} takes --amplitude-deg, not --amplitude-mm")
        a = math.radians(args.amplitude_deg)
    if not math.isfinite(a) or a == 0.0:
        raise ConfigError("the amplitude must be finite and nonzero")
    return a


class _Progress:
    def __init__(self, label: str) -> None:
        self.label = label
        self.next = 0.1

    def __call__(self, frac: float) -> None:
        if frac >= self.next or frac >= 1.0:
            print(f"{self.label}: {100 * frac:3.0f} %", file=sys.stderr, flush=True)
            while self.next <= frac:
                self.next += 0.1


def run(args: argparse.Namespace) -> int:
    from servo.experiments import ExperimentError, run_experiment
    from twin.config import SuiteConfig, load_config
    from twin.magnetics import magnetic_surrogate

    path = args.config if args.config is not None else DEFAULT_CONFIG
    if not Path(path).is_file():
        raise ConfigError(f"--config {path}: no such file")
    amplitude = _amplitude_si(args)
    cfg = load_config(path)
    kind = args.kind
    frequency = getattr(args, "frequency", None)
    cycles = getattr(args, "cycles", 3)
    run_s = (
        args.duration
        if args.duration is not None
        else (1.0 if kind == "step" else cycles / frequency if frequency and frequency > 0 else 0.0)
    )
    progress = _Progress(f"experiment {kind} {args.joint}") if run_s > PROGRESS_AFTER_S else None
    surrogate = None
    if isinstance(cfg, SuiteConfig):
        # issue #3 item 5: the other manipulator's magnetic torque acts on the suite
        # (servo may not import twin: the callable is handed down)
        surrogate = functools.partial(magnetic_surrogate, cfg)
    try:
        res = run_experiment(
            cfg,
            kind=kind,
            joint=args.joint,
            amplitude=amplitude,
            manipulator=args.manipulator,
            controller=args.controller,
            move_time=args.move_time if kind == "step" else None,
            duration=args.duration,
            frequency=frequency,
            cycles=cycles,
            sample_rate=args.sample_rate,
            progress=progress,
            config_name=str(path),
            surrogate=surrogate,
        )
    except ExperimentError as exc:
        raise ConfigError(str(exc)) from None
    if args.plot is not None:
        from servo.plots import plot_experiment

        plot_experiment(res, args.plot)
    if args.json:
        sys.stdout.write(res.to_json() + "\n")
    else:
        _print_summary(res)
    return 0


def _print_summary(res) -> None:
    unit = res.unit
    scale, shown = (1e3, "mm") if unit == "m" else (180.0 / math.pi, "deg")
    m = res.metrics
    print(f"{res.kind} {res.manipulator}.{res.joint} ({res.controller}) on {res.config}")

    def fmt(v, k=1.0, u=""):
        return "n/a" if v is None else f"{v * k:.4g}{u}"

    print(f"  rise time          {fmt(m.rise_time_s, 1e3, ' ms')}")
    print(f"  settling time (1%) {fmt(m.settling_time_s, 1e3, ' ms')}")
    print(f"  overshoot          {fmt(m.overshoot_pct, 1.0, ' %')}")
    print(f"  steady-state error {fmt(m.steady_state_error, scale, ' ' + shown)}")
    print(f"  max tracking error {fmt(m.max_tracking_error, scale, ' ' + shown)}")
    print(f"  torque rms         {fmt(m.torque_rms_Nm, 1.0, ' N m')}")
    print(f"  torque hf rms      {fmt(m.torque_hf_rms_Nm, 1.0, ' N m')}")
