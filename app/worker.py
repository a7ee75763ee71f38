"""The live loop's process, and the web process's handle on it.

The worker (:func:`worker_main`, started with the ``spawn`` method) owns the twin and
the :class:`~app.supervisor.Supervisor`. Simulated time is locked to wall time: each
pass advances the twin by the servo ticks that wall time has made due, in chunks that
end on every telemetry instant, on the lease's heartbeat deadline and, during a stop, on
its reference's end and every 2 ms to its standstill, so the supervisor's checks happen
on time in simulated time.  Each command carries the instant the web process handed it
over; the lease stamps heartbeats with it, on the loop's schedule
(``Supervisor.heard_s``), so a late loop does not count its lateness as the operator's.
Commands are applied between chunks, that is at servo ticks.  Field plans (``plan``,
``target``: 40-70 ms of IK) are computed on a planning thread while the loop runs on,
STOP and heartbeats included: a move is planned to join a moving reference far enough
ahead for its plan to be ready, and is started at exactly that tick
(``app.supervisor.PlanJob``). While any other command is handled in line, simulated time
pauses; the pause is reported as ``loop.paused_s`` and not as lag.  Lag (simulated time
behind wall time after a chunk) is what the supervisor judges; a pass that starts
further behind than the lag fault is judged before its chunk runs, so a stalled loop
stops the machine at the stalled instant, not one chunk later.

The channel is one duplex pipe of tuples:

- web -> worker: ``("cmd", id, kind, payload, sent_monotonic_s)`` and ``("shutdown",)``;
- worker -> web: ``("ready", info)``, ``("state", snapshot)`` at ``state_rate_hz`` of
  simulated time and after every command, ``("ack", id, ok, result_or_error)``.

The worker persists the joints to ``last_pose.json`` every ``persist_period_s`` and at
shutdown (a shutdown while moving stops the machine to standstill first, latched:
``Supervisor.stop_for_shutdown``); a new worker starts the twin there, stopped.  If the
worker dies, the client notices at once (the pipe's end of file), reports ``mode:
fault``, writes the last pose it was told (at most one state period old, newer than the
worker's own file) and starts a new worker, which comes up latched in a fault ("the
live loop crashed ..."), audits the crash and never resumes a motion; the lease holder
resets it.

Fault injection (docs/reliability.md) is accepted only when the server was started
with ``MNS_FAULT_INJECTION=1`` in its environment (never by default): the command
``inject`` with ``{"fault": "stall", "seconds": s}`` stops the loop for ``s`` of wall
time, outside the command pause, so it counts as lag exactly as a descheduled process
would; ``{"fault": "audit_write_failure", "on": bool}`` makes the worker's audit writes
fail.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import dataclasses
import gc
import importlib
import itertools
import json
import logging
import math
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from app.lease import Refused
from app.supervisor import WEB_WAIT_S

log = logging.getLogger("mns.worker")

MAX_CHUNK_S = 0.02
RECORD_CHUNK_S = 0.25
#: how long the loop waits for a command when no tick is due, s (bounds command latency)
IDLE_POLL_S = 0.003
FAULT_INJECTION_ENV = "MNS_FAULT_INJECTION"
#: the worker's GIL switch interval, s (CPython's default is 5 ms)
PLAN_GIL_SWITCH_S = 0.001
#: the longest stall a fault injection may ask for, s
MAX_STALL_S = 5.0


def fault_injection_enabled() -> bool:
    """True only when the server's environment says ``MNS_FAULT_INJECTION=1``."""
    return os.environ.get(FAULT_INJECTION_ENV, "") == "1"


@dataclass(frozen=True)
class WorkerConfig:
    config_path: str
    twin: str
    db_path: str
    recordings_dir: str
    pose_path: str
    state_rate_hz: float = 50.0
    persist_period_s: float = 0.5
    lag_fault_s: float | None = None
    jog_max_age_s: float | None = None
    recording_reserve_bytes: int = 1 << 30
    #: the plant the servo drives (servo.plant.plant_for); only a LiveTwin takes another
    plant: str = "embedded"
    #: set on a worker started after its predecessor died: what happened, in words
    crash: str | None = None


def plain(x: Any) -> Any:
    """numpy values to plain Python, so everything that leaves is JSON-able: a number
    that is not finite (a failed encoder's NaN) leaves as None (JSON's null; JSON has no
    NaN, and a state with one was a 500 at GET /state and a frame no page could parse)."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return plain(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def load_twin_class(spec: str) -> tuple[type, tuple[type[BaseException], ...]]:
    """``"module:Class"`` -> the class and the module's ``Unreachable`` (if any)."""
    mod_name, _, cls_name = spec.partition(":")
    mod = importlib.import_module(mod_name)
    cls = getattr(mod, cls_name or "LiveTwin")
    unreachable = getattr(mod, "Unreachable", None)
    return cls, ((unreachable,) if isinstance(unreachable, type) else ())


def _finite_joints(joints: Any) -> bool:
    """The CONTRACT form ``{"left"|"right": {"zeta"|"theta"|"phi": number}}``, exactly
    those keys, every number finite (what ``LiveTwin`` starts from)."""
    if not isinstance(joints, dict) or set(joints) != {"left", "right"}:
        return False
    for js in joints.values():
        if not isinstance(js, dict) or set(js) != {"zeta", "theta", "phi"}:
            return False
        for v in js.values():
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                return False
    return True


def read_pose(path: str | Path) -> dict[str, Any] | None:
    """The last persisted pose, or None if there is none.  One that is there but cannot
    be used (unreadable, or not finite joints: never start a twin there) is
    ``{"joints": None, "latched": why}``: the twin starts at home, latched, so a person
    looks first (worker review 2026-12-21: it started at home unlatched, and the file's
    "running", which latches an unclean end, was lost with it)."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.error("the persisted pose in %s cannot be read (%s); ignored", path, exc)
        return _unusable_pose(f"it cannot be read ({type(exc).__name__})")
    if not isinstance(data, dict) or not _finite_joints(data.get("joints")):
        log.error("the persisted pose in %s is not a finite pose; ignored", path)
        return _unusable_pose("it is not a finite pose")
    if not isinstance(data.get("latched"), str | None):
        data["latched"] = str(data["latched"])  # latched all the same, in its words
    if data.get("running") and data.get("latched") is None:
        data["latched"] = UNCLEAN_END  # (a file of before the flag has none: clean)
    return data


def _unusable_pose(why: str) -> dict[str, Any]:
    return {
        "joints": None,
        "latched": f"the recorded pose could not be used ({why}): started at home; check "
        "where the magnets stand before moving",
    }


#: why a start on a pose left "running" is latched: its live loop never shut down
UNCLEAN_END = "the console ended without a shutdown (a crash, a kill or a power loss)"


def write_pose(
    path: str | Path,
    joints: dict[str, Any],
    time_s: float,
    latched: str | None = None,
    running: bool = False,
) -> None:
    """Atomic and durable: write, fsync, rename.  Raises ValueError for joints that are
    not all finite (an encoder fault reads NaN): the last finite pose stays on disk.
    ``latched``: why a STOP or a fault was latched then (None: not latched); a worker
    started on this file comes up latched for it, so a restart does not clear a latch
    the lease holder never reset.  ``running``: written by a live loop while it runs
    (and at an end that was no shutdown); a start on such a file is latched for
    :data:`UNCLEAN_END` (:func:`read_pose`)."""
    joints = plain(joints)
    if not _finite_joints(joints):
        raise ValueError(f"not a finite pose: {joints}")
    path = Path(path)
    tmp = path.with_suffix(".tmp")
    doc = {
        "joints": joints,
        "time_s": float(time_s),
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "latched": None if latched is None else str(latched),
        "running": bool(running),
    }
    with open(tmp, "w") as f:
        json.dump(doc, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


#: periodic states kept for a reader that fell behind (the worker's Outbox and the web
#: process's StateHub): 2 state periods, 40 ms at 50 Hz.  A reader held up for one period
#: gets the state it missed (skipped, it was a 40 ms gap, past the 30 Hz floor); one
#: further behind jumps to the latest.  Kept short because a kept state reaches the
#: client older: with 4 the live benchmark's telemetry age p99 was 44-63 ms against 35
STATE_BACKLOG = 2


class Outbox:
    """The worker's sends to the web process, off the live loop's thread.

    A pipe blocks its writer when the reader falls behind; the web process (lower
    priority, busy with telemetry clients) must never stall the loop that way.  A sender
    thread writes, in order: a command's state and acknowledgement, and the periodic
    states, of which it keeps the last :data:`STATE_BACKLOG` not yet sent (a reader held
    up for a moment gets them all, one held up longer the freshest).
    """

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self._q: list[Any] = []
        self._periodic: collections.deque[Any] = collections.deque(maxlen=STATE_BACKLOG)
        self._cv = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="mns-outbox", daemon=True)
        self._thread.start()

    def reply(self, state: Any, ack: Any) -> None:
        """A command's answer, with the state it left (the web side reads them in order,
        after the periodic states before it)."""
        with self._cv:
            self._q += [*self._periodic, state, ack]
            self._periodic.clear()
            self._cv.notify()

    def state(self, state: Any) -> None:
        """A periodic state; the oldest unsent one goes if :data:`STATE_BACKLOG` wait."""
        with self._cv:
            self._periodic.append(state)
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._periodic and not self._closed:
                    self._cv.wait()
                if self._closed and not self._q and not self._periodic:
                    return
                batch, self._q = [*self._q, *self._periodic], []
                self._periodic.clear()
            try:
                for msg in batch:
                    self.conn.send(msg)
            except (BrokenPipeError, OSError):
                return

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(2.0)


def realtime_scheduling(priority: int = 10) -> str:
    """Ask the OS to run the live loop ahead of the web process and everything else:
    SCHED_FIFO at ``priority`` where permitted (root, or CAP_SYS_NICE), else a raised nice
    value, else nothing.  The loop sleeps between its blocks, and Linux keeps 5 % of each
    second for other tasks (sched_rt_runtime_us), so it cannot starve the machine.
    ``MNS_REALTIME=0`` leaves the scheduling alone.  Returns what was obtained."""
    if os.environ.get("MNS_REALTIME", "1") in ("0", "false", "no"):
        return "normal (MNS_REALTIME=0)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (AttributeError, OSError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, -10)
        return "nice -10"
    except (AttributeError, OSError):
        return "normal (no permission for real-time scheduling)"


def planning_scheduling() -> None:
    """The planning thread's scheduling, below the live loop's and above everything else.

    Under the loop's SCHED_FIFO the planner would not share a core by time slices with
    the loop's other threads (equal-priority FIFO threads run until they block): 3 lags
    over the 100 ms fault in 5 minutes under load.  At SCHED_OTHER it was preempted by the
    web process and the load while holding the GIL the loop then waited for: 1 lag over
    100 ms in 10 minutes.  SCHED_FIFO a few steps below the loop does neither: the loop
    preempts it at once, nothing else preempts it while it holds the GIL.  Where the
    process has no real-time scheduling this leaves the thread as it is."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_FIFO:
            return
        prio = os.sched_getparam(0).sched_priority
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, prio - 5)))
    except (AttributeError, OSError):
        pass


# ---- the worker process ---------------------------------------------------------------
def worker_main(conn: Connection, wc: WorkerConfig) -> None:
    """Entry point of the worker process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us with "shutdown"
    logging.basicConfig(level=logging.INFO, format="worker: %(message)s")
    from app import audit
    from app.db import Database
    from app.recordings import QueuedRecorder, Recorder
    from app.supervisor import PlanJob, Replan, Supervisor
    from twin.config import load_suite

    # the planning thread holds the GIL in long stretches; the loop's thread gets it
    # back within a millisecond instead of CPython's default 5 ms
    sys.setswitchinterval(PLAN_GIL_SWITCH_S)

    scheduling = realtime_scheduling()
    log.info("live loop scheduling: %s", scheduling)
    cfg = load_suite(wc.config_path)
    cls, unreachable = load_twin_class(wc.twin)
    restored = read_pose(wc.pose_path)
    joints = restored["joints"] if restored else None
    twin = cls(cfg, joints=joints) if wc.plant == "embedded" else cls(cfg, joints, plant=wc.plant)
    log.info("live loop plant: %s", wc.plant)
    db = Database(wc.db_path)
    # the disk is written off the loop's thread (the pose with fsync, the recording, the
    # supervisor's audit rows): a slow disk must not make the live loop lag; one writer
    # keeps the writes in order, and what fails there comes back as alarms
    writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mns-writer")
    io_errors: collections.deque[str] = collections.deque(maxlen=20)
    plain_recorder = Recorder(db, Path(wc.recordings_dir), wc.recording_reserve_bytes, io_errors)
    try:  # before any session of this worker: what a killed one left open is over
        stale = plain_recorder.close_stale()
        if stale:
            log.info("%d recording(s) a previous live loop left open marked ended", stale)
    except Exception:  # noqa: BLE001 - the index's end times are not worth a start
        log.exception("could not close the recordings left open")
    recorder = QueuedRecorder(plain_recorder, writer, io_errors)

    def on_event(action: str, params: dict, result: str, t: float) -> None:
        writer.submit(_audit_event, action, params, result, t, audit.now_utc())

    def _audit_event(action: str, params: dict, result: str, t: float, utc: str) -> None:
        try:
            audit.append(
                db,
                user="supervisor",
                role=None,
                action=action,
                params=params,
                status=200,
                result=result,
                sim_time_s=t,
                defer_on_failure=True,
                time_utc=utc,
            )
        except audit.AuditFailed as exc:  # never stop the loop for it: say so instead
            io_errors.append(f"audit trail unavailable ({exc}): {action} kept, to be recorded late")
        except Exception as exc:  # noqa: BLE001 - on the writer: nothing else would see it
            log.exception("audit row of %s not written", action)
            io_errors.append(f"audit trail unavailable ({exc}): {action} not recorded")

    sup = Supervisor(
        twin,
        cfg,
        unreachable=unreachable,
        on_event=on_event,
        recorder=recorder,
        restored=restored,
        lag_fault_s=wc.lag_fault_s,
        jog_max_age_s=wc.jog_max_age_s,
        crash=wc.crash,
    )
    injection = fault_injection_enabled()
    stall_s = 0.0

    def inject(
        fault: str = "", seconds: float = 0.0, on: bool = True, drive: str | None = None
    ) -> dict[str, Any]:
        nonlocal stall_s
        if not injection:
            raise Refused(
                403,
                "fault_injection_disabled",
                f"fault injection needs the server started with {FAULT_INJECTION_ENV}=1",
            )
        if fault == "stall":
            if not 0.0 < float(seconds) <= MAX_STALL_S:
                raise Refused(422, "invalid", f"stall seconds must be in (0, {MAX_STALL_S}]")
            stall_s = float(seconds)
            log.warning("fault injection: the loop stalls for %.3f s", stall_s)
            return {"fault": fault, "seconds": stall_s, "time_s": sup.now}
        if fault == "slow_disk":
            if not 0.0 < float(seconds) <= MAX_STALL_S:
                raise Refused(422, "invalid", f"slow disk seconds must be in (0, {MAX_STALL_S}]")
            db.hold_writes(float(seconds), wait=False)  # the writer thread waits, not the loop
            log.warning("fault injection: database writes hang for %.3f s", seconds)
            return {"fault": fault, "seconds": float(seconds), "time_s": sup.now}
        if fault == "drive":
            hit = getattr(sup.twin, "inject_drive_fault", None)
            if hit is None:
                raise Refused(422, "unsupported", "this twin has no drive faults to inject")
            try:
                res = hit(str(drive))
            except KeyError as exc:
                raise Refused(422, "invalid", f"unknown drive fault {drive!r}") from exc
            except ValueError as exc:
                raise Refused(422, "unsupported", str(exc)) from exc
            log.warning("fault injection: drive fault %s", drive)
            return {"fault": fault, **res}
        if fault == "audit_write_failure":
            db.fail_audit_writes = bool(on)
            log.warning("fault injection: audit writes %s", "fail" if on else "work again")
            return {"fault": fault, "on": bool(on), "time_s": sup.now}
        raise Refused(422, "invalid", f"unknown fault {fault!r}")

    sup.scheduling = scheduling
    # compile and warm up before the clock starts: a first advance may JIT the kernel
    twin.advance(1)
    twin.recording_chunk()
    sup.advance(0)
    warm = getattr(twin, "warm_up", None)
    if warm is not None:  # the planner's compiled code too (LiveTwin.warm_up)
        warm()
    # what start-up made (numba, scipy, magpylib: most of the heap) is never garbage:
    # out of the collector's sight, a full collection no longer stalls the loop (measured
    # up to 137 ms, on either thread, once plans ran beside the loop)
    gc.collect()
    gc.freeze()
    if wc.crash:
        at_pose = bool(restored and restored.get("joints"))
        on_event("worker_restart", {"restored": at_pose}, sup.crash_words, sup.now)
    period = float(twin.period_s)
    pub_dt = 1.0 / wc.state_rate_hz
    ppid = os.getppid()
    conn.send(("ready", {"pid": os.getpid(), "period_s": period, "restored": restored}))
    outbox = Outbox(conn)

    wall0 = time.monotonic()
    sim0 = float(twin.time_s)
    next_pub = sim0
    next_rec = sim0 + RECORD_CHUNK_S
    next_persist = wall0 + wc.persist_period_s

    unfinite = False  # said once per episode of a pose that is not finite
    #: the writer's last failure to save the pose, which the loop says in an alarm (once
    #: per episode; worker review 2026-12-21: only logged, so a restart came up at a pose
    #: hours old without a word before)
    write_failed: list[str] = []
    said_write_failure = False

    def _write(joints: dict, t: float, latched: str | None, running: bool = True) -> None:
        nonlocal unfinite
        try:
            write_pose(wc.pose_path, joints, t, latched, running=running)
            unfinite = False
            write_failed.clear()
        except ValueError as exc:  # e.g. an encoder reading NaN: keep the last finite pose
            if not unfinite:
                log.warning("pose not persisted, the last finite one kept: %s", exc)
            unfinite = True
        except Exception as exc:  # noqa: BLE001 - persistence must not stop the loop
            log.exception("could not persist the pose")
            write_failed[:] = [f"{type(exc).__name__}: {exc}"]

    pose_write: Future | None = None

    def persist() -> None:
        """Queue the pose, unless the last one is still being written (a slow disk): the
        next one carries a newer pose, and the writer's queue does not grow."""
        nonlocal pose_write, said_write_failure
        failed = list(write_failed)
        if failed and not said_write_failure:
            sup.alarm(
                f"the machine's pose cannot be saved ({failed[0]}): a restart now would "
                "start at the pose saved last; check the data disk"
            )
        said_write_failure = bool(failed)
        if pose_write is None or pose_write.done():
            pose_write = writer.submit(_write, twin.joints(), float(twin.time_s), sup.latched_for())

    # field plans are computed here, off the loop: STOP, heartbeats and the servo go on
    planner = ThreadPoolExecutor(
        max_workers=1, thread_name_prefix="mns-plan", initializer=planning_scheduling
    )
    pending: list[tuple[int, PlanJob, Future]] = []

    def epoch_now() -> int:  # read on the planning thread: a hint (PlanJob.compute)
        return int(sup.motion_epoch)

    def answer(cmd_id: int, kind: str, fn: Callable[[], Any]) -> tuple | None:
        """The ack of a command, or None if it went to the planner."""
        try:
            value = fn()
            if isinstance(value, PlanJob):
                pending.append((cmd_id, value, planner.submit(value.compute, epoch_now)))
                return None
            return ("ack", cmd_id, True, plain(value))
        except Replan as again:
            pending.append((cmd_id, again.job, planner.submit(again.job.compute, epoch_now)))
            return None
        except Refused as exc:
            err = {"status": exc.status, "code": exc.code, "message": exc.message}
            return ("ack", cmd_id, False, plain({**err, "extra": exc.extra}))
        except Exception as exc:  # noqa: BLE001 - answer, never die on a command
            log.error("command %s failed:\n%s", kind, traceback.format_exc())
            err = {"status": 500, "code": "internal", "message": f"{kind}: {exc}"}
            return ("ack", cmd_id, False, {**err, "extra": {}})

    def command(kind: str, payload: dict) -> Any:
        if kind == "inject":
            return inject(**payload)
        job = sup.plan_job(kind, payload)
        return job if job is not None else sup.handle(kind, payload)

    #: how the loop ends: a shutdown from the web side, or its end unseen (the server
    #: crashed or was killed: the next start is latched, a person looks first)
    clean = False
    # a SIGTERM while the loop runs (systemctl stop signals the whole process group at
    # once, before the web process sends "shutdown"; worker review 2026-12-21: it killed
    # the loop mid-move) is taken as a shutdown: the motion brought to a controlled stop,
    # latched, saved.  Before the loop (start-up) and after it (the last writes) a
    # SIGTERM ends the process as it always did: nothing moves then
    terminated = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: terminated.set())
    try:
        while True:
            published = False
            while terminated.is_set() or conn.poll(0):
                msg: tuple[Any, ...] = ("shutdown",) if terminated.is_set() else conn.recv()
                if msg[0] == "shutdown":
                    clean = True
                    try:  # moving: stopped to standstill first, and latched
                        sup.stop_for_shutdown(max(1, int(MAX_CHUNK_S / period)))
                    except Exception:  # noqa: BLE001 - the pose and the latch are written
                        log.exception("the stop at shutdown failed")
                        sup.latched = True
                        sup.latch_reason = sup.latch_reason or "shut down while moving"
                    return
                _, cmd_id, kind, payload, *sent = msg
                t0 = time.monotonic()
                # when it was handed over, on the loop's schedule (the lease's stamp)
                sup.schedule_s = sim0 + (min(sent[0], t0) if sent else t0) - wall0
                # how long it took from the server's door to here (a slow audit write)
                sup.command_delay_s = max(0.0, t0 - sent[0]) if sent else 0.0
                reply = answer(cmd_id, kind, lambda: command(kind, payload))  # noqa: B023
                dt = time.monotonic() - t0
                wall0 += dt  # simulated time pauses while a command is handled in line
                sup.paused_s += dt
                if reply is not None:
                    outbox.reply(("state", plain(sup.state())), reply)
                    published = True
            # a computed plan is committed at its start tick (a move), or when it is ready
            for item in list(pending):
                cmd_id, job, fut = item
                if sup.twin_broken:  # simulated time stands: no tick will come
                    pending.remove(item)
                    sup.abandon_plan_job(job)
                    err = {"status": 503, "code": "unavailable", "extra": {},
                           "message": f"nothing was started: {sup.twin_broken}"}  # fmt: skip
                    outbox.reply(("state", plain(sup.state())), ("ack", cmd_id, False, err))
                    published = True
                    continue
                if not fut.done() or (job.kind == "target" and twin.time_s < job.join_s - 1e-9):
                    continue
                pending.remove(item)
                reply = answer(cmd_id, job.kind, lambda: sup.finish_plan_job(job, fut.result))  # noqa: B023
                if reply is not None:
                    outbox.reply(("state", plain(sup.state())), reply)
                    published = True
            stalled = 0.0
            if stall_s > 0.0:  # an injected stall: the loop does not run, time goes on
                time.sleep(stall_s)
                stalled, stall_s = stall_s, 0.0

            target = sim0 + (time.monotonic() - wall0)
            due = int((target - twin.time_s) / period + 1e-6)
            behind = target - twin.time_s
            if stalled:
                sup.injected_stall = {"seconds": stalled, "behind_s": behind, "time_s": sup.now}
            if behind > sup.lag_fault_s and not sup.twin_broken:
                # judged before the late chunk runs, so the fault stop starts at once
                sup.note_lag(behind)
            if due > 0 and not sup.twin_broken:
                n = chunk_ticks(
                    due,
                    period,
                    next_pub - twin.time_s,
                    (sup.ticks_until_deadline(), sup.ticks_until_stop_check()),
                    [job.join_s - twin.time_s for _, job, _ in pending if job.kind == "target"],
                )
                try:
                    sup.advance(n)
                except Exception as exc:  # noqa: BLE001 - a broken twin is a fault
                    log.error("twin.advance failed:\n%s", traceback.format_exc())
                    sup.twin_failed(exc)
                lag = sim0 + (time.monotonic() - wall0) - twin.time_s
                sup.note_lag(max(0.0, lag))
                if lag > sup.lag_fault_s:  # faulted: relock the clock
                    wall0, sim0 = time.monotonic(), float(twin.time_s)
                    sup.relocked(lag)  # the lease's stamps move with the schedule
            due_pub = twin.time_s >= next_pub - 1e-9
            if sup.twin_broken:  # its time stands: the state (in fault) goes on in wall time
                due_pub = time.monotonic() >= wall0 + (next_pub - sim0)
            if due_pub and not published:
                outbox.state(("state", plain(sup.state())))
                next_pub = max(next_pub + pub_dt, float(twin.time_s))
            if twin.time_s >= next_rec:
                chunk = twin.recording_chunk()
                recorder.append(chunk)  # queued for the writer (nothing if not recording)
                next_rec += RECORD_CHUNK_S
            while io_errors:  # what the writer could not write, in words
                sup.alarm(io_errors.popleft())
            now = time.monotonic()
            if now >= next_persist:
                persist()
                next_persist = now + wc.persist_period_s
            if os.getppid() != ppid:
                return
            if due <= 1 or sup.twin_broken:
                conn.poll(IDLE_POLL_S)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        return
    finally:
        planner.shutdown(wait=False, cancel_futures=True)
        if recorder.active:
            try:
                recorder.append(twin.recording_chunk())
            except Exception:  # noqa: BLE001 - a failed twin: close what was recorded
                log.exception("the recording's last chunk could not be taken")
            recorder.stop()
        try:  # the last pose, after any still being written
            # a shutdown marks the pose clean; any other end leaves it "running", so the
            # next start is latched (a person looks before anything moves)
            writer.submit(_write, twin.joints(), float(twin.time_s), sup.latched_for(), not clean)
        except Exception:  # noqa: BLE001
            log.exception("the last pose could not be queued")
        # the last writes may wait for a disk that hangs: a SIGTERM ends them, as before
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        writer.shutdown(wait=True)  # what was queued is written
        audit.flush_deferred_quietly(db)  # and what was kept while the trail failed
        outbox.close()
        db.close()


# ---- the web side ---------------------------------------------------------------------
class WorkerUnavailable(Exception):
    """The live loop could not take a command, or did not answer it.  ``sent``: it had
    the command (it died or went silent after): what it did of it is not known.
    ``gone``: no live loop runs (it is restarting, or died with the command), as opposed
    to one that runs and did not answer in time."""

    def __init__(self, message: str, sent: bool = False, gone: bool = False) -> None:
        super().__init__(message)
        self.sent = sent
        self.gone = gone


class WorkerRefused(Refused):
    """The live loop's refusal of a command, as the web side receives it."""


def chunk_ticks(
    due: int,
    period: float,
    to_publish_s: float,
    limits: tuple[int | None, ...],
    to_starts_s: list[float],
) -> int:
    """Servo ticks the loop's next chunk runs, at least 1: what is ``due`` (>= 1, the ticks
    behind wall time), at most MAX_CHUNK_S of them, ending on the next state publication
    (``to_publish_s`` ahead), on each of the supervisor's ``limits`` (ticks to the
    lease's deadline, to a stop's next check; None: no limit) and on the start tick of
    each waiting move (``to_starts_s`` ahead, s; one due within 1e-9 s limits nothing)."""
    n = min(due, max(1, int(MAX_CHUNK_S / period)))
    n = min(n, max(1, math.ceil(to_publish_s / period - 1e-6)))
    for limit in limits:
        if limit is not None:
            n = min(n, limit)
    for ahead in to_starts_s:  # stop on a waiting move's start tick
        if ahead > 1e-9:
            n = min(n, max(1, round(ahead / period)))
    return n


def _settle(fut: Future, result: Any = None, exc: BaseException | None = None) -> None:
    """Complete ``fut`` unless it already is: the awaiting request may cancel it at any
    moment (a 30 s timeout, a closed connection), also between a check and the set."""
    try:
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(result)
    except concurrent.futures.InvalidStateError:
        pass


#: STOPs kept for the next live loop while none runs (one is enough to latch it; the rest
#: are its record); more are answered the same and not kept
MAX_CARRIED_STOPS = 16


class WorkerClient:
    """Starts the worker, keeps the latest state, sends commands and awaits their acks."""

    def __init__(
        self,
        wc: WorkerConfig,
        on_state: Callable[[dict[str, Any]], None] | None = None,
        start_timeout_s: float = 180.0,
        hang_timeout_s: float | None = None,
    ) -> None:
        self.wc = wc
        self.on_state = on_state
        self.start_timeout_s = start_timeout_s
        #: a worker that sends nothing for this long (it sends its state at 30 Hz or more)
        #: is hung: killed, and restarted like a crashed one (latched, no motion)
        self.hang_timeout_s = hang_timeout_s
        #: one entry per hang the watchdog ended: silence, s, and when (monotonic s)
        self.hangs: list[dict[str, Any]] = []
        self._last_msg = time.monotonic()
        self._hung: float | None = None
        self.state: dict[str, Any] | None = None
        self.info: dict[str, Any] = {}
        self.restarts = 0
        #: one entry per worker death: exit code, when the client noticed (monotonic s)
        self.crashes: list[dict[str, Any]] = []
        self._fresh = False
        self._ctx = mp.get_context("spawn")
        self._ids = itertools.count(1)
        self._pending: dict[int, concurrent.futures.Future] = {}
        self._lock = threading.Lock()
        self._closing = False
        self._conn: Connection | None = None
        self._proc: Any = None
        self._reader: threading.Thread | None = None
        #: STOPs no live loop could take (it was restarting, or died with them), handed
        #: to the next one the moment it is up (:meth:`_carry_stop`)
        self._carried: list[dict[str, Any]] = []

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    @property
    def silent_s(self) -> float:
        """Wall s since the worker last sent anything (it sends its state at 50 Hz)."""
        return max(0.0, time.monotonic() - self._last_msg)

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive() and self._conn is not None

    def start(self) -> None:
        self._spawn()
        self._reader = threading.Thread(
            target=self._read_loop, name="mns-worker-reader", daemon=True
        )
        self._reader.start()
        if self.hang_timeout_s is not None:
            threading.Thread(target=self._watchdog, name="mns-worker-watchdog", daemon=True).start()

    def _watchdog(self) -> None:
        assert self.hang_timeout_s is not None
        period = min(0.25, self.hang_timeout_s / 4)
        while not self._closing:
            time.sleep(period)
            proc = self._proc
            silent = time.monotonic() - self._last_msg
            if (
                self._conn is None
                or proc is None
                or self._hung is not None
                or silent <= self.hang_timeout_s
            ):
                continue
            log.error("the live-loop worker sent nothing for %.1f s: killing it", silent)
            self._hung = silent
            self.hangs.append({"silent_s": silent, "detected_monotonic_s": time.monotonic()})
            try:
                proc.kill()  # the reader then sees the pipe's end and restarts it
            except (OSError, ValueError):
                pass

    def _spawn(self, wc: WorkerConfig | None = None) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        self._fresh = False
        proc = self._ctx.Process(target=worker_main, args=(child, wc or self.wc), name="mns-worker")
        proc.daemon = True
        proc.start()
        child.close()
        if not parent.poll(self.start_timeout_s):
            proc.kill()
            raise RuntimeError("the live-loop worker did not start in time")
        try:
            msg = parent.recv()
        except EOFError as exc:
            proc.join(5)
            raise RuntimeError(
                f"the live-loop worker died at start (exit {proc.exitcode})"
            ) from exc
        if msg[0] != "ready":
            raise RuntimeError(f"unexpected first message from the worker: {msg[0]!r}")
        self.info = msg[1]
        self._last_msg = time.monotonic()
        with self._lock:
            closing = self._closing
            if not closing:
                self._proc, self._conn = proc, parent
        if closing:
            # the server began to close while this one started (a crash during the
            # shutdown): shut it down too, never leave a live loop nobody listens to
            with contextlib.suppress(OSError):
                parent.send(("shutdown",))
            proc.join(10.0)
            if proc.is_alive():
                proc.kill()
                proc.join(5)
            parent.close()
            return
        self._hand_over_carried()

    def _read_loop(self) -> None:
        while not self._closing:
            conn = self._conn
            try:
                assert conn is not None
                msg = conn.recv()
            except (EOFError, OSError, AssertionError):
                self._on_death()
                continue
            self._last_msg = time.monotonic()
            try:
                self._handle(msg)
            except Exception:  # noqa: BLE001 - the reader is all the web side hears by
                log.exception("the live loop's message %r could not be handled", msg[:1])

    def _handle(self, msg: tuple) -> None:
        if msg[0] == "state":
            self._fresh = True
            self.state = msg[1]
            if self.on_state is not None:
                self.on_state(msg[1])
        elif msg[0] == "ack":
            with self._lock:
                fut = self._pending.pop(msg[1], None)
            if fut is not None:
                _settle(fut, result=(msg[2], msg[3]))

    def _on_death(self) -> None:
        t_detect = time.monotonic()
        with self._lock:
            self._conn = None
            pending, self._pending = self._pending, {}
        for fut in pending.values():
            _settle(fut, exc=WorkerUnavailable("the live loop stopped", sent=True, gone=True))
        if self._proc is not None:
            self._proc.join(5)
            if self._proc.is_alive():
                # its pipe broke but it runs on: never two live loops (the old one would
                # go on stepping a twin, and a real drive, nobody listens to)
                log.error("the live-loop worker %s outlived its pipe: killing it", self._proc.pid)
                self._proc.kill()
                self._proc.join(5)
        if self._closing:
            return
        code = self._proc.exitcode if self._proc is not None else None
        hung, self._hung = self._hung, None
        if code == 0 and hung is None and self._closing_soon():
            return  # its SIGTERM was the server's too (systemctl stop): no restart
        log.error("the live-loop worker ended (exit %s); starting a new one", code)
        crash: str | None
        if hung is not None:
            words = f"the live loop stopped answering for {hung:.1f} s; it was ended and restarted"
            crash = words
        elif code == 0:
            # it shut itself down on a SIGTERM (a stop to standstill, latched if it moved,
            # its pose saved): a clean restart from that pose, not a crash (review)
            words = "the live loop was shut down by a signal (exit 0) and was restarted"
            crash = None
        else:
            words = f"the live loop crashed (exit {code}) and was restarted"
            crash = words
        self.crashes.append({"exit": code, "detected_monotonic_s": t_detect})
        last = self.state
        # (exit 0: it shut down by itself, on a SIGTERM, and saved its own pose, clean)
        if last is not None and self._fresh and code != 0:
            # the pose it last reported (one state period old at most) is newer than
            # the one it persisted (persist_period_s old at most): start the new one there
            try:
                joints = {
                    m: {j: float(v["position"]) for j, v in js.items()}
                    for m, js in last["joints"].items()
                }
                latched = last.get("stop_latched") and (last.get("latch_reason") or "latched")
                write_pose(
                    self.wc.pose_path, joints, float(last["time_s"]), latched or None, running=True
                )
            except (KeyError, TypeError, ValueError, OSError):
                log.exception("could not write the last reported pose")
        if last is not None:
            # what the next loop comes up with, said now: no lease, latched (review
            # 2026-12-21: the old holder and "not latched" stood beside mode fault)
            self.state = {
                **last,
                "mode": "fault",
                "lease": None,
                "stop_latched": True,
                "latch_reason": f"{words}; restarting it, no motion",
                "alarms": [*last.get("alarms", []), f"{words}; restarting it, no motion"],
                "live_loop": {"alive": False, "restarts": self.restarts},
            }
            if self.on_state is not None:
                self.on_state(self.state)
        while not self._closing:
            try:
                self._spawn(dataclasses.replace(self.wc, crash=crash))
                self.restarts += 1
                return
            except Exception:  # noqa: BLE001
                log.exception("worker restart failed; retrying in 1 s")
                time.sleep(1.0)

    #: how long a worker that shut itself down (exit 0, a SIGTERM) is given for the
    #: server's own close to follow before it is restarted: systemctl stop signals both
    #: processes, and the web process reaches close() after uvicorn closed its connections
    SIGNALLED_CLOSE_WAIT_S = 5.0

    def _closing_soon(self) -> bool:
        """Whether the server begins to close within :data:`SIGNALLED_CLOSE_WAIT_S`."""
        t_end = time.monotonic() + self.SIGNALLED_CLOSE_WAIT_S
        while not self._closing and time.monotonic() < t_end:
            time.sleep(0.05)
        return self._closing

    def submit(
        self, kind: str, payload: dict[str, Any], heard_s: float | None = None
    ) -> concurrent.futures.Future:
        """Hand a command over.  ``heard_s``: when the web process received it (monotonic
        s, before its login was checked); the handover's instant if None."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        cmd_id = next(self._ids)
        with self._lock:
            conn = self._conn
            if conn is None:
                fut.set_exception(WorkerUnavailable("the live loop is restarting", gone=True))
                return fut
            self._pending[cmd_id] = fut
            try:
                # when the web process received it, else handed it over (CLOCK_MONOTONIC
                # is the machine's, the same in both processes): the lease's stamp of a
                # heartbeat, not held back by the login's check (a slow database read)
                now = time.monotonic()
                sent = now if heard_s is None else min(float(heard_s), now)
                conn.send(("cmd", cmd_id, kind, payload, sent))
            except (OSError, ValueError) as exc:
                self._pending.pop(cmd_id, None)
                fut.set_exception(WorkerUnavailable(str(exc), gone=True))  # its pipe broke
        return fut

    async def call(
        self,
        kind: str,
        payload: dict[str, Any],
        timeout_s: float = WEB_WAIT_S,
        heard_s: float | None = None,
    ) -> Any:
        """Send a command; the result, or raises WorkerRefused / WorkerUnavailable."""
        fut = self.submit(kind, payload, heard_s)
        try:
            try:
                ok, result = await asyncio.wait_for(asyncio.wrap_future(fut), timeout_s)
            except TimeoutError as exc:
                raise WorkerUnavailable(
                    f"the live loop did not answer {kind} in {timeout_s} s", sent=True
                ) from exc
        except WorkerUnavailable as exc:
            if kind != "stop" or not exc.gone:
                # (a loop that runs but did not answer in time has the STOP in its pipe:
                # it is not restarting, and the answer must not say so; review)
                raise
            return self._carry_stop(payload, exc)
        if not ok:
            raise WorkerRefused(
                result["status"], result["code"], result["message"], **result["extra"]
            )
        return result

    def _carry_stop(self, payload: dict[str, Any], why: WorkerUnavailable) -> dict[str, Any]:
        """A STOP no live loop could take (restarting) or answer (it died, or hung and
        was ended, with it): taken all the same, never refused (worker review 2026-12-21: it
        was a 503 for the seconds of a restart, and the page's three tries were spent in
        milliseconds).  No loop runs, and the next comes up latched (a restart never
        resumes motion); the STOP is handed to it the moment it is up, so its latch holds
        this STOP too.  The answer says so (``carried_over``)."""
        self._keep_carried(dict(payload))
        log.warning("STOP by %s taken while the live loop could not (%s): handed to the "
                    "next live loop", payload.get("user"), why)  # fmt: skip
        self._hand_over_carried()  # the loop may be back already
        last = self.state or {}
        return {
            "latched": True,
            "time_s": float(last.get("time_s", 0.0)),
            "planned_stopping_time_s": 0.0,
            "mode": "fault",
            "carried_over": True,
        }

    def _keep_carried(self, payload: dict[str, Any]) -> None:
        with self._lock:
            if len(self._carried) < MAX_CARRIED_STOPS:
                self._carried.append(payload)

    def _hand_over_carried(self) -> None:
        """Send the carried STOPs to the loop now up; one it dies with is carried again."""
        with self._lock:
            if self._conn is None or not self._carried:
                return
            carried, self._carried = self._carried, []
        for payload in carried:
            fut = self.submit("stop", payload)

            def again(f: concurrent.futures.Future, payload: dict[str, Any] = payload) -> None:
                if isinstance(f.exception(), WorkerUnavailable) and not self._closing:
                    self._keep_carried(payload)  # this one died with it: the next takes it

            fut.add_done_callback(again)

    def close(self, timeout_s: float = 10.0) -> None:
        with self._lock:  # with _spawn's check: a worker starting now is shut down there
            self._closing = True
            conn = self._conn
        if conn is not None:
            try:
                conn.send(("shutdown",))
            except OSError:
                pass
        if self._proc is not None:
            self._proc.join(timeout_s)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(5)
        if conn is not None:
            conn.close()


class StateHub:
    """The states for WebSocket clients: the reader thread publishes, tasks await.

    It keeps the last :data:`STATE_BACKLOG` states: a client's sender held up for a
    moment (the event loop busy with another request) sends the ones it missed in order,
    so the client skips no state period; one further behind jumps to the latest.
    """

    def __init__(self) -> None:
        self.version = 0
        self._ring: collections.deque[tuple[int, dict[str, Any]]] = collections.deque(
            maxlen=STATE_BACKLOG
        )
        #: each kept state's JSON text, made once for all the clients (by version)
        self._texts: dict[int, str] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._event: asyncio.Event | None = None

    @property
    def latest(self) -> dict[str, Any] | None:
        return self._ring[-1][1] if self._ring else None

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._event = asyncio.Event()

    def publish_threadsafe(self, snap: dict[str, Any]) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._publish, snap)
        except RuntimeError:  # the loop closed meanwhile
            pass

    def _publish(self, snap: dict[str, Any]) -> None:
        self.version += 1
        self._ring.append((self.version, snap))
        first = self._ring[0][0]
        for v in [v for v in self._texts if v < first]:
            del self._texts[v]
        ev, self._event = self._event, asyncio.Event()
        if ev is not None:
            ev.set()

    async def next(self, after: int, timeout_s: float = 5.0) -> tuple[dict[str, Any] | None, int]:
        """The state after version ``after`` if it is still kept, else the latest (a new
        client, or one more than :data:`STATE_BACKLOG` behind); after ``timeout_s``
        without a new one, the latest again."""
        if self.version <= after and self._event is not None:
            try:
                await asyncio.wait_for(self._event.wait(), timeout_s)
            except TimeoutError:
                pass
        if self.version <= after or not self._ring or after + 1 < self._ring[0][0]:
            return self.latest, self.version
        return self._ring[after + 1 - self._ring[0][0]][1], after + 1

    async def next_text(self, after: int, timeout_s: float = 5.0) -> tuple[str | None, int]:
        """:meth:`next` as the JSON text a WebSocket sends (what Starlette's
        ``send_json`` writes), encoded once per state for all the clients: twenty
        clients at 50 Hz encoded the same state a thousand times a second."""
        snap, version = await self.next(after, timeout_s)
        if snap is None:
            return None, version
        text = self._texts.get(version)
        if text is None:
            text = json.dumps(snap, separators=(",", ":"), ensure_ascii=False)
            if self._ring and version >= self._ring[0][0]:
                self._texts[version] = text
        return text, version
