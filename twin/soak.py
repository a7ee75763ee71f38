"""Soak: simulated random navigation on the live twin, faster than real time.

A clinician's session compressed: random field targets (80 or 100 mT), each planned and
executed, a dwell, now and then a velocity jog, a controlled STOP mid-move and a reset, or
a new target mid-move that replaces the one under way.  Checked throughout: no non-finite
value in the state, no joint beyond its hard limits (and none beyond its soft limits or
the zeta-phi bound by more than the servo's following error; the reference's own excess
over them is reported apart), no fault, and the process's memory flat.

Each target is planned the way the console's worker plans it, ahead of the reference
while the loop runs on, and joined at its tick (:func:`run`).

``python -m twin.soak --minutes 60`` is the hour of issue #8 (``make soak``); the tests
run a few simulated minutes.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from twin.config import SuiteConfig
from twin.live import LiveTwin, StalePlan, Unreachable


def rss_bytes() -> int:
    """Resident set size of this process (Linux /proc), bytes."""
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


@dataclass
class SoakReport:
    simulated_s: float = 0.0
    wall_s: float = 0.0
    targets: int = 0
    unreachable: int = 0
    stops: int = 0
    replacements: int = 0
    jogs: int = 0
    joined_moving: int = 0  # plans made ahead of a moving reference, joined at their tick
    superseded: int = 0  # plans dropped by a STOP (or a fault) while they waited
    stale_plans: int = 0  # plans refused at their tick although nothing changed the motion
    nonfinite: int = 0
    hard_limit_crossings: int = 0
    soft_limit_excess_max: float = 0.0
    soft_limit_excess_where: str = ""
    bound_excess_max_m: float = 0.0
    reference_soft_limit_excess_max: float = 0.0
    reference_soft_limit_excess_where: str = ""
    reference_bound_excess_max_m: float = 0.0
    reference_bound_excess_where: str = ""
    faults: list[str] = field(default_factory=list)
    field_min_during_moves_T: float = math.inf
    rss_start_bytes: int = 0
    rss_end_bytes: int = 0
    rss_slope_bytes_per_sim_hour: float = 0.0

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)


def _joint(i: int) -> str:
    return f"{('left', 'right')[i // 3]}.{('zeta', 'theta', 'phi')[i % 3]}"


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


# the range of the console's planning lead (app.supervisor.Supervisor.plan_lead_s clamps
# to it): how far ahead of a moving reference the worker joins a plan computed off the loop
LEAD_RANGE_S = (0.05, 1.0)


def run(
    cfg: SuiteConfig,
    minutes: float = 60.0,
    seed: int = 1,
    dwell_s: tuple = (1.0, 6.0),
    progress=None,
    stop_share: float = 0.1,
    replace_share: float = 0.1,
    stop_waiting_share: float = 0.05,
) -> SoakReport:
    """Run ``minutes`` of simulated navigation; returns the report (never raises on a
    safety finding: it counts it).  ``stop_share`` of the targets are interrupted by a
    STOP, ``replace_share`` by a new target, mid-move; ``stop_waiting_share`` of the plans
    by a STOP while they wait for their tick.

    Targets go the way the console's worker takes them (app/worker.py): planned from
    :meth:`LiveTwin.planning_start` with a lead drawn from :data:`LEAD_RANGE_S`, while the
    loop runs on for that lead, and started on the tick the plan joins.  A STOP or a fault
    in between supersedes the waiting plan, as the supervisor's motion epoch and latch do;
    a plan refused at its tick although nothing changed the motion is counted
    (``stale_plans``: a finding).  Plans are computed in line here, so they are never late
    for their tick: the worker's replanning of late plans is tested apart
    (tests/app/test_supervisor.py)."""
    rng = np.random.default_rng(seed)
    twin = LiveTwin(cfg)
    rep = SoakReport()
    block = twin.planner_ticks
    period = twin.period_s
    zb = cfg.manipulator.zeta_phi_bound
    rss_t, rss_v = [], []
    rep.rss_start_bytes = rss_bytes()
    t_wall = time.perf_counter()
    twin.advance(block)
    twin.hold()
    t_end = twin.time_s + minutes * 60.0
    next_event = 0.0
    stop_pending = None
    replace_pending = None
    on_arc = False
    # a plan made ahead, waiting for its tick: (plan, join time, mid-move replacement?)
    waiting: tuple[dict, float, bool] | None = None

    def plan_ahead(replacing: bool) -> bool:
        nonlocal waiting, stop_pending
        mag = float(rng.choice(cfg.target.field_magnitude_choices_T))
        lead = float(rng.uniform(*LEAD_RANGE_S))
        ps = twin.planning_start(lead)
        try:
            plan = twin.plan_field(_random_direction(rng), magnitude_T=mag, start=ps)
        except Unreachable:
            rep.unreachable += 1
            return False
        # at rest a plan joins whenever it is ready: the loop runs on for its planning time
        join_s = ps.time_s if ps.time_s > twin.time_s else twin.time_s + lead
        waiting = (plan, join_s, replacing)
        if stop_pending is None and rng.random() < stop_waiting_share:
            stop_pending = float(rng.uniform(twin.time_s, join_s))
        return True

    def join(plan: dict, replacing: bool) -> None:
        nonlocal on_arc, next_event, stop_pending, replace_pending
        t = twin.time_s
        moving = bool(np.any(twin.ref_v))
        try:
            twin.start_plan(plan)
        except StalePlan:
            rep.stale_plans += 1
            return
        rep.joined_moving += moving
        on_arc = bool(plan["arc"])
        if replacing:
            rep.replacements += 1
        else:
            rep.targets += 1
            u = rng.random()
            if u < stop_share:
                stop_pending = t + rng.uniform(0.1, 0.9) * plan["duration_s"]
            elif u < stop_share + replace_share:
                replace_pending = t + rng.uniform(0.2, 0.8) * plan["duration_s"]
        next_event = t + plan["duration_s"] + rng.uniform(*dwell_s)

    b = 0
    while twin.time_s < t_end - 1e-9:
        t = twin.time_s
        if twin.mode == "fault":
            rep.faults.append(f"{t:.2f} s: {twin.fault_reason}")
            twin.hold()
            if waiting is not None:  # refused at its tick (latched), as in the worker
                waiting = None
                rep.superseded += 1
        if stop_pending is not None and t >= stop_pending:
            twin.stop()
            rep.stops += 1
            stop_pending = None
            if waiting is not None:  # superseded, as the supervisor's epoch does
                waiting = None
                rep.superseded += 1
        if waiting is not None and t >= waiting[1] - 1e-9:
            plan, _, replacing = waiting
            waiting = None
            join(plan, replacing)
        if replace_pending is not None and t >= replace_pending and waiting is None:
            replace_pending = None
            if twin.mode == "moving":
                plan_ahead(replacing=True)
        if t >= next_event and twin.mode in ("ready", "stopped") and waiting is None:
            if twin.mode == "stopped":
                twin.hold()
            u = rng.random()
            if u < 0.1:
                m = ("left", "right")[rng.integers(2)]
                j = ("zeta", "theta", "phi")[rng.integers(3)]
                i = ("zeta", "theta", "phi").index(j)
                v = float(rng.choice([-1.0, 1.0]) * twin.v_jog[i])
                twin.jog(m, j, velocity=v)
                on_arc = False
                rep.jogs += 1
                next_event = t + 0.25
            elif not plan_ahead(replacing=False):
                next_event = t + 0.1
        n = block
        if waiting is not None:  # stop on the waiting plan's tick, as the worker does
            n = min(n, max(1, round((waiting[1] - twin.time_s) / period)))
        twin.advance(n)
        snap = twin.snapshot()
        t = twin.time_s
        q = twin.sim.joint_positions.reshape(6)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(snap["field_T"]))):
            rep.nonfinite += 1
        if np.any(q < twin.hard_lo) or np.any(q > twin.hard_hi):
            rep.hard_limit_crossings += 1
        motion = type(twin.motion).__name__
        ex6 = np.maximum(q - twin.soft_hi, twin.soft_lo - q)
        if ex6.max() > rep.soft_limit_excess_max:
            rep.soft_limit_excess_max = float(ex6.max())
            rep.soft_limit_excess_where = f"{_joint(int(np.argmax(ex6)))} at {t:.2f} s in {motion}"
        r = twin.ref_r
        rx6 = np.maximum(r - twin.soft_hi, twin.soft_lo - r)
        if rx6.max() > rep.reference_soft_limit_excess_max:
            rep.reference_soft_limit_excess_max = float(rx6.max())
            rep.reference_soft_limit_excess_where = (
                f"{_joint(int(np.argmax(rx6)))} at {t:.2f} s in {motion}"
            )
        for side in range(2):
            ex = q[3 * side] - zb.zeta_max(float(q[3 * side + 2]))
            rep.bound_excess_max_m = max(rep.bound_excess_max_m, float(ex))
            ex = r[3 * side] - zb.zeta_max(float(r[3 * side + 2]))
            if ex > rep.reference_bound_excess_max_m:
                rep.reference_bound_excess_max_m = float(ex)
                rep.reference_bound_excess_where = (
                    f"{('left', 'right')[side]} at {t:.2f} s in {motion}"
                )
        if twin.mode == "moving" and on_arc:
            rep.field_min_during_moves_T = min(
                rep.field_min_during_moves_T, snap["field_magnitude_T"]
            )
        twin.recording_chunk()  # a console would write it to disk; here it is dropped
        if b % 500 == 0:
            rss_t.append(twin.time_s)
            rss_v.append(rss_bytes())
            if progress is not None:
                progress(1.0 - (t_end - t) / (minutes * 60.0))
        b += 1
    rep.simulated_s = twin.time_s
    rep.wall_s = time.perf_counter() - t_wall
    rep.rss_end_bytes = rss_bytes()
    if len(rss_t) >= 3:
        # slope over the second half (after caches and the allocator have warmed up)
        h = len(rss_t) // 2
        slope = np.polyfit(np.array(rss_t[h:]), np.array(rss_v[h:], float), 1)[0]
        rep.rss_slope_bytes_per_sim_hour = float(slope * 3600.0)
    return rep


def main(argv: list[str] | None = None) -> int:
    from twin.config import DEFAULT_SUITE, load_suite  # noqa: PLC0415

    ap = argparse.ArgumentParser(prog="python -m twin.soak", description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="simulated minutes")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    rep = run(
        load_suite(DEFAULT_SUITE),
        args.minutes,
        args.seed,
        progress=lambda f: print(f"soak {100 * f:5.1f} %", file=sys.stderr),
    )
    print(rep.to_json())
    ok = (
        rep.nonfinite == 0
        and rep.hard_limit_crossings == 0
        and not rep.faults
        and rep.stale_plans == 0
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
