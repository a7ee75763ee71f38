"""``mns ik``: joints of both manipulators for a field direction (CONTRACT.md).

Validation and printing only; the solve is :func:`twin.ik.solve`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from servo.sources import ConfigError


def register(subparsers) -> None:
    """Add the ``ik`` subcommand."""
    p = subparsers.add_parser(
        "ik",
        help="solve the joints of both magnets for a field direction at the target",
        description="Inverse solve: joints of both manipulators that set the field at a point "
        "to a direction (and magnitude), nearest to the current joints.",
    )
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--direction", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="field direction in the world frame (normalized)")  # fmt: skip
    g.add_argument("--directions", metavar="FILE",
                   help='JSON list of [x, y, z]; prints {"results": [...]}')  # fmt: skip
    p.add_argument("--magnitude-T", type=float, default=None, dest="magnitude_T",
                   help="|B| in T (default: the config's target.field_magnitude_T)")  # fmt: skip
    p.add_argument("--point", nargs=3, type=float, metavar=("X", "Y", "Z"), default=None,
                   help="point, m, within the navigation sphere (default: target)")  # fmt: skip
    p.add_argument("--current", metavar="FILE", default=None,
                   help="JSON file of current joints {left: {zeta, theta, phi}, right: {...}}"
                   " (default: home)")  # fmt: skip
    p.add_argument(
        "--config", default=None, help="suite configuration (default configs/suite.toml)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run, _parser=p)


def _fail(args, msg: str) -> int:
    print(f"mns ik: error: {msg}", file=sys.stderr)
    return 2


def _read_json(path: str, what: str):
    try:
        return json.loads(Path(path).read_text())
    except OSError as exc:
        raise ValueError(f"{what} {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what} {path}: not JSON ({exc.msg} at line {exc.lineno})") from None


def _directions(args) -> list[list[float]]:
    if args.direction is not None:
        return [list(args.direction)]
    data = _read_json(args.directions, "--directions")
    if not isinstance(data, list) or not data:
        raise ValueError(
            f"--directions {args.directions}: must be a non-empty JSON list of [x, y, z]"
        )
    out = []
    for i, d in enumerate(data):
        ok = isinstance(d, list) and len(d) == 3
        ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in d)
        if not ok:
            raise ValueError(
                f"--directions {args.directions}: entry {i} must be [x, y, z]; got {d!r}"
            )
        out.append([float(v) for v in d])
    return out


def _human(r: dict) -> str:
    j = r["joints"]
    lines = [
        f"direction {r['direction']} at {r['point_m']} m, {r['magnitude_target_T'] * 1e3:.1f} mT: "
        + ("ok" if r["success"] else f"FAILED ({r['reason']})"),
    ]
    for m in ("left", "right"):
        lines.append(
            f"  {m:5s} zeta {j[m]['zeta'] * 1e3:8.2f} mm"
            f"  theta {math.degrees(j[m]['theta']):8.2f} deg"
            f"  phi {math.degrees(j[m]['phi']):8.2f} deg"
        )
    b = r["field_T"]
    lines.append(
        f"  field [{b[0] * 1e3:.2f}, {b[1] * 1e3:.2f}, {b[2] * 1e3:.2f}] mT, direction error "
        f"{math.degrees(r['direction_error_rad']):.4f} deg, {r['solve_time_s'] * 1e3:.2f} ms"
    )
    if r["nearest_feasible_direction"] is not None:
        lines.append(
            f"  nearest feasible direction {[round(v, 4) for v in r['nearest_feasible_direction']]}"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``mns ik``; exit 0 if every target was reached, 1 if one failed, 2 on bad input."""
    from twin.config import DEFAULT_SUITE, load_suite
    from twin.ik import result_json, solve
    from twin.kinematics import as_joints

    cfg = load_suite(args.config or DEFAULT_SUITE)
    if not hasattr(cfg, "target"):
        raise ConfigError(f"{args.config}: mns ik needs a suite configuration")
    try:
        dirs = _directions(args)
        current = None
        if args.current is not None:
            current = as_joints(_read_json(args.current, "--current"))
        results = [
            result_json(cfg, solve(cfg, d, args.magnitude_T, args.point, current=current))
            for d in dirs
        ]
    except ValueError as exc:
        return _fail(args, str(exc).splitlines()[0])
    if args.json:
        out = results[0] if args.direction is not None else {"results": results}
        sys.stdout.write(json.dumps(out) + "\n")
    else:
        print("\n".join(_human(r) for r in results))
    return 0 if all(r["success"] for r in results) else 1
