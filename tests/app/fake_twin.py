"""A small stand-in for :class:`twin.live.LiveTwin`: the same interface, kinematics only.

Each joint follows its goal with the configured velocity and acceleration limits
(bang-bang, no plant); a stop decelerates every joint at its ``acceleration_max``, so
the stopping time is max(|v| / a_max) exactly.  ``plan_field`` maps a direction to
joints with a made-up rule (within the soft limits) and refuses directions pointing down
(y < -0.9).  Tests use it to exercise the web layer and the supervisor without the physics.

Hooks for tests: ``inject_nan`` (a NaN appears in the next snapshot) and
``following_error`` (added to every joint's following error).
"""

from __future__ import annotations

import math
import os
import time
from types import SimpleNamespace

import numpy as np

JOINTS = ("zeta", "theta", "phi")
MANIPULATORS = ("left", "right")


class Unreachable(ValueError):
    def __init__(self, reason: str, nearest: list[float] | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.nearest = nearest


class FakePlanner:
    """The stand-in's plans: a made-up rule from a direction to goal joints."""

    #: a slow planner, for the tests of planning off the loop: each plan waits until this
    #: file exists (the test opens the gate), at most 30 s
    plan_gate = os.environ.get("MNS_FAKE_PLAN_GATE")

    def __init__(self, cfg, v_max: np.ndarray, a_max: np.ndarray) -> None:
        self.cfg = cfg
        self.v_max = v_max
        self.a_max = a_max

    def plan(self, direction, magnitude_T=None, point_m=None, *, start) -> dict:
        t_end = time.monotonic() + 30.0
        while self.plan_gate and not os.path.exists(self.plan_gate) and time.monotonic() < t_end:
            time.sleep(0.01)
        q = start.r
        d = np.asarray(direction, float)
        d = d / np.linalg.norm(d)
        if d[1] < -0.9:
            raise Unreachable("the magnets cannot point the field straight down", [0.0, -0.8, 0.6])
        theta = 0.5 * math.atan2(d[0], d[2])
        # inside the soft limits (+-62 deg) for every direction, as the real IK is: a rule
        # that reached 72 deg for [0, 1, 0] drove the stand-in beyond its hard limit
        phi = 0.6 * math.asin(max(-1.0, min(1.0, d[1])))
        zeta = 0.1 * abs(float(d[0]))  # slow (0.1 m/s): moves last about a second
        goal = [zeta, theta, phi, zeta, -theta, phi]
        dq = np.abs(np.asarray(goal) - q)
        dur = float(np.max(dq / self.v_max + self.v_max / self.a_max))
        return {
            "goal": {
                m: {j: goal[3 * a + i] for i, j in enumerate(JOINTS)}
                for a, m in enumerate(MANIPULATORS)
            },
            "duration_s": dur,
            "direction": d.tolist(),
            "magnitude_T": magnitude_T or self.cfg.target.field_magnitude_T,
            "point_m": point_m or list(self.cfg.target.point_m),
            "field_path": [d.tolist()],
        }


class FakeTwin:
    def __init__(self, cfg, joints: dict | None = None) -> None:
        self.cfg = cfg
        self.period_s = cfg.servo.period_s
        self._k = 0
        lim = [cfg.manipulator.joints[j].limits for j in JOINTS]
        self.v_max = np.array([x.velocity_max for x in lim] * 2)
        self.a_max = np.array([x.acceleration_max for x in lim] * 2)
        self.v_jog = np.array([x.jog_velocity_max for x in lim] * 2)
        #: what the supervisor plans with off the loop (the real twin's FieldPlanner):
        #: made of the configuration only, so a plan cannot read the running state
        self.planner = FakePlanner(cfg, self.v_max.copy(), self.a_max.copy())
        self.q = np.zeros(6)
        if joints:
            self.q = np.array([float(joints[m][j]) for m in MANIPULATORS for j in JOINTS])
        self.v = np.zeros(6)
        self.goal: np.ndarray | None = None
        self.jog_v: np.ndarray | None = None
        self.jog_until = 0.0
        self.mode = "stopped"
        self.alarms: list[str] = []
        self.target: dict | None = None
        self.eta_end: float | None = None
        self.inject_nan = False
        self.following_error = 0.0
        self._rec: list[np.ndarray] = []

    @property
    def time_s(self) -> float:
        return self._k * self.period_s

    def joints(self) -> dict:
        return {
            m: {j: float(self.q[3 * a + i]) for i, j in enumerate(JOINTS)}
            for a, m in enumerate(MANIPULATORS)
        }

    def planning_start(self, lead_s: float = 0.0) -> SimpleNamespace:
        """Where a plan joins (the real twin predicts the reference; this one's plans
        are goals, so only the join tick matters)."""
        n = math.ceil(lead_s / self.period_s) if lead_s > 0 and np.any(self.v) else 0
        return SimpleNamespace(time_s=(self._k + n) * self.period_s, r=self.q.copy())

    def plan_field(self, direction, magnitude_T=None, point_m=None, start=None) -> dict:
        if start is None:
            start = SimpleNamespace(time_s=self.time_s, r=self.q.copy())
        return self.planner.plan(direction, magnitude_T, point_m, start=start)

    def start_plan(self, plan: dict) -> None:
        g = plan["goal"]
        self.goal = np.array([g[m][j] for m in MANIPULATORS for j in JOINTS])
        self.jog_v = None
        self.target = {k: plan[k] for k in ("direction", "magnitude_T", "point_m")}
        self.eta_end = self.time_s + plan["duration_s"]
        self.mode = "moving"

    def jog(self, manipulator, joint, velocity=None, delta=None) -> None:
        i = 3 * MANIPULATORS.index(manipulator) + JOINTS.index(joint)
        if velocity is not None:
            self.jog_v = np.zeros(6)
            self.jog_v[i] = float(np.clip(velocity, -self.v_jog[i], self.v_jog[i]))
            self.jog_until = self.time_s + 0.2
            self.goal = None
        else:
            self.goal = self.q.copy()
            self.goal[i] += float(delta)
            self.jog_v = None
        self.mode = "moving"

    def stop(self, category: int = 2) -> float:
        self.goal = None
        self.jog_v = None
        self.eta_end = None
        t = float(np.max(np.abs(self.v) / self.a_max))
        if self.mode != "fault":
            self.mode = "stopping" if t > 0 else "stopped"
        return t

    def hold(self) -> None:
        self.v[:] = 0.0
        self.mode = "ready"

    def fault(self, reason: str) -> None:
        self.alarms.append(reason)
        self.stop(1)
        self.mode = "fault"

    #: what stop_remaining_s says (a test sets it: a stop on the path, longer than v/a)
    planned_stop_s = 0.0

    def stop_remaining_s(self) -> float:
        return self.planned_stop_s if self.mode in ("stopping", "fault") else 0.0

    def clear_alarms(self) -> None:
        self.alarms.clear()

    def advance(self, n_ticks: int) -> None:
        dt = self.period_s
        for _ in range(n_ticks):
            self._k += 1
            if self.jog_v is not None and self.time_s <= self.jog_until:
                want = self.jog_v
            elif self.goal is not None:
                err = self.goal - self.q
                want = np.sign(err) * np.minimum(
                    np.minimum(self.v_max, np.sqrt(2 * self.a_max * np.abs(err))), np.abs(err) / dt
                )
            else:
                want = np.zeros(6)
            dv = np.clip(want - self.v, -self.a_max * dt, self.a_max * dt)
            self.v += dv
            self.q += self.v * dt
            if self.goal is not None:
                near = (np.abs(self.goal - self.q) < 1e-7) & (np.abs(self.v) < 1e-3)
                self.q[near] = self.goal[near]
                self.v[near] = 0.0
            self._rec.append(np.concatenate([[self.time_s], self.q, self.v]))
        moving = np.any(np.abs(self.v) > 1e-9)
        if self.goal is not None and not moving and np.all(np.abs(self.goal - self.q) < 1e-6):
            self.goal = None
        if self.mode in ("moving", "stopping") and not moving:
            if self.goal is None and (self.jog_v is None or self.time_s > self.jog_until):
                self.jog_v = None
                self.mode = "ready" if self.mode == "moving" else "stopped"
                self.eta_end = None

    def snapshot(self) -> dict:
        joints = {
            m: {
                j: {
                    "position": float(self.q[3 * a + i]),
                    "velocity": float(self.v[3 * a + i]),
                    "following_error": self.following_error,
                    "motor_torque": 0.0,
                }
                for i, j in enumerate(JOINTS)
            }
            for a, m in enumerate(MANIPULATORS)
        }
        if self.inject_nan:
            joints["left"]["theta"]["velocity"] = math.nan
        return {
            "time_s": self.time_s,
            "mode": self.mode,
            "joints": joints,
            "field_T": [0.0, 0.08, 0.0],
            "target": self.target,
            "alarms": list(self.alarms),
            "eta_s": None if self.eta_end is None else max(0.0, self.eta_end - self.time_s),
        }

    def recording_chunk(self) -> dict:
        if not self._rec:
            return {}
        a = np.array(self._rec)
        self._rec.clear()
        out = {"t_s": a[:, 0]}
        for k, (m, j) in enumerate((m, j) for m in MANIPULATORS for j in JOINTS):
            out[f"{m}.{j}.reference"] = a[:, 1 + k]
            out[f"{m}.{j}.position_motor"] = a[:, 1 + k]
            out[f"{m}.{j}.position_load"] = a[:, 1 + k]
            out[f"{m}.{j}.torque_command_Nm"] = a[:, 7 + k] * 0.0
            out[f"{m}.{j}.torque_motor_Nm"] = a[:, 7 + k] * 0.0
        for c in ("field_x_T", "field_y_T", "field_z_T"):
            out[c] = np.zeros(a.shape[0])
        return out


class FailingTwin(FakeTwin):
    """A :class:`FakeTwin` whose step raises once it has run ``MNS_TEST_TWIN_FAILS_AT_S``
    seconds of simulated time (a bug in a real twin, a drive that stops answering)."""

    def __init__(self, cfg, joints: dict | None = None) -> None:
        super().__init__(cfg, joints)
        self.fails_at_s = float(os.environ.get("MNS_TEST_TWIN_FAILS_AT_S", "inf"))

    def advance(self, n_ticks: int) -> None:
        if self.time_s >= self.fails_at_s:
            raise RuntimeError("injected: the step raised")
        super().advance(n_ticks)


class NanEncoderTwin(FakeTwin):
    """A :class:`FakeTwin` whose right Phi encoder reads NaN from
    ``MNS_TEST_TWIN_NAN_AT_S`` seconds of simulated time on (an encoder that failed and
    stays failed), and so the field at the target too."""

    def __init__(self, cfg, joints: dict | None = None) -> None:
        super().__init__(cfg, joints)
        self.nan_at_s = float(os.environ.get("MNS_TEST_TWIN_NAN_AT_S", "inf"))

    def snapshot(self) -> dict:
        snap = super().snapshot()
        if self.time_s >= self.nan_at_s:
            snap["joints"]["right"]["phi"]["position"] = math.nan
            snap["joints"]["right"]["phi"]["following_error"] = math.nan
            snap["field_T"] = [math.nan] * 3  # the field computed from its pose
        return snap
