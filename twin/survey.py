"""The figures of docs/magnetics.md, measured again by one command each.

``python -m twin.survey ik [--config FILE]``
    :func:`ik_directions`: 1000 seeded random directions (seed 2024) solved cold from home
    at 80 and 100 mT, each success checked against magpylib; and :func:`ik_continuity`,
    full circles of the target about z and y in 1 deg steps, each solved from the last.

``python -m twin.survey turns [--config FILE] [--n N] [--seed S] [--angle-deg A]``
    Two surveys of :func:`twin.fieldpath.plan_rotation` at the default magnitude:
    :func:`preset_pairs`, the console's anatomical presets, each reached from home, then
    every other preset from there (90 turns); and :func:`random_turns`, a chain of random
    targets, each solved from the previous one's joints, and from each a turn toward
    another random direction (or of a fixed angle about a random axis): the ETA, the field
    along the path and, for a turn that dead-ends, whether a reachable direction was
    offered.

``python -m twin.survey loads [--config FILE] [--n N] [--seed S]``
    :func:`magnetic_loads`: the force between the magnets at home (the kernel's against
    magpylib's getFT), the largest magnetic joint loads and motor torques over N solved
    80 mT poses (default 200, seed 11), and the first-order surrogate's error at N/2 of
    them with every joint moved by one planner period at full speed, random signs.

``python -m twin.survey rotation [--config FILE]``
    :func:`rotation_90`: the 90 deg turn of Item 3, +y to +z at 80 mT, from the solved
    +y pose: its ETA, waypoints and servo samples, the smallest |B| and the largest
    angle off the arc along them, and the peak velocity and acceleration over the
    limits.

All print JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from twin.config import DEFAULT_SUITE, SuiteConfig, load_suite
from twin.fieldpath import check_path, plan_rotation
from twin.ik import random_directions, solve
from twin.kinematics import JOINTS

#: The console's presets (static/js/console.js's AXIAL, head and feet; a test keeps the
#: two the same), world frame of CONTRACT.md.
PRESETS: dict[str, tuple[float, float, float]] = {
    "anterior": (0, 1, 0), "posterior": (0, -1, 0), "left": (-1, 0, 0), "right": (1, 0, 0),
    "head": (0, 0, 1), "feet": (0, 0, -1), "anterior-left": (-1, 1, 0),
    "anterior-right": (1, 1, 0), "posterior-left": (-1, -1, 0), "posterior-right": (1, -1, 0),
}  # fmt: skip


def preset_pairs(cfg: SuiteConfig) -> dict:
    """Every preset from home, then every other preset from there."""
    refused = []
    n = 0
    for a, da in PRESETS.items():
        first = plan_rotation(cfg, np.zeros((2, 3)), da)
        if not first.success:
            refused.append({"from": "home", "to": a, "reason": first.reason})
            continue
        for b, db in PRESETS.items():
            if b == a:
                continue
            n += 1
            p = plan_rotation(cfg, first.joints[-1], db)
            if not p.success:
                refused.append({"from": a, "to": b, "reason": p.reason})
    return {"turns": n, "refused": len(refused), "which": refused}


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _turned(b: np.ndarray, angle: float, rng: np.random.Generator) -> np.ndarray:
    """``b`` turned by ``angle`` about a random axis perpendicular to it."""
    a = np.cross(b, rng.normal(size=3))
    a /= np.linalg.norm(a)
    return math.cos(angle) * b + math.sin(angle) * a


def random_turns(
    cfg: SuiteConfig, n: int = 100, seed: int = 7, angle_rad: float | None = None
) -> dict:
    """``n`` turns from a seeded chain of random poses (see the module docstring)."""
    rng = np.random.default_rng(seed)
    q = np.zeros((2, 3))
    planned, etas, min_field, off_arc = 0, [], math.inf, 0.0
    dead_ends = []
    for _ in range(n):
        s = solve(cfg, _unit(rng.normal(size=3)), current=q)
        if not s.success:
            continue
        q = s.joints
        if angle_rad is None:
            g = _unit(rng.normal(size=3))
        else:
            g = _turned(s.direction, angle_rad, rng)
        p = plan_rotation(cfg, q, g)
        if p.success:
            planned += 1
            c = check_path(cfg, p)
            etas.append(p.duration_s)
            min_field = min(min_field, c.min_field_T)
            off_arc = max(off_arc, c.max_off_arc_rad)
        else:
            dead_ends.append({"reason": p.reason, "offered": p.reachable_direction is not None})
    return {
        "turns": planned + len(dead_ends),  # chain poses the IK could not solve are skipped
        "planned": planned,
        "eta_s": {"median": float(np.median(etas)), "max": float(np.max(etas))} if etas else None,
        "min_field_T": min_field,
        "max_off_arc_deg": math.degrees(off_arc),
        "refused": len(dead_ends),
        "refused_with_an_offer": sum(d["offered"] for d in dead_ends),
        "which": dead_ends,
    }


def ik_directions(cfg: SuiteConfig, n: int = 1000, seed: int = 2024) -> dict:
    """Cold solves from home of ``n`` random directions at 80 and 100 mT (issue #4 item
    1): successes, the worst direction and magnitude error by magpylib, the solve times
    (all solves; a failure includes its nearest-direction search) and, of the failures,
    the best field reached (min, median, max)."""
    import magpylib as magpy  # noqa: PLC0415 - the independent check, not the solver

    from twin.magnetics import magnets, to_magpylib  # noqa: PLC0415

    out = {}
    for mag in (0.08, 0.10):
        ok, worst_dir, worst_mag, times, best = 0, 0.0, 0.0, [], []
        for d in random_directions(n, seed):
            r = solve(cfg, d, magnitude_T=mag)
            times.append(r.solve_time_s)
            if not r.success:
                best.append(r.magnitude_T)
                continue
            ok += 1
            B = magpy.getB(to_magpylib(magnets(cfg, r.joints)), r.point_m, sumup=True)
            c = float(np.clip(B @ d / np.linalg.norm(B), -1.0, 1.0))
            worst_dir = max(worst_dir, math.degrees(math.acos(c)))
            worst_mag = max(worst_mag, abs(float(np.linalg.norm(B)) - mag) / mag)
        out[f"{mag * 1e3:.0f}_mT"] = {
            "success": ok,
            "of": n,
            "worst_direction_error_deg": worst_dir,
            "worst_magnitude_error": worst_mag,
            "time_median_ms": 1e3 * float(np.median(times)),
            "time_p99_ms": 1e3 * float(np.percentile(times, 99)),
            "failed_best_mT": [1e3 * float(f(best)) for f in (np.min, np.median, np.max)]
            if best
            else None,
        }
    return out


def ik_continuity(cfg: SuiteConfig) -> dict:
    """Full circles of the target about z and y in 1 deg steps (issue #4 item 5), each
    solved from the previous solution: failures and the largest joint step per degree."""
    worst = np.zeros(3)
    failed = 0
    for axis in ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)):
        a = np.array(axis)
        e1 = _unit(np.cross(a, [0.3, 0.5, 0.7]))
        e2 = np.cross(a, e1)
        q = None
        for k in range(361):
            t = math.radians(k)
            r = solve(cfg, math.cos(t) * e1 + math.sin(t) * e2, current=q, restarts=q is None)
            if not r.success:
                failed += 1
                continue
            if q is not None:
                worst = np.maximum(worst, np.abs(r.joints - q).max(axis=0))
            q = r.joints
    return {
        "failed_steps": failed,
        "max_step_per_deg": {
            "zeta_mm": 1e3 * float(worst[0]),
            "theta_deg": math.degrees(float(worst[1])),
            "phi_deg": math.degrees(float(worst[2])),
        },
    }


def magnetic_loads(cfg: SuiteConfig, n: int = 200, seed: int = 11) -> dict:
    """The magnetic loads of docs/magnetics.md ("Against the motors", the surrogate)."""
    import magpylib as magpy  # noqa: PLC0415

    from twin import magnetics as mg  # noqa: PLC0415

    home = np.zeros((2, 3))
    left, right = mg.to_magpylib(mg.magnets(cfg, home))
    f_ref, _ = magpy.getFT(left, right, meshing=(30, 30, 28))  # on the right magnet
    ft = mg.force_torque(cfg, home)
    rated = np.array([cfg.manipulator.joints[j].motor.rated_torque_Nm for j in JOINTS])
    poses = []
    for d in random_directions(n, seed):
        r = solve(cfg, d, nearest_direction=False)
        if r.success:
            poses.append(r.joints)
    torques = [mg.joint_torques(cfg, q) for q in poses]  # (2, 3) each, solved once
    loads = np.array([np.abs(t).max(axis=0) for t in torques])
    motors = np.array([np.abs(mg.motor_torques(cfg, t)).max(axis=0) for t in torques])
    # one planner period at full speed on every joint, random signs (20 ms x v_max)
    period = cfg.servo.planner_period_s
    step = np.array([cfg.manipulator.joints[j].limits.velocity_max for j in JOINTS]) * period
    rng = np.random.default_rng(seed + 1)
    errs = []
    for q in poses[: max(1, len(poses) // 2)]:
        t0, q_lin, jac = mg.magnetic_surrogate(cfg, q)
        dq = np.tile(step, 2) * rng.choice([-1.0, 1.0], size=6)
        exact = mg.joint_torques(cfg, (q_lin + dq).reshape(2, 3))
        errs.append(np.abs(t0 + jac @ dq - exact).max(axis=0))
    e = np.array(errs)
    return {
        "home_force_on_right_N": {
            "kernel": ft.force_N[1].tolist(),
            "getFT": np.asarray(f_ref).tolist(),
        },
        "poses_solved": len(poses),
        "largest_joint_load": dict(zip(JOINTS, loads.max(axis=0).tolist(), strict=True)),
        "largest_motor_torque_Nm": dict(zip(JOINTS, motors.max(axis=0).tolist(), strict=True)),
        "rated_motor_torque_Nm": dict(zip(JOINTS, rated.tolist(), strict=True)),
        "surrogate_step": dict(zip(JOINTS, step.tolist(), strict=True)),
        "surrogate_error": {
            "poses": len(errs),
            "largest": dict(zip(JOINTS, e.max(axis=0).tolist(), strict=True)),
            "p95": dict(zip(JOINTS, np.percentile(e, 95, axis=0).tolist(), strict=True)),
        },
    }


def rotation_90(cfg: SuiteConfig) -> dict:
    """Item 3's turn, +y to +z at the default magnitude, measured along its samples."""
    start = solve(cfg, [0, 1, 0])
    p = plan_rotation(cfg, start.joints, [0, 0, 1])
    if not p.success:
        return {"success": False, "reason": p.reason}
    c = check_path(cfg, p)
    return {
        "success": True,
        "eta_s": p.duration_s,
        "waypoints": len(p.times_s),
        "servo_samples": len(c.t_s),
        "min_field_T": c.min_field_T,
        "max_off_arc_deg": math.degrees(c.max_off_arc_rad),
        "max_velocity_ratio": c.max_velocity_ratio,
        "max_acceleration_ratio": c.max_acceleration_ratio,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m twin.survey",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("what", choices=("ik", "turns", "loads", "rotation"))
    ap.add_argument("--config", default=str(DEFAULT_SUITE))
    ap.add_argument("--n", type=int, default=None, help="directions (ik: 1000) or turns (100)")
    ap.add_argument("--seed", type=int, default=None, help="the seed (ik 2024, turns 7)")
    ap.add_argument("--angle-deg", type=float, default=None, help="turns: a fixed turn angle")
    args = ap.parse_args(argv)
    if args.n is not None and args.n < 1:
        ap.error(f"--n must be >= 1; got {args.n}")
    if args.angle_deg is not None and not (0.0 < args.angle_deg <= 180.0):
        ap.error(f"--angle-deg must be in (0, 180]; got {args.angle_deg}")
    cfg = load_suite(args.config)
    if args.what == "loads":
        out = magnetic_loads(cfg, args.n or 200, 11 if args.seed is None else args.seed)
    elif args.what == "rotation":
        out = rotation_90(cfg)
    elif args.what == "ik":
        n, seed = args.n or 1000, 2024 if args.seed is None else args.seed
        out = {"directions": ik_directions(cfg, n, seed), "continuity": ik_continuity(cfg)}
    else:
        n, seed = args.n or 100, 7 if args.seed is None else args.seed
        angle = None if args.angle_deg is None else math.radians(args.angle_deg)
        out = {
            "presets": preset_pairs(cfg),
            "random": random_turns(cfg, n, seed, angle),
        }
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
