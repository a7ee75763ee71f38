"""The twin-level fault catalogue: one fault at a time, injected into a moving suite.

Each case starts a navigation-speed move, injects the fault in the drives (the kernel's
fault inputs), runs until the machine stands still, and measures what a safety review
asks: the time to detection, the safe state reached, the alarm in words, and the motion
after detection (the deviation from standing still where the brakes hold at once, or
from the planned controlled stop otherwise).  ``python -m twin.faults`` prints the table
that docs/reliability.md carries.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass

import numpy as np

from servo import kernel as K
from twin.config import MANIPULATORS, SuiteConfig
from twin.kinematics import JOINTS
from twin.live import LiveTwin

#: (name, manipulator, joint, kernel fault code, value, what it models)
CASES = {
    "encoder_freeze": (0, 2, K.FAULT_ENC_FREEZE, 0.0, "left Phi encoder frame counter stops"),
    # twice the jump check's bound (3 servo periods at Theta's velocity limit, 0.495 rad at
    # the motor): 0.5 rad sat on it, and a joint moving the other way hid it (found through
    # the console, 2026-12-21); a smaller jump is motion to the check, see docs/reliability.md
    "encoder_jump": (0, 1, K.FAULT_ENC_JUMP, 1.0, "left Theta encoder jumps 1.0 rad at the motor"),
    "encoder_nan": (1, 2, K.FAULT_ENC_NAN, 0.0, "right Phi encoder delivers a non-finite value"),
    "amplifier_saturation": (0, 2, K.FAULT_AMP_SAT, 1.0, "left Phi amplifier limited to 1 N m"),
    "amplifier_fault": (1, 1, K.FAULT_AMP_OFF, 0.0, "right Theta amplifier drops its torque"),
}

#: a navigation move: both manipulators, all joints, about half the joints' speed limits
MOVE_GOAL = np.array([[0.08, 0.9, 0.5], [0.06, -0.8, -0.45]])


@dataclass(frozen=True)
class FaultResult:
    name: str
    what: str
    detected: bool
    detection_time_s: float | None
    mode: str
    brakes_on: bool
    standstill: bool
    alarm: str | None
    deviation_rad: float
    deviation_m: float
    speed_at_fault: float


def run_case(cfg: SuiteConfig, name: str, inject_after_s: float = 0.6) -> FaultResult:
    """Run one case of :data:`CASES` and measure it."""
    m, j, code, value, what = CASES[name]
    twin = LiveTwin(cfg)
    twin.advance(int(0.1 / twin.period_s))
    twin.hold()
    twin.move_joints(MOVE_GOAL)
    twin.advance(int(inject_after_s / twin.period_s))
    speed = float(np.max(np.abs(twin.ref_v)))
    t_inject = twin.time_s
    twin.sim.set_fault(m, j, code, value)
    twin.recording_chunk()  # start the record at the injection
    detected_at = None
    block = twin.planner_ticks
    for _ in range(int(3.0 / (block * twin.period_s))):
        twin.advance(block)
        if twin.mode == "fault" and detected_at is None:
            detected_at = twin.fault_time
        if detected_at is not None and np.max(np.abs(twin.sim.joint_velocities)) < 1e-4:
            break
    rec = twin.recording_chunk()
    t = rec["t_s"]
    load = np.stack(
        [rec[f"{mm}.{jj}.position_load"] for mm in MANIPULATORS for jj in JOINTS], axis=1
    )
    k0 = int(np.searchsorted(t, detected_at)) if detected_at is not None else 0
    moved = np.max(np.abs(load[k0:] - load[k0]), axis=0)
    return FaultResult(
        name=name,
        what=what,
        detected=detected_at is not None,
        detection_time_s=None if detected_at is None else detected_at - t_inject,
        mode=twin.mode,
        brakes_on=bool(np.all(twin.sim.modes == K.BRAKE)),
        standstill=bool(np.max(np.abs(twin.sim.joint_velocities)) < 1e-3),
        alarm=twin.alarms[-1] if twin.alarms else None,
        deviation_rad=float(max(moved[1], moved[2], moved[4], moved[5])),
        deviation_m=float(max(moved[0], moved[3])),
        speed_at_fault=speed,
    )


def main(argv: list[str] | None = None) -> int:
    from twin.config import DEFAULT_SUITE, load_suite  # noqa: PLC0415

    cfg = load_suite(DEFAULT_SUITE)
    rows = [run_case(cfg, name) for name in CASES]
    if argv and "--json" in argv:
        print(json.dumps([asdict(r) for r in rows], indent=1))
        return 0
    cols = ("fault", "speed at the fault", "detected after", "safe state",
            "motion after detection", "alarm")  # fmt: skip
    print("| " + " | ".join(cols) + " |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        det = "no" if r.detection_time_s is None else f"{r.detection_time_s * 1e3:.1f} ms"
        state = f"{r.mode}, brakes {'on' if r.brakes_on else 'off'}, " + (
            "standstill" if r.standstill else "moving"
        )
        dev = f"{math.degrees(r.deviation_rad):.3f} deg, {r.deviation_m * 1e3:.3f} mm"
        print(f"| {r.what} | {r.speed_at_fault:.2f} rad/s | {det} | {state} | {dev} | {r.alarm} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
