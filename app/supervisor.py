"""The safety supervisor: it sits between the commands and the twin, in the worker.

Everything here runs in simulated time, between servo ticks:

- the lease (:mod:`app.lease`): a stale heartbeat frees it; if the machine was moving,
  a controlled stop (IEC 60204-1 category 2) follows and latches;
- ``stop``: controlled stop for anyone, latched until the lease holder resets; motion
  commands answer ``stop_latched`` (423) while latched;
- faults: a following error above ``safety.following_error_max``, a joint beyond its
  hard limit, a non-finite value in the state, or the loop's lag above
  ``safety.lag_fault_s`` stop as category 1 (:meth:`LiveTwin.fault`) with an alarm in
  words; lags above ``safety.lag_warn_s`` are counted;
- a worker started after its predecessor crashed (``crash``) comes up latched in a
  fault that says so, at the last pose, until the lease holder resets;
- reordered commands: a motion command may carry ``seq`` (``X-Command-Seq``); one not
  above the highest accepted in the current lease is refused ``stale_command`` (409);
- the end of each stop is timed (``last_stop``: commanded, planned and actual
  standstill times) so the stopping time can be checked in simulated time;
- field plans off the loop (:class:`PlanJob`): ``plan`` and ``target`` are prepared here
  (lease, latch and ``seq`` judged at once), computed on another thread from where the
  reference will be (:meth:`LiveTwin.planning_start`) while the loop runs on, STOP and
  heartbeats included, and committed here at that servo tick, judged again.

No clocks, processes or files here: :mod:`app.worker` drives it, tests drive it
directly with a fake twin.
"""

from __future__ import annotations

import bisect
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from app.lease import LeaseBook, Refused

log = logging.getLogger(__name__)

JOINTS = ("zeta", "theta", "phi")
MANIPULATORS = ("left", "right")
MOVING = ("moving", "stopping")
#: how long the web process waits for the live loop's answer to a command, s
#: (app.worker.WorkerClient.call); past it the sender is told the outcome is unknown
WEB_WAIT_S = 30.0
#: below this fraction of its velocity_max on every joint the machine stands still (a
#: drive's usual zero-speed detection: 1 % of the maximum speed)
STANDSTILL_FRACTION = 0.01
EventSink = Callable[[str, dict[str, Any], str, float], None]


class Twin(Protocol):
    """What the supervisor drives (twin.live.LiveTwin; tests/app/fake_twin.py).  A twin
    that also has ``planning_start(lead_s)`` and a ``planner`` (``plan(direction,
    magnitude_T, point_m, *, start)``, configuration only) has its field plans computed
    off the loop; one without plans in line, with the clock paused."""

    period_s: float
    time_s: float

    def advance(self, n_ticks: int) -> None: ...
    def snapshot(self) -> dict: ...
    def plan_field(self, direction, magnitude_T=None, point_m=None) -> dict: ...
    def start_plan(self, plan: dict) -> None: ...
    def jog(self, manipulator: str, joint: str, velocity, delta) -> None: ...
    def stop(self, category: int = 2) -> float: ...
    def hold(self) -> None: ...
    def fault(self, reason: str) -> None: ...
    def stop_remaining_s(self) -> float: ...
    def recording_chunk(self) -> dict: ...
    def joints(self) -> dict: ...


@dataclass
class PlanJob:
    """A field plan computed off the loop: ``plan`` (a preview) or ``target`` (a move).

    Made by :meth:`Supervisor.plan_job` in the loop, computed by :meth:`compute` on the
    planning thread, committed by :meth:`Supervisor.finish_plan_job` in the loop.  It
    carries the twin's ``planner`` (:class:`twin.live.FieldPlanner`: the configuration
    only), not the twin, so the planning thread cannot read the state the loop changes.
    """

    kind: str
    args: dict[str, Any]
    start: Any
    planner: Any
    attempt: int = 1
    #: the supervisor's motion epoch when the command was accepted
    epoch: int = 0
    wall_s: float = field(default=0.0, compare=False)
    #: CPU time the planning thread spent on it, s (wall_s minus this: waiting for the
    #: GIL or a core)
    cpu_s: float = field(default=0.0, compare=False)
    #: when the loop accepted it, monotonic s (a target planned too late is refused)
    accepted_s: float = field(default_factory=time.monotonic, compare=False)

    @property
    def join_s(self) -> float:
        """Simulated time at which a move starts (its plan joins the reference there)."""
        return float(self.start.time_s)

    def compute(self, epoch_now: Callable[[], int] | None = None) -> dict | None:
        """The plan; None, at once, for a target already superseded when its turn on the
        planning thread came (``epoch_now``: the supervisor's motion epoch, read as a
        hint; the commit checks it again and refuses it), so a burst of targets leaves
        no backlog of plans nobody will start ahead of the newest."""
        if self.kind == "target" and epoch_now is not None and epoch_now() != self.epoch:
            return None
        t0, c0 = time.monotonic(), time.thread_time()
        try:
            return self.planner.plan(
                self.args["direction"],
                magnitude_T=self.args.get("magnitude_T"),
                point_m=self.args.get("point_m"),
                start=self.start,
            )
        finally:
            self.wall_s = time.monotonic() - t0
            self.cpu_s = time.thread_time() - c0


class Replan(Exception):
    """The plan came too late for its start tick, nothing else having changed the motion
    (the epoch held): plan again from further ahead."""

    def __init__(self, job: PlanJob) -> None:
        super().__init__(f"replan {job.kind} (attempt {job.attempt})")
        self.job = job


class RecorderLike(Protocol):
    @property
    def active(self) -> bool: ...

    def start(self, user: str, time_s: float) -> str: ...
    def append(self, chunk: dict) -> int: ...
    def stop(self) -> None: ...


def _finite_walk(x: Any, path: str = "") -> str | None:
    """The path of the first non-finite number in a nested snapshot, or None."""
    if isinstance(x, float | int) and not isinstance(x, bool):
        return None if math.isfinite(x) else path or "value"
    if isinstance(x, dict):
        for k, v in x.items():
            bad = _finite_walk(v, f"{path}.{k}" if path else str(k))
            if bad:
                return bad
    elif isinstance(x, list | tuple):
        for i, v in enumerate(x):
            bad = _finite_walk(v, f"{path}[{i}]")
            if bad:
                return bad
    return None


class Supervisor:
    """Commands in, checks after every advance; ``state()`` is the ``/state`` object."""

    def __init__(
        self,
        twin: Twin,
        cfg: Any,
        *,
        unreachable: tuple[type[BaseException], ...] = (),
        on_event: EventSink | None = None,
        recorder: RecorderLike | None = None,
        restored: dict[str, Any] | None = None,
        lag_fault_s: float | None = None,
        jog_max_age_s: float | None = None,
        crash: str | None = None,
    ) -> None:
        self.twin = twin
        self.cfg = cfg
        self.safety = cfg.safety
        self.unreachable = unreachable
        self.on_event = on_event
        self.recorder = recorder
        self.lag_fault_s = float(lag_fault_s or self.safety.lag_fault_s)
        self.jog_max_age_s = float(jog_max_age_s or self.safety.jog_max_age_s)
        #: wall s from the command's arrival at the server to the loop, set by the worker
        #: before each command (0 where no worker hands them over)
        self.command_delay_s = 0.0
        self.lease = LeaseBook(self.safety.heartbeat_timeout_s)
        self.latched = False
        self.latch_reason: str | None = None
        self.fault_reason: str | None = None
        self.alarms: list[str] = []
        #: the twin's last second fault (during a fault stop) audited
        self._escalation_audited: str | None = None
        self.last_stop: dict[str, Any] | None = None
        self.lag_s = 0.0
        #: when the command being handled was handed to the loop, on the loop's schedule
        #: (wall-locked simulated time: where the loop would be if it were on time), set
        #: by the worker before each command; None where no clock is locked (tests
        #: driving the supervisor tick by tick).  See :meth:`heard_s`.
        self.schedule_s: float | None = None
        self.max_lag_s = 0.0
        self.lag_histogram = [0] * (len(self.LAG_BINS_S) + 1)
        self.scheduling = "normal"
        self.lag_warnings = 0
        self.paused_s = 0.0
        #: wall time the planning thread took for the last plans (EWMA), s: how far ahead
        #: of a moving reference a move is planned to join it
        self.plan_wall_s = self.PLAN_WALL_GUESS_S
        #: the planning thread's CPU time for the last plans (EWMA), s
        self.plan_cpu_s = 0.0
        self.plans_replanned = 0
        #: plans on the planning thread or waiting for their tick (targets, previews)
        self.plans_queued = {"target": 0, "plan": 0}
        #: bumped by everything that changes what the machine is told to do (an accepted
        #: motion command, a stop, a reset, the lease changing hands): a target planned
        #: off the loop starts only if nothing did in between
        self.motion_epoch = 0
        #: the last injected stall (fault injection only): its length and how far behind
        #: wall time the loop found itself after it, s
        self.injected_stall: dict[str, float] | None = None
        self._lag_warned = False
        #: why the twin can no longer step (it raised), or None
        self.twin_broken: str | None = None
        #: the joint of the velocity jog that is the last motion command, or None
        self._jogging: tuple[str, str] | None = None
        self._snap: dict[str, Any] = twin.snapshot()
        self.restored = restored
        #: the newest command number of each login that held the lease (the last
        #: SEQ_LOGINS of them): a login taking the lease again goes on from it
        self._seq_of: dict[tuple[str, str], int] = {}
        self.crash_words = ""
        if restored and restored.get("joints") is None:
            why = str(restored["latched"])
            restored = None  # unusable (app.worker.read_pose): at home, latched
            self.alarms.append(f"latched: {why}")
            self.latched = True
            self.latch_reason = why
        elif restored:
            self.alarms.append(
                f"restarted at the last recorded pose ({restored.get('utc', '?')}); "
                "stopped, no motion resumed"
            )
        before = restored.get("latched") if restored else None
        if before and not crash:  # a clean restart keeps a latch nobody reset
            mark = " (latched before the restart)"
            before = before.removesuffix(mark)  # once, however many restarts it has seen
            self.latched = True
            self.latch_reason = before + mark
            self.alarms.append(f"latched before the restart: {before}; reset to continue")
        if crash:
            where = "the last recorded pose" if restored else "home (no pose was recorded)"
            self.crash_words = f"{crash}; stopped at {where}, reset to continue"
            self.fault_reason = self.crash_words
            self.latched = True
            self.latch_reason = f"fault: {self.crash_words}"
            self.alarms.append(f"fault: {self.crash_words}")

    # ---- helpers ------------------------------------------------------------------
    def latched_for(self) -> str | None:
        """Why the supervisor is latched (what the persisted pose keeps), or None."""
        return (self.latch_reason or "latched") if self.latched else None

    @property
    def now(self) -> float:
        return float(self.twin.time_s)

    def heard_s(self) -> float:
        """When the command being handled was heard, in simulated time: the instant the
        web process handed it to the loop, on the loop's schedule (the worker sets
        ``schedule_s``), or ``now`` where no clock is locked.  The lease stamps its
        heartbeats with it, so that it counts the operator's silence, not the loop's own
        lateness: a heartbeat that waited out a stall of the loop (a descheduled
        process, a slow machine) is stamped with when it came, not with the stalled
        instant, and the catch-up that follows does not run past its deadline at once.
        A heartbeat heard a timeout or more after the last one lapses the lease
        (:meth:`cmd_heartbeat`), even where the late loop has not reached the deadline."""
        sched = self.schedule_s
        return self.now if sched is None else sched

    def relocked(self, lag_s: float) -> None:
        """The worker re-locked its clock after a lag fault, dropping ``lag_s`` of
        schedule: the lease's stamps move back with it, so that what it has not heard is
        still counted from when it last heard it."""
        lease = self.lease.lease
        if lease is not None and lag_s > 0.0:
            lease.last_heartbeat_s -= lag_s
            lease.acquired_s -= lag_s

    def _event(self, action: str, params: dict[str, Any], result: str) -> None:
        if self.on_event is not None:
            self.on_event(action, params, result, self.now)

    def _mode(self) -> str:
        return str(self._snap.get("mode", "stopped"))

    def _require_motion(self, user: str, seq: int | None = None, login: str = "") -> None:
        self.lease.require(user, login)
        if self.latched:
            raise Refused(
                423,
                "stop_latched",
                f"{self.latch_reason}; the lease holder must POST /reset first",
            )
        if seq is not None and self._last_seq is not None and seq <= self._last_seq:
            raise Refused(
                409,
                "stale_command",
                f"command {seq} is older than command {self._last_seq}, already accepted "
                "in this lease (reordered or repeated); nothing was done",
                last_seq=self._last_seq,
            )

    def _require_still(self, what: str) -> None:
        """A jog, an experiment or an identification starts from standstill: each takes
        the reference from where it is with the other joints held, so from a moving
        machine it would stop them in one tick (and a step jog's short cubic would
        bring them back at several times their acceleration limit).  A field target
        joins a moving reference through its own stop (``FieldPlanner.seam_stop``)."""
        mode = self._mode()
        if mode in MOVING:
            raise Refused(
                409,
                "conflict",
                f"the machine is {mode}: {what} starts from standstill; wait for the "
                "motion to end, or STOP",
                mode=mode,
            )

    def _accepted(self, seq: int | None) -> None:
        """A motion command accepted: its ``seq`` is the lease's newest, and what it
        started supersedes any target still being planned."""
        self._take_seq(seq)
        self._supersede()

    #: logins whose newest command number is kept (a login past them starts afresh)
    SEQ_LOGINS = 64

    @property
    def _last_seq(self) -> int | None:
        """The newest command number the lease's login had accepted, or None: another
        login numbers afresh, the same login again goes on from its own newest."""
        cur = self.lease.lease
        return None if cur is None else self._seq_of.get((cur.holder, cur.login))

    def _take_seq(self, seq: int | None) -> None:
        """``seq`` is the newest number of the lease: a command numbered at or below it
        is stale from now on (a target takes its number when it goes to be planned, so
        an older one arriving during the plan is refused, not started in its place)."""
        cur = self.lease.lease
        if seq is None or cur is None:  # a motion command is the lease holder's
            return
        last = self._last_seq
        key = (cur.holder, cur.login)
        self._seq_of.pop(key, None)  # to the end: the least recent goes first
        self._seq_of[key] = int(seq) if last is None else max(last, int(seq))
        while len(self._seq_of) > self.SEQ_LOGINS:
            del self._seq_of[next(iter(self._seq_of))]

    def _supersede(self) -> None:
        """What the machine is told changed: a target still being planned won't start."""
        self.motion_epoch += 1
        self._jogging = None

    def alarm(self, text: str) -> None:
        """An alarm in words from outside the supervisor (the worker, the web process)."""
        if text not in self.alarms:
            self.alarms.append(text)
            del self.alarms[:-50]

    def _begin_stop(self, reason: str, category: int, latch: bool = True) -> float:
        self._supersede()
        if latch:  # first: whatever the twin does next, no motion command is taken now
            # a latch already there keeps its reason (a crash's, a restored one's) for a
            # STOP; a fault (category 1) says itself
            keep = self.latched and self.latch_reason and category != 1
            self.latch_reason = self.latch_reason if keep else reason
            self.latched = True
        try:
            if category == 1:
                self.twin.fault(reason)
                planned = self._stopping_bound()
            else:
                planned = float(self.twin.stop(2))
        except Exception as exc:  # noqa: BLE001 - a STOP is always taken (its answer, audit)
            # a twin that cannot be told to stop is broken: its time stands from here
            # (the loop steps it no more), a fault no reset clears, as twin_failed's
            log.exception("the twin could not be told to stop")
            words = f"the twin could not be told to stop: {exc}"
            self.twin_broken = self.twin_broken or words
            self.latched = True
            if self.fault_reason is None:
                self._fault(words, stopped=True)  # latched, said and audited; no stop again
            else:  # a fault's own stop: that fault is latched; this is said beside it
                self.alarm(words)
            planned = self._stopping_bound()
        self.last_stop = {
            "reason": reason,
            "category": category,
            "time_s": self.now,
            "planned_stopping_time_s": planned,
            "standstill_time_s": None,
            "stopping_time_s": None,
            "at_rest_time_s": None,
        }
        try:
            self._snap = self.twin.snapshot()
        except Exception:  # noqa: BLE001 - the last snapshot stands
            log.exception("the twin gave no snapshot after the stop")
        self._mark_standstill()
        return planned

    def _standstill(self) -> bool:
        """The stop's reference ended and every joint below 1 % of its velocity_max: what
        a reset needs (``last_stop.standstill_time_s`` is set then; a reset while the joints
        settle holds them where they are)."""
        return self._stop_reference_done() and self._below(self._standstill_speeds())

    def _standstill_speeds(self) -> dict[str, float]:
        joints = self.cfg.manipulator.joints
        return {j: STANDSTILL_FRACTION * joints[j].limits.velocity_max for j in JOINTS}

    def _below(self, speeds: dict[str, float]) -> bool:
        for m in MANIPULATORS:
            for j in JOINTS:
                v = self._snap.get("joints", {}).get(m, {}).get(j, {}).get("velocity", 0.0)
                if not abs(v) < speeds[j]:
                    return False
        return True

    def _stop_reference_done(self) -> bool:
        """The stop's reference has come to rest (the joints may still be settling); a
        fault's category-1 stop, once its brakes are on (a jammed joint reads still while
        the stop runs: a reset then would cancel the stop and keep torque on)."""
        mode = self._mode()
        if mode == "moving" or getattr(self.twin, "fault_stopping", False):
            return False
        return mode != "stopping" or bool(getattr(self.twin, "settling", False))

    def _stopping_bound(self) -> float:
        """Worst case over the joints of v/a_max at the current speed, or the twin's own
        planned stop if that is longer (a stop on the path), plus detection."""
        worst = 0.0
        joints = self.cfg.manipulator.joints
        for m in MANIPULATORS:
            for j in JOINTS:
                v = abs(self._snap.get("joints", {}).get(m, {}).get(j, {}).get("velocity", 0.0))
                if math.isfinite(v):
                    worst = max(worst, v / joints[j].limits.acceleration_max)
        try:
            planned = float(self.twin.stop_remaining_s())
        except Exception:  # noqa: BLE001 - a broken twin: the speeds' bound stands
            planned = 0.0
        if math.isfinite(planned):
            worst = max(worst, planned)
        return worst + self.safety.stop_detection_s

    def _mark_standstill(self) -> None:
        """Stamp the stop's standstill (every joint below 1 % of its velocity_max) and its
        rest (below ``safety.standstill_velocity``: the twin's "stopped"), each once the
        stop's reference has ended."""
        ls = self.last_stop
        if ls is None or not self._stop_reference_done():
            return
        if ls["standstill_time_s"] is None and self._below(self._standstill_speeds()):
            ls["standstill_time_s"] = self.now
            ls["stopping_time_s"] = self.now - ls["time_s"]
        if ls.get("at_rest_time_s", 0.0) is None:
            rest = dict(zip(JOINTS, self.safety.standstill_velocity, strict=True))
            if self._below(rest):
                ls["at_rest_time_s"] = self.now - ls["time_s"]

    def twin_failed(self, exc: BaseException) -> None:
        """The twin raised while stepping: its simulated time stands from here.  A
        category-1 fault as any other (the twin told to brake, if it still can; latched,
        audited), which no reset clears: only a new live loop has a twin to run."""
        reason = f"the twin failed: {exc}"
        self.twin_broken = reason
        try:
            self.twin.fault(reason)
            self._snap = self.twin.snapshot()
        except Exception:  # noqa: BLE001 - it is broken; the latch below still holds
            log.exception("the failed twin could not be told to brake")
        if self.fault_reason is not None:  # already latched by an earlier fault
            self.alarm(f"fault: {reason}")
            self._event("fault", {}, reason)
            return
        self._fault(reason, stopped=True)

    def _fault(self, reason: str, stopped: bool = False) -> None:
        if self.fault_reason is not None:
            return
        self.fault_reason = reason
        self.alarms.append(f"fault: {reason}")
        if stopped or self._mode() == "fault":  # the twin stopped itself; latch and say why
            self.latched = True
            self.latch_reason = f"fault: {reason}"
            self.last_stop = {
                "reason": self.latch_reason,
                "category": 1,
                "time_s": self.now,
                "planned_stopping_time_s": self._stopping_bound(),
                "standstill_time_s": None,
                "stopping_time_s": None,
                "at_rest_time_s": None,
            }
        else:
            self._begin_stop(f"fault: {reason}", category=1)
        self._event("fault", {}, reason)

    def _rec_stop(self) -> None:
        if self.recorder is not None and self.recorder.active:
            try:
                self.recorder.append(self.twin.recording_chunk())
                self.recorder.stop()
            except Exception as exc:  # noqa: BLE001 - storage must not stop the loop
                self.alarm(f"the recording could not be closed: {exc}")

    #: the longest a stop at shutdown may run in simulated time before the loop ends, s
    SHUTDOWN_STOP_MAX_S = 10.0

    def stop_for_shutdown(self, chunk_ticks: int) -> bool:
        """The console shuts down while the machine moves: a controlled stop (category
        2), run to standstill in simulated time at once (the loop ends after it), and
        latched, so the next start waits for a person's reset.  The lease ends with the
        console (released, not lost).  Returns whether a stop was run; at rest, or with
        a broken twin, nothing is done.  ``chunk_ticks``: the loop's chunk, cut short as
        the loop's are while a stop runs (:meth:`ticks_until_stop_check`)."""
        mode = self._mode()
        ls = self.last_stop
        stopping = ls is not None and ls["standstill_time_s"] is None  # a fault's stop too
        if self.twin_broken is not None or (mode not in MOVING and not stopping):
            return False
        reason = "the console shut down while the machine moved"
        if mode == "moving":
            self._begin_stop(f"{reason}: controlled stop", category=2)
        else:  # a stop on its way: run to its end, latched whatever it was
            self.latched = True
            self.latch_reason = self.latch_reason or reason
        self._event("stop", {}, f"{reason}: stopped before the live loop ended")
        cur = self.lease.lease
        if cur is not None:
            self.lease.release(cur.holder, cur.login)
        end = self.now + self.SHUTDOWN_STOP_MAX_S
        while self.now < end and self.twin_broken is None:
            ls = self.last_stop
            if ls is not None and ls["standstill_time_s"] is not None:
                break
            limit = self.ticks_until_stop_check()
            try:
                self.advance(max(1, chunk_ticks if limit is None else min(chunk_ticks, limit)))
            except Exception as exc:  # noqa: BLE001 - a broken twin: the latch holds
                self.twin_failed(exc)
        return True

    # ---- the loop -----------------------------------------------------------------
    def ticks_until_deadline(self) -> int | None:
        """Servo ticks until the lease goes stale (so a chunk ends on it), or None."""
        d = self.lease.deadline_s()
        if d is None:
            return None
        return max(1, math.ceil((d - self.now) / self.twin.period_s - 1e-9))

    #: how long past its planned time a stop still gets short chunks, s (a joint that
    #: will not settle goes back to the ordinary ones; the twin says so within 0.5 s)
    STOP_CHUNKS_FOR_S = 1.0

    def ticks_until_stop_check(self) -> int | None:
        """Servo ticks a chunk may run while a stop is on its way to standstill, or None
        (no limit).  While the stop's reference runs: to its end, where a fault stop's
        brakes come on (at the end of the chunk it ends in).  From there to standstill
        (the servo settling, 10-20 ms): the stop detection time
        (``safety.stop_detection_s``, 2 ms, 4 ticks), so the standstill is stamped within
        it, not up to a 20 ms catch-up chunk (a loaded machine's) late."""
        ls = self.last_stop
        if ls is None or ls["standstill_time_s"] is not None or self.twin_broken:
            return None
        if self.now - ls["time_s"] > ls["planned_stopping_time_s"] + self.STOP_CHUNKS_FOR_S:
            return None
        period = self.twin.period_s
        try:
            remaining = float(self.twin.stop_remaining_s())
        except Exception:  # noqa: BLE001 - a twin that cannot say: short chunks
            remaining = 0.0
        if math.isfinite(remaining) and remaining > 0.0:
            return max(1, math.ceil(remaining / period - 1e-9))
        return max(1, int(round(self.safety.stop_detection_s / period)))

    def advance(self, n_ticks: int) -> dict[str, Any]:
        if n_ticks > 0:
            self.twin.advance(n_ticks)
        self._snap = self.twin.snapshot()
        self._check()
        return self._snap

    def _check(self) -> None:
        self._check_faults()
        self._lapse_if_stale(self.now)
        if self.last_stop is not None:
            self._mark_standstill()
        rec = self.recorder
        if rec is not None and rec.active and self.lease.lease is None:
            if self._mode() not in MOVING:
                self._rec_stop()

    def _lapse_if_stale(self, at_s: float) -> None:
        """Free a lease without a heartbeat for its timeout at ``at_s`` (a moving machine
        stops, category 2), with an alarm and an audit row."""
        if self.lease.stale(at_s):
            lease = self.lease.lease
            assert lease is not None
            self.lease.lease = None
            self._supersede()
            words = f"lease of {lease.holder} lost: no heartbeat for {self.lease.timeout_s:.2f} s"
            if self._mode() in MOVING and not self.latched:
                self._begin_stop(words + "; controlled stop", category=2)
                words += "; controlled stop"
            self.alarms.append(words)
            self._event("lease_lost", {"holder": lease.holder}, words)

    def _check_faults(self) -> None:
        """Faults; what follows in :meth:`_check` runs whatever they found (a fault that
        persists must not keep a lease alive, a stop unmarked or a recording open)."""
        snap = self._snap
        if snap.get("mode") == "fault" and self.fault_reason is None:
            why = getattr(self.twin, "fault_reason", None) or (snap.get("alarms") or ["?"])[-1]
            self._fault(str(why))
            return
        second = getattr(self.twin, "escalation", None)
        if second is not None and second != self._escalation_audited:
            # a second fault during the fault stop braked at once: said and audited
            self._escalation_audited = second
            words = f"during the fault stop: {second}"
            self.alarm(f"fault: {words}")
            self._event("fault", {}, words)
        bad = _finite_walk({"joints": snap.get("joints"), "field_T": snap.get("field_T")})
        if bad:
            self._fault(f"non-finite value in {bad}")
            return
        fe_max = self.safety.following_error_max
        joints = self.cfg.manipulator.joints
        for m in MANIPULATORS:
            for i, j in enumerate(JOINTS):
                js = snap.get("joints", {}).get(m, {}).get(j)
                if not js:
                    continue
                fe = abs(js.get("following_error", 0.0))
                if fe > fe_max[i]:
                    self._fault(f"{m}.{j} following error {fe:.4g} exceeds {fe_max[i]:.4g}")
                    return
                lo, hi = joints[j].limits.hard
                if not lo <= js.get("position", 0.0) <= hi:
                    self._fault(f"{m}.{j} at {js['position']:.4g} beyond its hard limit")
                    return

    #: upper edges of the lag histogram's bins, s (the last bin is open)
    LAG_BINS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1)

    def note_lag(self, lag_s: float) -> None:
        """Simulated time behind wall time after a chunk, s."""
        self.lag_s = lag_s
        self.max_lag_s = max(self.max_lag_s, lag_s)
        self.lag_histogram[bisect.bisect_left(self.LAG_BINS_S, lag_s)] += 1
        if lag_s > self.safety.lag_warn_s:
            if not self._lag_warned:
                self.lag_warnings += 1
            self._lag_warned = True
        else:
            self._lag_warned = False
        if lag_s > self.lag_fault_s:
            self._fault(f"loop lag {lag_s:.3f} s exceeds {self.lag_fault_s:.3f} s")

    # ---- commands -----------------------------------------------------------------
    def handle(self, kind: str, p: dict[str, Any]) -> Any:
        fn = getattr(self, f"cmd_{kind}", None)
        if fn is None:
            raise Refused(422, "invalid", f"unknown command {kind!r}")
        return fn(**p)

    def cmd_state(self) -> dict[str, Any]:
        return self.state()

    def cmd_acquire(
        self, user: str, role: str, takeover: bool = False, login: str = ""
    ) -> dict[str, Any]:
        heard = self.heard_s()
        self._lapse_if_stale(heard)  # a lease heard too late is lost first, as the loop says
        cur = self.lease.lease
        before = (cur.holder, cur.login) if cur is not None else None
        previous = self.lease.acquire(user, role, takeover, heard, login)
        if before != (user, login):
            # the lease's command numbers are now this login's (_last_seq): a command
            # of its last lease held up on the way (e.g. by the audit write) is still
            # older than one already accepted then
            self._supersede()
        if previous is not None:
            whom = f"another login of {user}" if previous == user else previous
            words = f"{user} ({role}) took over control from {whom}"
            if self._mode() in MOVING and not self.latched:
                # (a latched STOP's or fault's stop under way stands, with its record)
                self._begin_stop(words + "; controlled stop", category=2, latch=False)
            self.alarms.append(words)
            self._rec_stop()
        elif before is None:
            # the lease was free, the last holder's session still recording its stop:
            # that one ends here, and this session gets a recording of its own (worker
            # review 2026-12-21: it went on in the last holder's, under their name)
            self._rec_stop()
        if self.recorder is not None and not self.recorder.active:
            self.twin.recording_chunk()  # what came before the session is not in it
            try:
                self.recorder.start(user, self.now)
            except Exception as exc:  # noqa: BLE001 - storage must not refuse control
                self.alarm(f"the session could not be recorded: {exc}")
        return {"lease": self.lease.as_dict(self.now), "took_over_from": previous}

    def cmd_release(self, user: str, login: str = "") -> dict[str, Any]:
        self.lease.release(user, login)
        self._supersede()
        if self._mode() in MOVING and not self.latched:
            words = f"{user} released control; controlled stop"
            self._begin_stop(words, 2, latch=False)
            # on record from here too: a logout's release is audited by the web process
            # only if its row can be written (worker review 2026-12-21)
            self._event("stop", {"user": user}, words)
        return {"lease": None}

    def cmd_heartbeat(self, user: str, login: str = "") -> dict[str, Any]:
        heard = self.heard_s()
        self._lapse_if_stale(heard)  # heard too late to keep it: lost, as the loop says
        self.lease.heartbeat(user, heard, login)
        return {"lease": self.lease.as_dict(self.now)}

    def _unreachable(self, exc: BaseException) -> Refused:
        args = list(getattr(exc, "args", ()))
        reason = str(getattr(exc, "reason", None) or (args[0] if args else "unreachable"))
        nearest = getattr(exc, "nearest", args[1] if len(args) > 1 else None)
        if nearest is not None:
            nearest = [float(x) for x in nearest]
        extra: dict[str, Any] = {"nearest_feasible_direction": nearest}
        weaker = getattr(exc, "magnitude_T", None)
        if weaker is not None:
            extra["reachable_magnitude_T"] = float(weaker)
        return Refused(422, "unreachable", reason, **extra)

    def cmd_plan(self, direction, magnitude_T=None, point_m=None) -> dict[str, Any]:
        try:
            return self.twin.plan_field(direction, magnitude_T=magnitude_T, point_m=point_m)
        except self.unreachable as exc:
            raise self._unreachable(exc) from exc

    def cmd_target(
        self,
        user: str,
        direction,
        magnitude_T=None,
        point_m=None,
        seq: int | None = None,
        login: str = "",
    ) -> dict[str, Any]:
        self._require_motion(user, seq, login)
        plan = self.cmd_plan(direction, magnitude_T, point_m)
        return self._start(plan, seq)

    def _start(self, plan: dict[str, Any], seq: int | None) -> dict[str, Any]:
        try:
            self.twin.start_plan(plan)
        except ValueError as exc:
            if getattr(exc, "stale", False):  # twin.live.StalePlan: made for another state
                raise
            raise Refused(422, "limit", str(exc)) from exc
        self._accepted(seq)
        self._snap = self.twin.snapshot()
        return plan

    # ---- field plans off the loop ---------------------------------------------------
    #: first guess of a plan's wall time before any was measured, s (issue #4's plans:
    #: 50-180 ms on the reference machine)
    PLAN_WALL_GUESS_S = 0.2
    #: a moving reference is joined this much later than the plans' recent wall time
    #: (x 1.5, plus a margin), within these bounds, s
    PLAN_LEAD_MIN_S, PLAN_LEAD_MAX_S, PLAN_LEAD_MARGIN_S = 0.05, 1.0, 0.03
    #: plans tried before a move is refused as the planner not keeping up
    PLAN_ATTEMPTS = 3
    #: previews (``plan``) queued at once; more are refused 429 ``busy``
    PREVIEWS_QUEUED_MAX = 2

    def plan_lead_s(self, attempt: int = 1) -> float:
        """How far ahead of a moving reference a target is joined, s: the recent plans'
        wall time x 1.5 for each plan queued before it and itself, doubled per try.  Of
        the targets queued before it one at most is planned (the others are superseded,
        and skipped when their turn comes: PlanJob.compute); the previews all are."""
        ahead = 1 + min(1, self.plans_queued["target"]) + self.plans_queued["plan"]
        lead = 1.5 * self.plan_wall_s * ahead * 2 ** (attempt - 1) + self.PLAN_LEAD_MARGIN_S
        return min(self.PLAN_LEAD_MAX_S, max(self.PLAN_LEAD_MIN_S, lead))

    def plan_job(self, kind: str, p: dict[str, Any]) -> PlanJob | None:
        """A ``plan`` or ``target`` command to compute off the loop, or None (any other
        command, or a twin that cannot say where a plan joins it: handle it in line).
        A target is judged now (lease, latch, seq) so a refusal answers at once, and it
        supersedes any target still being planned."""
        plans_off_loop = hasattr(self.twin, "planner") and hasattr(self.twin, "planning_start")
        if kind not in ("plan", "target") or not plans_off_loop:
            return None
        args = dict(p)
        if kind == "target":
            self._require_motion(args.get("user", ""), args.get("seq"), args.get("login", ""))
            self._take_seq(args.get("seq"))
            self._supersede()
        elif self.plans_queued["plan"] >= self.PREVIEWS_QUEUED_MAX:
            raise Refused(
                429, "busy", f"{self.PREVIEWS_QUEUED_MAX} previews are being planned; try again"
            )
        job = self._job(kind, args, attempt=1)
        self.plans_queued[kind] += 1
        return job

    def _job(self, kind: str, args: dict[str, Any], attempt: int) -> PlanJob:
        lead = self.plan_lead_s(attempt) if kind == "target" else 0.0
        start = self.twin.planning_start(lead)  # type: ignore[attr-defined]
        planner = self.twin.planner  # type: ignore[attr-defined]
        return PlanJob(kind, args, start, planner, attempt, self.motion_epoch)

    #: the oldest a target's plan may be when it is committed, s of wall time: less than
    #: the web process waits for an answer (WEB_WAIT_S), so that answer is a refusal
    TARGET_MAX_AGE_S = WEB_WAIT_S - 10.0

    def finish_plan_job(self, job: PlanJob, outcome: Callable[[], dict[str, Any]]) -> Any:
        """Commit a computed plan at its start tick (the loop calls this there, or later
        if the plan came late).  ``outcome`` returns the plan or raises what computing it
        raised.  Raises :class:`Refused`, or :class:`Replan` with the next try."""
        self.plans_queued[job.kind] -= 1
        if job.wall_s > 0.0:
            self.plan_wall_s = 0.7 * self.plan_wall_s + 0.3 * job.wall_s
            # seeded by the first plan (plan_wall_s starts from a guess the lead needs):
            # the two compare once a few plans have passed (0.7^10 = 3 % of the guess)
            cpu = self.plan_cpu_s
            self.plan_cpu_s = job.cpu_s if cpu == 0.0 else 0.7 * cpu + 0.3 * job.cpu_s
        try:
            plan = outcome()
        except self.unreachable as exc:
            raise self._unreachable(exc) from exc
        if job.kind == "plan":
            return plan
        args = job.args
        seq = args.get("seq")
        # again: STOP or the lease meanwhile (its number was taken when it was queued:
        # anything newer since has superseded it, below)
        self._require_motion(args.get("user", ""), None, args.get("login", ""))
        if job.epoch != self.motion_epoch:
            raise Refused(
                409,
                "conflict",
                "superseded: a newer motion command, a stop, a reset or a change of the "
                "lease came while this target was being planned; nothing was started",
            )
        age = time.monotonic() - job.accepted_s
        if age > self.TARGET_MAX_AGE_S:
            # the web process waits WEB_WAIT_S for an answer: past it the sender is told
            # the outcome is unknown; a move must not start after that
            raise Refused(
                503,
                "unavailable",
                f"the target's plan came {age:.1f} s after it was sent (the planning "
                "thread was held up); nothing was started: send the target again",
            )
        assert plan is not None  # only a superseded target is not planned
        try:
            return self._start(plan, seq)
        except ValueError as exc:
            # came late for its tick (nothing else changed the motion: the epoch holds)
            if job.attempt >= self.PLAN_ATTEMPTS:
                raise Refused(
                    503,
                    "unavailable",
                    f"the field plan could not keep up with the moving machine "
                    f"({job.attempt} tries, the last {job.wall_s * 1e3:.0f} ms); "
                    "nothing was started: send the target again",
                ) from exc
            self.plans_replanned += 1
            again = self._job("target", args, job.attempt + 1)  # the same epoch
            again.accepted_s = job.accepted_s  # and the same age
            self.plans_queued["target"] += 1
            raise Replan(again) from exc

    def abandon_plan_job(self, job: PlanJob) -> None:
        """A queued plan that will not be committed (the twin failed)."""
        self.plans_queued[job.kind] -= 1

    def cmd_jog(
        self,
        user: str,
        manipulator: str,
        joint: str,
        velocity=None,
        delta=None,
        seq: int | None = None,
        login: str = "",
    ):
        self._require_motion(user, seq, login)
        if self.command_delay_s > self.jog_max_age_s:
            # review 2026-12-21: behind a stalled audit write a jog pressed twice (nothing
            # seemed to happen) ran twice once the disk answered, and hold-to-jog's
            # repeats moved the joint seconds after its release
            raise Refused(
                503,
                "late",
                f"the jog reached the live loop {self.command_delay_s:.1f} s after the "
                f"server received it (more than {self.jog_max_age_s:g} s: the server was "
                "held up): not executed, so that it does not move late; press again",
            )
        # hold-to-jog repeats its velocity jog: that one goes on while it moves
        if velocity is None or self._jogging != (manipulator, joint):
            self._require_still(f"a jog of {manipulator}.{joint}")
        lim = self.cfg.manipulator.joints[joint].limits
        if velocity is not None and abs(velocity) > lim.jog_velocity_max:
            raise Refused(
                422,
                "limit",
                f"{joint} jog velocity {velocity:g} exceeds jog_velocity_max "
                f"{lim.jog_velocity_max:g}",
            )
        if delta is not None:
            pos = self._snap["joints"][manipulator][joint]["position"]
            lo, hi = lim.soft
            if not lo <= pos + delta <= hi:
                raise Refused(
                    422,
                    "limit",
                    f"{manipulator}.{joint} {pos:.4g} + {delta:g} leaves the soft limits "
                    f"[{lo:.4g}, {hi:.4g}]",
                )
        try:
            self.twin.jog(manipulator, joint, velocity, delta)
        except ValueError as exc:
            raise Refused(422, "limit", str(exc)) from exc
        self._accepted(seq)
        self._jogging = (manipulator, joint) if velocity is not None else None
        self._snap = self.twin.snapshot()
        return {"accepted": True, "time_s": self.now}

    def cmd_stop(self, user: str, role: str = "") -> dict[str, Any]:
        reason = f"STOP by {user}"
        if self.latched and self.last_stop is not None:
            # latched already (a STOP, a fault): the stop under way stands (the twin keeps
            # it) and so does its record; a second copy of one press (the pages send it
            # both ways) or a later press must not restart its timing, nor turn a fault's
            # category 1 stop into a category 2 one on record
            at_rest = self.last_stop["standstill_time_s"] is not None
            planned = 0.0 if at_rest else self._stopping_bound()
        else:
            planned = self._begin_stop(reason, category=2)
        if reason not in self.alarms:
            self.alarms.append(reason)
        return {
            "latched": True,
            "time_s": self.now,
            "planned_stopping_time_s": planned,
            "mode": self._mode(),
        }

    def cmd_alarm(self, text: str) -> dict[str, Any]:
        """From the web process: an alarm it must raise (e.g. a STOP it could not audit)."""
        self.alarm(str(text)[:500])
        return {"alarms": len(self.alarms)}

    def cmd_reset(self, user: str, login: str = "") -> dict[str, Any]:
        self.lease.require(user, login)
        if not self.latched:
            return {"latched": False, "mode": self._mode(), "reset": False}
        if self.twin_broken is not None:
            raise Refused(
                423,
                "fault",
                f"the cause persists: {self.twin_broken}; restart the console for a new live loop",
            )
        bad = _finite_walk({"joints": self._snap.get("joints")})
        if bad:  # before the standstill, which a NaN velocity never reaches
            raise Refused(423, "fault", f"the cause persists: non-finite value in {bad}")
        if not self._standstill():
            raise Refused(423, "stopping", "still stopping; reset once at standstill")
        self.latched = False
        self.latch_reason = None
        self.fault_reason = None
        self._escalation_audited = None  # the twin's hold clears its own
        self.alarms.clear()
        self.twin.hold()
        self._supersede()
        clear = getattr(self.twin, "clear_alarms", None)
        if clear is not None:
            clear()
        self._snap = self.twin.snapshot()
        return {"latched": False, "mode": self._mode(), "reset": True}

    def cmd_live_experiment(self, user: str, login: str = "", **options: Any) -> dict[str, Any]:
        """Start ``mns experiment``'s step or sine on the live machine (the lease holder,
        not latched); :meth:`cmd_live_experiment_result` reports it."""
        self._require_motion(user, login=login)
        self._require_still("an experiment")
        start = getattr(self.twin, "start_experiment", None)
        if start is None:
            raise Refused(
                422, "unsupported", 'this twin runs no live experiments; use "target": "sim"'
            )
        if options.get("controller", "ctc") != "ctc":
            raise Refused(
                422, "invalid", "the live machine runs its computed-torque servo; "
                'a PID comparison runs on "target": "sim"'
            )  # fmt: skip
        joint = options["joint"]
        if joint == "zeta":
            amplitude = float(options["amplitude_mm"]) * 1e-3
        else:
            amplitude = math.radians(float(options["amplitude_deg"]))
        try:
            duration = start(
                options["kind"], options.get("manipulator", "left"), joint, amplitude,
                frequency=options.get("frequency_hz"), cycles=float(options.get("cycles", 3)),
                move_time=options.get("move_time_s"), duration=options.get("duration_s"),
            )  # fmt: skip
        except ValueError as exc:
            raise Refused(422, "limit", str(exc)) from exc
        self._accepted(None)
        self._snap = self.twin.snapshot()
        return {"started": True, "duration_s": float(duration), "time_s": self.now}

    def cmd_live_identify(self, user: str, login: str = "", **options: Any) -> dict[str, Any]:
        """Start a Sec. III identification (friction or stiction) on one joint of the live
        machine (the lease holder, not latched); :meth:`cmd_live_experiment_result`
        reports the estimate, with the session's recording that holds the same rows."""
        self._require_motion(user, login=login)
        self._require_still("an identification")
        start = getattr(self.twin, "start_identification", None)
        if start is None:
            raise Refused(
                422, "unsupported", 'this twin identifies nothing live; use "target": "sim"'
            )
        amp = options.get("amplitude_deg")
        try:
            duration = start(
                options["experiment"], options.get("manipulator") or "left",
                options.get("joint") or "phi", frequencies_hz=options.get("frequencies_hz"),
                cycles=options.get("cycles"),
                amplitude=None if amp is None else math.radians(float(amp)),
            )  # fmt: skip
        except ValueError as exc:
            raise Refused(422, "limit", str(exc)) from exc
        self._accepted(None)
        self._snap = self.twin.snapshot()
        return {
            "started": True,
            "duration_s": float(duration),
            "time_s": self.now,
            "recording": getattr(self.recorder, "current_id", None),
        }

    def cmd_live_experiment_result(self, user: str = "") -> dict[str, Any]:
        """``running``, ``done`` with the CONTRACT JSON, or ``failed`` with the reason (a
        STOP, a fault or a lost lease interrupted it)."""
        result = getattr(self.twin, "experiment_result", None)
        res = result() if result is not None else None
        if res is not None:
            if res.get("source") == "live" and self.recorder is not None:
                res["recording"] = getattr(self.recorder, "current_id", None)
            return {"status": "done", "result": res}
        if getattr(self.twin, "experiment_running", False) and not self.latched:
            return {"status": "running"}
        why = self.latch_reason or self.fault_reason or "interrupted"
        return {"status": "failed", "reason": str(why)}

    # ---- state --------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        s = dict(self._snap)
        if self.fault_reason is not None:
            s["mode"] = "fault"
        elif self.latched and s.get("mode") not in MOVING:
            s["mode"] = "stopped"
        s["alarms"] = list(s.get("alarms") or []) + self.alarms
        if self.lag_warnings:
            s["alarms"].append(
                f"loop lag over {self.safety.lag_warn_s * 1e3:.0f} ms counted "
                f"{self.lag_warnings} times (max {self.max_lag_s * 1e3:.1f} ms)"
            )
        s["lease"] = self.lease.as_dict(self.now)
        s["stop_latched"] = self.latched
        s["latch_reason"] = self.latch_reason
        s["last_stop"] = self.last_stop
        s["loop"] = {
            "lag_s": self.lag_s,
            "max_lag_s": self.max_lag_s,
            "lag_warnings": self.lag_warnings,
            "lag_warn_s": self.safety.lag_warn_s,
            "lag_fault_s": self.lag_fault_s,
            "paused_s": self.paused_s,
            "plan_wall_s": self.plan_wall_s,
            "plan_cpu_s": self.plan_cpu_s,
            "plans_replanned": self.plans_replanned,
            "plans_queued": dict(self.plans_queued),
            "lag_histogram_bins_s": list(self.LAG_BINS_S),
            "lag_histogram": list(self.lag_histogram),
            "scheduling": self.scheduling,
            "injected_stall": self.injected_stall,
            # the plant the servo drives (servo.plant; MNS_PLANT)
            "plant": str(getattr(self.twin, "plant", "embedded")),
        }
        s["recording"] = getattr(self.recorder, "current_id", None)
        s["live_loop"] = {"alive": True, "crash": self.crash_words or None, "pid": os.getpid()}
        # when this state left the live loop (Unix time, s): telemetry age at a client
        s["published_unix_s"] = time.time()
        return s
