"""``mns bench``: the benchmarks, each figure beside its peer's (issue #8).

Sections (``--only`` picks some):

- ``twin``: the dual-manipulator twin (full plants, friction, magnetics, both servos at
  2 kHz) as a real-time factor on one core, against a hand-written ``solve_ivp`` loop;
  with the kernel alone, the live twin's loop, and the servo through the Plant boundary
  (servo.plant, tick by tick from Python: a drive adapter's path);
- ``ik``: warm and cold inverse solves against scipy.optimize + magpylib objects;
- ``plan``: field plans (the live benchmark's targets) alone, from rest and while
  moving: what the console's planning thread needs before a move can start;
- ``retarget``: new targets while a move runs, from several poses and moments: how
  many are refused for the stop that would join them (a change of mind mid-move);
- ``live``: a real console server under load (telemetry clients and REST requests):
  loop period histogram, deadline misses, REST latency, command-to-first-motion,
  telemetry age (see :mod:`app.loadbench`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

SECTIONS = ("twin", "ik", "plan", "retarget", "live")
#: the longest run either option may ask for, s (a day)
MAX_SECONDS = 86400.0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bench", help="benchmarks against their peers", description=__doc__.split("\n")[0]
    )
    p.add_argument("--config", default=None, help="suite config (default configs/suite.toml)")
    p.add_argument(
        "--only", action="append", choices=SECTIONS, help="run only this section (repeatable)"
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=20.0,
        help="simulated seconds of the twin benchmark (default 20)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=5,
        help="timed runs of each twin figure, the median reported (default 5)",
    )
    p.add_argument(
        "--live-seconds",
        type=float,
        default=60.0,
        help="wall seconds of the live-loop benchmark (default 60; issue #8 asks 600)",
    )
    p.add_argument(
        "--clients", type=int, default=20, help="telemetry clients of the live benchmark"
    )
    p.add_argument("--rps", type=float, default=50.0, help="REST requests per second (live)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from twin.config import DEFAULT_SUITE, load_suite  # noqa: PLC0415

    for opt, v in (("--seconds", args.seconds), ("--live-seconds", args.live_seconds)):
        if not (math.isfinite(v) and 0 < v <= MAX_SECONDS):
            print(f"mns bench: error: {opt} must be in (0, {MAX_SECONDS:g}]; got {v!r}",
                  file=sys.stderr)  # fmt: skip
            return 2
    if not 1 <= args.repeats <= 100:
        print(f"mns bench: error: --repeats must be in 1..100; got {args.repeats}",
              file=sys.stderr)  # fmt: skip
        return 2
    if not 0 <= args.clients <= 200 or not (math.isfinite(args.rps) and 0 < args.rps <= 1000):
        print("mns bench: error: --clients must be in 0..200 and --rps in (0, 1000]; got "
              f"{args.clients}, {args.rps!r}", file=sys.stderr)  # fmt: skip
        return 2
    cfg = load_suite(args.config or DEFAULT_SUITE)
    only = args.only or list(SECTIONS)
    out: dict = {"cpu_count": os.cpu_count()}
    if "twin" in only:
        from twin.bench import bench  # noqa: PLC0415

        _say("bench: twin speed (and the solve_ivp peer) ...")
        out["twin"] = bench(cfg, seconds=args.seconds, repeats=args.repeats)
    if "ik" in only:
        from twin.ik import bench_ik  # noqa: PLC0415

        _say("bench: inverse kinematics (and the scipy + magpylib peer) ...")
        out["ik"] = bench_ik(cfg)
    if "plan" in only:
        from app.loadbench import TARGET_DIRECTIONS  # noqa: PLC0415
        from twin.bench import plan_speed  # noqa: PLC0415

        _say("bench: field plans alone ...")
        out["plan"] = plan_speed(cfg, TARGET_DIRECTIONS)
    if "retarget" in only:
        from twin.bench import RETARGET_DIRECTIONS, retarget_sweep  # noqa: PLC0415

        _say("bench: new targets while moving ...")
        out["retarget"] = retarget_sweep(cfg, RETARGET_DIRECTIONS)
    if "live" in only:
        from app.loadbench import live_bench  # noqa: PLC0415

        _say(f"bench: live loop under load for {args.live_seconds:g} s ...")
        out["live"] = live_bench(
            config=args.config, seconds=args.live_seconds, clients=args.clients, rps=args.rps
        )
    if args.json:
        print(json.dumps(out))
    else:
        print(_human(out))
    return 0


def _human(out: dict) -> str:
    lines = []
    if "twin" in out:
        t = out["twin"]

        def rtf(k: str) -> str:
            lo, hi = t[k]["real_time_factor_range"]
            return f"{t[k]['real_time_factor']:.0f}x ({lo:.0f}-{hi:.0f})"

        lines.append(
            f"twin: {rtf('twin')} real time (kernel alone {rtf('kernel_only')}, "
            f"the live twin's loop {rtf('live_twin')}, through the Plant boundary "
            f"{rtf('through_boundary')}; medians of "
            f"{len(t['twin']['real_time_factors'])} runs, their range); "
            f"solve_ivp peer {t['peer_solve_ivp']['real_time_factor']:.3f}x; "
            f"ratio {t['ratio_twin_to_peer']:.0f}"
        )
    if "ik" in out:
        lines.append("ik: " + json.dumps(out["ik"]))
    if "plan" in out:
        p = out["plan"]
        lines.append(
            "plan: from rest median {:.1f} ms, p95 {:.1f} ms; while moving median {:.1f} ms, "
            "p95 {:.1f} ms (n = {}, {}; {} refused)".format(
                1e3 * p["from_rest"]["median_s"], 1e3 * p["from_rest"]["p95_s"],
                1e3 * p["while_moving"]["median_s"], 1e3 * p["while_moving"]["p95_s"],
                p["from_rest"]["n"], p["while_moving"]["n"], p["refused"],
            )
        )  # fmt: skip
    if "retarget" in out:
        r = out["retarget"]
        lines.append(
            f"retarget: {r['tried']} new targets while moving: {r['made']} planned, "
            f"{r['refused_seam']} refused for the joining stop, {r['refused_other']} for "
            "the target itself"
        )
    if "live" in out:
        lines.append("live: " + json.dumps(out["live"]))
    return "\n".join(lines)
