"""The supervisor at unit level (no processes): faults, lag, lease deadlines.

With the fake twin (kinematics only), and the real :class:`twin.live.LiveTwin` for the
stopping times of CONTRACT/issue #5 ("needs the real twin" tests at the end).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from fake_twin import FakeTwin

from app.lease import Refused
from app.supervisor import Replan, Supervisor
from app.worker import MAX_CHUNK_S, chunk_ticks


@pytest.fixture
def sup(suite_cfg) -> Supervisor:
    return Supervisor(FakeTwin(suite_cfg), suite_cfg)


def _heard(cfg) -> tuple[Supervisor, list[tuple[str, str]]]:
    """A supervisor of the fake twin and the (action, result) of each event it audits."""
    events: list[tuple[str, str]] = []
    sup = Supervisor(FakeTwin(cfg), cfg, on_event=lambda a, p, r, t: events.append((a, r)))
    return sup, events


def test_non_finite_state_faults_with_words(sup: Supervisor) -> None:
    sup.twin.inject_nan = True
    sup.advance(1)
    s = sup.state()
    assert s["mode"] == "fault" and s["stop_latched"]
    assert "non-finite value in joints.left.theta.velocity" in " ".join(s["alarms"])
    sup.handle("acquire", {"user": "a", "role": "service"})
    with pytest.raises(Refused) as e:
        sup.handle("reset", {"user": "a"})
    assert e.value.status == 423 and e.value.code == "fault"  # the cause persists
    assert "non-finite value in joints.left.theta.velocity" in e.value.message  # not "stopping"
    sup.twin.inject_nan = False
    sup.advance(1)
    assert sup.handle("reset", {"user": "a"})["reset"] is True


def test_a_twin_that_raises_latches_a_fault_no_reset_clears(suite_cfg) -> None:
    sup, events = _heard(suite_cfg)
    sup.handle("acquire", {"user": "a", "role": "service"})
    sup.handle("jog", {"user": "a", "manipulator": "left", "joint": "phi", "velocity": 0.05})
    sup.advance(40)
    assert sup.state()["mode"] == "moving"
    sup.twin_failed(RuntimeError("drive 3 stopped answering"))
    s = sup.state()
    assert s["mode"] == "fault" and s["stop_latched"]  # told to brake: category 1
    assert sup.last_stop is not None and sup.last_stop["category"] == 1
    assert "fault: the twin failed: drive 3 stopped answering" in s["alarms"]
    assert events == [("fault", "the twin failed: drive 3 stopped answering")]
    for kind, p in (
        ("jog", {"manipulator": "left", "joint": "phi", "velocity": 0.05}),
        ("reset", {}),
    ):
        with pytest.raises(Refused) as e:
            sup.handle(kind, {"user": "a", **p})
        assert e.value.status == 423, kind
    assert "restart the console" in e.value.message
    assert sup.handle("stop", {"user": "b"}) is not None  # STOP is still taken


def test_a_fault_stops_planned_time_is_never_under_the_twins_own_plan(sup: Supervisor) -> None:
    """A stop on the path (twin.live.PathStop) can take longer than the speeds over the
    acceleration limits say: the fault's planned stopping time takes the twin's own."""
    sup.handle("acquire", {"user": "a", "role": "service"})
    sup.handle("jog", {"user": "a", "manipulator": "left", "joint": "phi", "velocity": 0.05})
    sup.advance(40)
    sup.twin.planned_stop_s = 2.5
    sup.twin_failed(RuntimeError("drive 3 stopped answering"))
    ls = sup.state()["last_stop"]
    assert ls["category"] == 1
    assert ls["planned_stopping_time_s"] >= 2.5 + sup.safety.stop_detection_s


def test_a_jog_or_an_experiment_starts_from_standstill_only(sup: Supervisor) -> None:
    """Each takes the reference from where it is with the other joints held: from a
    moving machine that would stop them in one tick.  A hold-to-jog's repeats go on."""
    sup.handle("acquire", {"user": "a", "role": "service"})
    phi = {"user": "a", "manipulator": "left", "joint": "phi"}
    sup.handle("target", {"user": "a", "direction": [1.0, 0.0, 0.0]})
    sup.advance(20)
    assert sup.state()["mode"] == "moving"
    for kind, p in (
        ("jog", {**phi, "velocity": 0.05}),
        ("jog", {**phi, "delta": 0.01}),
        ("live_experiment", {**phi, "kind": "step", "amplitude_deg": 1.0}),
        ("live_identify", {**phi, "experiment": "stiction"}),
    ):
        with pytest.raises(Refused) as e:
            sup.handle(kind, p)
        assert e.value.status == 409 and e.value.code == "conflict", (kind, e.value.message)
        assert "the machine is moving" in e.value.message
    sup.handle("stop", {"user": "a"})
    while sup.state()["mode"] != "stopped":
        sup.advance(100)
    sup.handle("reset", {"user": "a"})
    assert sup.handle("jog", {**phi, "velocity": 0.05})["accepted"]  # from standstill
    sup.advance(100)
    assert sup.state()["mode"] == "moving"
    assert sup.handle("jog", {**phi, "velocity": 0.05})["accepted"]  # held: it goes on
    assert sup.handle("jog", {**phi, "velocity": 0.0})["accepted"]  # released: ramps down
    with pytest.raises(Refused) as e:  # another joint while phi still moves
        sup.handle("jog", {**phi, "joint": "theta", "velocity": 0.05})
    assert e.value.status == 409
    while sup.state()["mode"] == "moving":
        sup.advance(20)
    assert sup.handle("jog", {**phi, "joint": "theta", "delta": 0.01})["accepted"]
    sup.advance(10)
    with pytest.raises(Refused):  # a step jog is not a hold-to-jog's repeat
        sup.handle("jog", {**phi, "joint": "theta", "velocity": 0.05})


def test_following_error_over_its_bound_faults(sup: Supervisor, suite_cfg) -> None:
    bound = suite_cfg.safety.following_error_max[0]  # zeta, m
    sup.twin.following_error = 0.9 * bound
    sup.advance(1)
    assert sup.state()["mode"] != "fault"
    sup.twin.following_error = 1.1 * bound
    sup.advance(1)
    s = sup.state()
    assert s["mode"] == "fault" and "left.zeta following error" in " ".join(s["alarms"])


def test_lag_is_counted_and_faults_over_its_bound(sup: Supervisor, suite_cfg) -> None:
    warn, fault = suite_cfg.safety.lag_warn_s, suite_cfg.safety.lag_fault_s  # 20 ms, 100 ms
    for lag in (0.001, 1.5 * warn, 0.001, 1.5 * warn, 1.2 * warn, 0.0):
        sup.note_lag(lag)
    assert sup.lag_warnings == 2 and sup.state()["mode"] != "fault"  # episodes, not samples
    assert "counted 2 times" in " ".join(sup.state()["alarms"])
    sup.note_lag(1.01 * fault)
    assert sup.state()["mode"] == "fault"


def test_chunks_end_on_the_heartbeat_deadline(sup: Supervisor, suite_cfg) -> None:
    sup.handle("acquire", {"user": "a", "role": "clinician"})
    n = sup.ticks_until_deadline()
    assert n == round(suite_cfg.safety.heartbeat_timeout_s / suite_cfg.servo.period_s)
    sup.advance(n - 1)
    assert sup.state()["lease"] is not None
    sup.advance(1)
    assert sup.state()["lease"] is None


def test_a_late_loop_stamps_heartbeats_on_its_schedule(sup: Supervisor, suite_cfg) -> None:
    """The loop 0.45 s late (a stall) while heartbeats come every 0.1 s of wall time:
    each is stamped with when it was handed over, on the loop's schedule, not with the
    instant the stalled loop stands at, so the catch-up does not run past the deadline;
    one heard a timeout after the last lapses the lease, even where the late loop has not
    reached the deadline yet; a relock after a lag fault moves the stamps back with the
    schedule."""
    period = suite_cfg.servo.period_s
    timeout = suite_cfg.safety.heartbeat_timeout_s
    sup.schedule_s = sup.now
    sup.handle("acquire", {"user": "a", "role": "clinician"})
    stall, wall = 0.45, sup.now
    sent = [wall + 0.1 * k for k in range(1, 5)]  # handed over during the stall
    wall += stall
    for t in sent:  # heard when it ends, in order
        sup.schedule_s = t
        sup.handle("heartbeat", {"user": "a"})
    assert sup.lease.lease is not None
    assert sup.lease.lease.last_heartbeat_s == pytest.approx(sent[-1])
    next_hb, end = wall + 0.1, wall + 1.0
    while sup.now < end:  # catch up in 20 ms chunks, heartbeats on in wall time
        n = min(40, sup.ticks_until_deadline() or 40)
        sup.advance(n)
        wall = max(wall + 0.02 / 10, sup.now)  # catching up at 10x, then on time
        if wall >= next_hb:
            sup.schedule_s = wall
            sup.handle("heartbeat", {"user": "a"})
            next_hb = wall + 0.1
    assert sup.state()["lease"] is not None, sup.state()["alarms"]
    assert sup.lease.lease.heartbeat_gap_max_s < timeout
    # a relock after a lag fault drops ``lag`` of schedule: the stamps move back with it
    sup.schedule_s = sup.now + 0.3
    sup.handle("heartbeat", {"user": "a"})
    acquired = sup.lease.lease.acquired_s
    sup.relocked(0.3)
    assert sup.lease.lease.last_heartbeat_s == pytest.approx(sup.now)
    assert sup.lease.lease.acquired_s == pytest.approx(acquired - 0.3)
    assert sup.ticks_until_deadline() == round(timeout / period)
    # a late loop (now 0.1 s behind) hears a heartbeat a timeout after the last: lost
    last = sup.lease.lease.last_heartbeat_s
    sup.advance(round((timeout - 0.1) / period))
    assert sup.lease.lease is not None  # the loop alone has not reached the deadline
    sup.schedule_s = last + timeout + 0.001
    with pytest.raises(Refused) as e:
        sup.handle("heartbeat", {"user": "a"})
    assert e.value.status == 409 and e.value.code == "lease_required"
    assert sup.lease.lease is None
    assert any("lease of a lost: no heartbeat for 0.50 s" in a for a in sup.state()["alarms"])


def test_a_stop_the_twin_cannot_take_is_still_answered_latched_and_a_fault(suite_cfg) -> None:
    """Review: a twin that raised when told to stop made STOP raise (a 500, no audit row,
    no latch).  The latch comes first; the twin is broken from then on (its time stands),
    a fault in words and in the audit; every STOP after it is answered too."""
    sup, events = _heard(suite_cfg)
    sup.handle("acquire", {"user": "a", "role": "service"})
    sup.handle("jog", {"user": "a", "manipulator": "left", "joint": "phi", "velocity": 0.05})
    sup.advance(40)

    def boom(*_a: object) -> float:
        raise RuntimeError("drive 5 does not answer")

    sup.twin.stop = boom  # type: ignore[method-assign]
    sup.twin.fault = boom  # type: ignore[method-assign]
    for _ in range(2):
        r = sup.handle("stop", {"user": "b"})
        assert r["latched"] is True and math.isfinite(r["planned_stopping_time_s"]), r
    s = sup.state()
    assert s["mode"] == "fault" and s["stop_latched"], s
    assert sup.twin_broken and "could not be told to stop: drive 5" in sup.twin_broken
    assert events == [("fault", "the twin could not be told to stop: drive 5 does not answer")]
    with pytest.raises(Refused) as e:
        sup.handle("jog", {"user": "a", "manipulator": "left", "joint": "phi", "velocity": 0.05})
    assert e.value.status == 423
    with pytest.raises(Refused) as e:
        sup.handle("reset", {"user": "a"})
    assert e.value.status == 423 and "restart the console" in e.value.message


def test_a_shutdown_while_moving_stops_to_standstill_latched(suite_cfg) -> None:
    sup, events = _heard(suite_cfg)
    chunk = round(MAX_CHUNK_S / sup.twin.period_s)
    assert sup.stop_for_shutdown(chunk) is False and not sup.latched  # at rest: nothing
    sup.handle("acquire", {"user": "a", "role": "service"})
    sup.handle("jog", {"user": "a", "manipulator": "left", "joint": "phi", "velocity": 0.05})
    sup.advance(40)
    assert sup.state()["mode"] == "moving"
    assert sup.stop_for_shutdown(chunk) is True
    s = sup.state()
    assert s["mode"] == "stopped" and s["stop_latched"] and s["lease"] is None, s
    assert sup.last_stop is not None and sup.last_stop["standstill_time_s"] is not None
    assert "shut down while the machine moved" in (sup.latched_for() or "")
    assert [a for a, _ in events] == ["stop"]  # released with the console, not lost


def test_a_shutdown_during_a_faults_stop_runs_it_to_standstill(sup) -> None:
    """Review: a shutdown during a fault's stop (mode "fault", not "moving") ended the
    loop mid-deceleration; the stop on its way is run to standstill as a STOP's is."""
    sup.handle("acquire", {"user": "a", "role": "service"})
    sup.handle("jog", {"user": "a", "manipulator": "left", "joint": "phi", "velocity": 0.05})
    sup.advance(40)
    sup._fault("a test fault")
    assert sup.state()["mode"] == "fault" and sup.last_stop is not None
    assert sup.last_stop["standstill_time_s"] is None
    assert sup.stop_for_shutdown(round(MAX_CHUNK_S / sup.twin.period_s)) is True
    assert sup.last_stop["standstill_time_s"] is not None and sup.latched


def test_a_targets_lead_counts_one_target_before_it_at_most(sup) -> None:
    """Review: the targets a burst superseded are skipped when their turn comes, but the
    lead of the newest counted each of them as a plan to wait for (up to 1 s later)."""
    sup.handle("acquire", {"user": "a", "role": "clinician"})
    sup.plan_wall_s = 0.05
    one = sup.plan_lead_s()
    for d in ([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]):
        sup.plan_job("target", {"user": "a", "direction": d})
    assert sup.plans_queued["target"] == 3
    two = sup.plan_lead_s()
    assert two == pytest.approx(one + 1.5 * sup.plan_wall_s), (one, two)


def test_a_login_taking_the_lease_again_goes_on_from_its_newest_command(sup) -> None:
    """Review: the newest command number was forgotten whenever the lease changed hands,
    also from a login to no one and back to the same login, so a command of its last
    lease held up on the way (an older number) was accepted after a newer one had been.
    The same login goes on from its own newest; another login numbers afresh."""
    jog = {"manipulator": "left", "joint": "phi", "velocity": 0.05}
    sup.handle("acquire", {"user": "a", "role": "service", "login": "L1"})
    sup.handle("jog", {"user": "a", "login": "L1", "seq": 5, **jog})
    sup.advance(2000)  # the jog's 200 ms and its stop; no heartbeat: the lease lapses
    assert sup.lease.lease is None
    sup.handle("acquire", {"user": "a", "role": "service", "login": "L1"})
    with pytest.raises(Refused) as e:
        sup.handle("jog", {"user": "a", "login": "L1", "seq": 4, **jog})
    assert e.value.status == 409 and e.value.code == "stale_command", e.value.message
    sup.handle("release", {"user": "a", "login": "L1"})
    sup.handle("acquire", {"user": "a", "role": "service", "login": "L2"})
    sup.handle("jog", {"user": "a", "login": "L2", "seq": 1, **jog})  # its own numbers
    assert sup._last_seq == 1


def test_chunks_are_short_while_a_stop_runs(sup: Supervisor, suite_cfg) -> None:
    """From a stop to its standstill the loop's chunks end on the stop reference's end
    (a fault stop's brakes), then are at most the stop detection time (2 ms) until the
    standstill, which is so stamped within 2 ms; back to no limit at the standstill, or
    a second past the planned stop for a joint that will not settle."""
    period = suite_cfg.servo.period_s
    ticks = round(suite_cfg.safety.stop_detection_s / period)
    assert sup.ticks_until_stop_check() is None
    sup.handle("acquire", {"user": "a", "role": "service"})
    sup.handle("jog", {"user": "a", "manipulator": "left", "joint": "phi", "velocity": 0.05})
    sup.advance(40)
    assert sup.ticks_until_stop_check() is None  # moving: no stop
    sup.twin.planned_stop_s = 0.05  # the reference runs 50 ms more
    sup.handle("stop", {"user": "b"})
    assert sup.ticks_until_stop_check() == round(0.05 / period)
    sup.twin.planned_stop_s = 0.0  # the reference ended: settling
    seen = 0
    while sup.last_stop is not None and sup.last_stop["standstill_time_s"] is None:
        assert sup.ticks_until_stop_check() == ticks
        sup.handle("heartbeat", {"user": "a"})
        # the loop's chunk, 20 ms behind wall time (a loaded machine's catch-up)
        n = chunk_ticks(
            round(MAX_CHUNK_S / period),
            period,
            1.0,
            (sup.ticks_until_deadline(), sup.ticks_until_stop_check()),
            [],
        )
        assert n == ticks
        sup.advance(n)
        seen += 1
        assert seen < 10_000
    assert seen > 0 and sup.ticks_until_stop_check() is None
    # a stop that does not come to standstill: short chunks for a second past its plan
    assert sup.last_stop is not None
    sup.last_stop["standstill_time_s"] = None
    planned = sup.last_stop["planned_stopping_time_s"]
    sup.last_stop["time_s"] = sup.now - planned - sup.STOP_CHUNKS_FOR_S - 0.01
    assert sup.ticks_until_stop_check() is None


def test_a_chunk_ends_on_whatever_comes_first() -> None:
    """The loop's chunk (app.worker.chunk_ticks): what is due, at most MAX_CHUNK_S, and
    ending on the next publication, the supervisor's limits and a waiting move's start."""
    period = 0.0005
    most = round(MAX_CHUNK_S / period)
    assert chunk_ticks(10_000, period, 1.0, (None, None), []) == most  # catch-up, bounded
    assert chunk_ticks(3, period, 1.0, (None, None), []) == 3  # what is due
    assert chunk_ticks(100, period, 0.0026, (None,), []) == 6  # on (just past) publication
    assert chunk_ticks(100, period, 0.0025, (None,), []) == 5  # on it exactly
    assert chunk_ticks(100, period, -0.01, (None,), []) == 1  # a late one: one tick
    assert chunk_ticks(100, period, 1.0, (None, 4), []) == 4  # a stop's check
    assert chunk_ticks(100, period, 1.0, (7, 9), []) == 7  # the lease's deadline
    assert chunk_ticks(100, period, 1.0, (), [0.0035, 0.009]) == 7  # a move's start tick
    assert chunk_ticks(100, period, 1.0, (), [0.0, -0.3]) == most  # starts already due
    assert chunk_ticks(100, period, 1.0, (), [1e-5]) == 1  # a start within the tick


def test_a_lease_lapses_on_its_deadline_tick_hours_into_a_session() -> None:
    """Simulated time is a float sum of 20 ms chunks: at 40 000 s the chunk meant to end
    on the deadline can end an ulp short of it (safety review); the lapse is on it."""
    from app.lease import LeaseBook

    book = LeaseBook(0.5)
    t = 0.0
    for _ in range(2_000_000):  # 40 000 s of 20 ms chunks, summed as the loop does
        t += 0.02
    book.acquire("a", "clinician", False, t)
    d = book.deadline_s()
    assert d is not None
    short = d
    for _ in range(3):
        short = math.nextafter(short, 0.0)
    assert short < d and book.stale(short)  # three ulps short: lapsed on this tick
    assert not book.stale(d - 0.5e-3)  # one servo tick before: not yet


def test_the_lease_keeps_its_longest_gap_between_heartbeats() -> None:
    """``heartbeat_gap_max_s``: how near a lease came to lapsing, from its acquisition
    (a re-acquire by the same login counts as a heartbeat; a takeover starts anew)."""
    from app.lease import LeaseBook

    book = LeaseBook(0.5)
    book.acquire("a", "clinician", False, 10.0, "s1")
    for t, gap in ((10.1, 0.1), (10.4, 0.3), (10.5, 0.3), (10.55, 0.3)):
        book.heartbeat("a", t, "s1")
        d = book.as_dict(t)
        assert d is not None and abs(d["heartbeat_gap_max_s"] - gap) < 1e-12, (t, d)
    book.acquire("a", "clinician", False, 10.99, "s1")
    d = book.as_dict(11.0)
    assert d is not None and abs(d["heartbeat_gap_max_s"] - 0.44) < 1e-12, d
    assert d["acquired_s"] == 10.0 and "login" not in d
    book.acquire("b", "clinician", True, 11.2, "s2")
    d = book.as_dict(11.2)
    assert d is not None and d["holder"] == "b" and d["heartbeat_gap_max_s"] == 0.0, d


def test_takeover_stops_a_moving_machine_without_latching(sup: Supervisor) -> None:
    sup.handle("acquire", {"user": "a", "role": "clinician"})
    sup.handle("target", {"user": "a", "direction": [1.0, 0.0, 0.0]})
    sup.advance(100)
    assert sup.state()["mode"] == "moving"
    res = sup.handle("acquire", {"user": "b", "role": "clinician", "takeover": True})
    assert res["took_over_from"] == "a"
    s = sup.state()
    assert s["mode"] == "stopping" and not s["stop_latched"]


def test_a_stop_while_latched_keeps_the_stop_under_way_and_its_record(sup: Supervisor) -> None:
    """Review: the pages send each STOP both ways (POST and the telemetry socket), so a
    press usually arrives twice; a STOP while one (or a fault) is latched restarted the
    record, so the stopping time was measured from the copy (about 0 when it came after
    standstill) and a fault's category 1 stop went on record as a category 2 STOP.  Now
    the record stands; the answer says the time left of the stop under way."""
    sup.handle("acquire", {"user": "a", "role": "clinician"})
    sup.handle("target", {"user": "a", "direction": [1.0, 0.0, 0.0]})
    sup.advance(100)
    assert sup.state()["mode"] == "moving"
    first = sup.handle("stop", {"user": "b"})
    record = dict(sup.last_stop or {})
    sup.advance(10)
    second = sup.handle("stop", {"user": "c"})
    assert sup.last_stop is not None and sup.last_stop["time_s"] == record["time_s"]
    assert sup.last_stop["reason"] == "STOP by b", sup.last_stop
    assert second["latched"] and 0.0 < second["planned_stopping_time_s"]
    # the time left (with the detection time), not a new stop's
    detect = sup.cfg.safety.stop_detection_s
    assert second["planned_stopping_time_s"] <= first["planned_stopping_time_s"] + detect
    assert "STOP by c" in sup.state()["alarms"]
    # a takeover to reset it, while it still decelerates: the record stands too
    sup.handle("acquire", {"user": "d", "role": "clinician", "takeover": True})
    assert sup.last_stop["reason"] == "STOP by b" and sup.last_stop["time_s"] == record["time_s"]
    for _ in range(200):
        sup.advance(20)
        if sup.last_stop["standstill_time_s"] is not None:
            break
    stopping = sup.last_stop["stopping_time_s"]
    assert stopping is not None and stopping > 0.05, sup.last_stop
    late = sup.handle("stop", {"user": "b"})  # after standstill: nothing restarts
    assert late["planned_stopping_time_s"] == 0.0
    assert sup.last_stop["stopping_time_s"] == stopping


def test_a_stop_during_a_faults_stop_keeps_it_category_1(sup: Supervisor) -> None:
    sup.handle("acquire", {"user": "a", "role": "service"})
    sup.handle("jog", {"user": "a", "manipulator": "left", "joint": "phi", "velocity": 0.05})
    sup.advance(40)
    sup.twin_failed(RuntimeError("drive 3 stopped answering"))
    assert sup.last_stop is not None and sup.last_stop["category"] == 1
    sup.handle("stop", {"user": "b"})
    ls = sup.last_stop
    assert ls["category"] == 1 and "twin failed" in ls["reason"], ls
    assert sup.state()["mode"] == "fault"


def test_a_fault_during_a_latched_stop_says_itself(sup: Supervisor) -> None:
    """A latch keeps its reason when a STOP comes, but a fault during a STOP's stop is
    the latch's reason from then on (the 423s, the banner and the saved pose say it)."""
    sup.handle("acquire", {"user": "a", "role": "clinician"})
    sup.handle("target", {"user": "a", "direction": [1.0, 0.0, 0.0]})
    sup.advance(100)
    sup.handle("stop", {"user": "b"})
    assert sup.latch_reason == "STOP by b"
    sup._fault("following error of left phi over its bound")
    assert sup.latch_reason == "fault: following error of left phi over its bound"
    assert sup.last_stop is not None and sup.last_stop["category"] == 1


# ---- needs the real twin (twin.live.LiveTwin) ------------------------------------------
def _worst_stop_s(cfg) -> float:
    """max over the joints of v_max / a_max, plus the detection time.

    configs/suite.toml: zeta 0.1 / 0.5 = 0.200 s, theta 5.5 / 20 = 0.275 s,
    phi 3.6 / 12 = 0.300 s; detection 0.002 s: 0.302 s."""
    lim = [cfg.manipulator.joints[j].limits for j in ("zeta", "theta", "phi")]
    return max(x.velocity_max / x.acceleration_max for x in lim) + cfg.safety.stop_detection_s


#: s: how long after the stop's reference the joints are still (the twin's stop test)
SETTLE_S = 0.015


def _stop_bound_at(cfg, ref_v) -> float:
    """max over the six joints of |v| / a_max at the reference speeds ``ref_v`` (6,),
    plus the detection time: the stopping time a stop at that speed may take."""
    a = [cfg.manipulator.joints[j].limits.acceleration_max for j in ("zeta", "theta", "phi")]
    v = np.abs(np.asarray(ref_v, float)).reshape(2, 3)
    return float(np.max(v / np.array(a))) + cfg.safety.stop_detection_s


def _real(cfg):
    from twin.live import LiveTwin

    return LiveTwin(cfg)


def test_real_twin_stop_at_speed_within_the_stopping_time(suite_cfg) -> None:
    twin = _real(suite_cfg)
    sup = Supervisor(twin, suite_cfg)
    assert math.isclose(_worst_stop_s(suite_cfg), 0.302)
    sup.handle("acquire", {"user": "a", "role": "service"})
    goal = [[0.1, 2.5, 0.9], [0.1, -2.5, -0.9]]
    twin.move_joints(goal)
    for _ in range(40):  # 0.4 s into the move: near its peak speed
        sup.handle("heartbeat", {"user": "a"})
        sup.advance(20)
    speeds = [abs(v["velocity"]) for m in sup.state()["joints"].values() for v in m.values()]
    assert max(speeds) > 1.0
    bound_now = _stop_bound_at(suite_cfg, twin.ref_v)
    res = sup.handle("stop", {"user": "a"})
    assert res["planned_stopping_time_s"] <= _worst_stop_s(suite_cfg)
    for _ in range(100):
        sup.handle("heartbeat", {"user": "a"})
        sup.advance(10)
    ls = sup.state()["last_stop"]
    assert ls["standstill_time_s"] is not None
    assert ls["stopping_time_s"] <= _worst_stop_s(suite_cfg), ls
    # and within the bound at the speed it had (a stop several times slower than its
    # joints' v / a_max would pass the full-speed bound): the reference stops within it,
    # the joints stand still SETTLE_S later at most (measured 12 ms: the load's settling
    # below 1 % of v_max, seen at the end of the test's 5 ms chunks)
    assert ls["planned_stopping_time_s"] <= bound_now + 1e-9, (ls, bound_now)
    assert ls["stopping_time_s"] <= bound_now + SETTLE_S, (ls, bound_now)


def test_real_twin_heartbeat_loss_to_standstill(suite_cfg) -> None:
    twin = _real(suite_cfg)
    sup = Supervisor(twin, suite_cfg)
    sup.handle("acquire", {"user": "a", "role": "service"})
    t_hb = sup.now
    twin.move_joints([[0.1, 2.5, 0.9], [0.1, -2.5, -0.9]])
    v_before = twin.ref_v.copy()
    while sup.state()["lease"] is not None:
        v_before = twin.ref_v.copy()  # the speed in the chunk that ends at the deadline
        n = sup.ticks_until_deadline()
        sup.advance(min(20, n))
    ls = sup.state()["last_stop"]
    assert ls is not None and "lease of a lost" in ls["reason"]
    assert abs(ls["time_s"] - (t_hb + suite_cfg.safety.heartbeat_timeout_s)) < 1e-9
    assert float(np.max(np.abs(v_before))) > 1.0  # lost in the move, not at rest
    bound_now = _stop_bound_at(suite_cfg, np.maximum(np.abs(v_before), np.abs(twin.ref_v)))
    for _ in range(100):
        sup.advance(10)
    ls = sup.state()["last_stop"]
    assert ls["stopping_time_s"] <= _worst_stop_s(suite_cfg), ls
    assert ls["planned_stopping_time_s"] <= bound_now + 1e-9, (ls, bound_now)
    assert ls["stopping_time_s"] <= bound_now + SETTLE_S, (ls, bound_now)
    assert sup.state()["stop_latched"]


# ---- field plans off the loop (PlanJob), on the real twin --------------------------------
def _planning(cfg):
    from twin.live import Unreachable

    twin = _real(cfg)
    twin.advance(twin.planner_ticks)
    twin.hold()
    sup = Supervisor(twin, cfg, unreachable=(Unreachable,))
    sup.handle("acquire", {"user": "a", "role": "clinician"})
    return twin, sup


def _run(sup: Supervisor, seconds: float) -> None:
    """Advance ``seconds`` in 20 ms chunks, the lease holder's heartbeats between."""
    for _ in range(round(seconds / 0.02)):
        sup.handle("heartbeat", {"user": "a"})
        sup.advance(40)


def _to(sup: Supervisor, t: float) -> None:
    """Advance to simulated time ``t`` (a tick), heartbeats every 20 ms."""
    n = round((t - sup.now) / sup.twin.period_s)
    while n > 0:
        sup.handle("heartbeat", {"user": "a"})
        sup.advance(min(n, 40))
        n -= min(n, 40)


def _moving(sup: Supervisor) -> None:
    sup.handle("target", {"user": "a", "direction": [1.0, 0.0, 0.0]})
    _run(sup, 0.3)
    assert sup.state()["mode"] == "moving"


def test_real_twin_a_target_planned_ahead_starts_at_its_tick(suite_cfg) -> None:
    twin, sup = _planning(suite_cfg)
    _moving(sup)
    job = sup.plan_job("target", {"user": "a", "direction": [0.0, 0.0, 1.0], "seq": 7})
    assert job is not None and job.join_s > sup.now  # ahead of a moving reference
    assert sup.state()["loop"]["plans_queued"]["target"] == 1
    plan = job.compute()
    _to(sup, job.join_s)
    assert sup.now == pytest.approx(job.join_s, abs=1e-12)
    res = sup.finish_plan_job(job, lambda: plan)
    assert res["stop_first_s"] > 0 and twin.mode == "moving"
    assert twin.target["direction"] == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)
    assert sup._last_seq == 7 and sup.state()["loop"]["plans_queued"]["target"] == 0


def test_real_twin_a_late_plan_is_planned_again_then_refused(suite_cfg) -> None:
    twin, sup = _planning(suite_cfg)
    _moving(sup)
    sup.plan_wall_s = 0.02  # short leads: the three tries all join the first move
    job = sup.plan_job("target", {"user": "a", "direction": [0.0, 0.0, 1.0]})
    leads = []
    for attempt in (1, 2, 3):
        assert job.attempt == attempt
        leads.append(job.join_s - sup.now)
        plan = job.compute()
        job.wall_s = 0.0  # the leads from plan_wall_s only, however long this machine took
        _to(sup, job.join_s + sup.twin.period_s)  # one tick late
        if attempt < 3:
            with pytest.raises(Replan) as again:
                sup.finish_plan_job(job, lambda: plan)  # noqa: B023
            job = again.value.job
        else:
            with pytest.raises(Refused) as e:
                sup.finish_plan_job(job, lambda: plan)  # noqa: B023
            assert e.value.status == 503 and "nothing was started" in e.value.message
    assert leads[0] < leads[1] < leads[2]  # each try joins further ahead
    assert twin.target["direction"] == pytest.approx([1.0, 0.0, 0.0], abs=1e-9)  # unchanged
    loop = sup.state()["loop"]
    assert loop["plans_replanned"] == 2 and loop["plans_queued"]["target"] == 0


@pytest.mark.parametrize("meanwhile", ["stop and reset", "jog", "newer target", "new lease"])
def test_real_twin_what_comes_while_a_target_is_planned_supersedes_it(suite_cfg, meanwhile) -> None:
    """A target planned off the loop starts only if nothing changed what the machine was
    told meanwhile (review: a STOP and a reset within the plan's time let it start)."""
    twin, sup = _planning(suite_cfg)
    job = sup.plan_job("target", {"user": "a", "direction": [0.0, 0.0, 1.0]})
    newer = None
    if meanwhile == "stop and reset":
        sup.handle("stop", {"user": "a"})
        for _ in range(100):
            _run(sup, 0.02)
            if sup.handle("reset", {"user": "a"})["reset"]:
                break
        assert not sup.latched
    elif meanwhile == "jog":
        sup.handle("jog", {"user": "a", "manipulator": "left", "joint": "theta", "velocity": 0.05})
    elif meanwhile == "newer target":
        newer = sup.plan_job("target", {"user": "a", "direction": [0.0, 1.0, 1.0]})
    else:
        sup.handle("release", {"user": "a"})
        sup.handle("acquire", {"user": "a", "role": "clinician"})
    plan = job.compute()
    with pytest.raises(Refused) as e:
        sup.finish_plan_job(job, lambda: plan)
    assert e.value.status == 409 and e.value.code == "conflict", e.value.message
    assert twin.target is None or twin.target["direction"] != [0.0, 0.0, 1.0]
    if newer is not None:  # the newest one wins
        later = newer.compute()
        sup.finish_plan_job(newer, lambda: later)
        assert twin.mode == "moving"


def test_real_twin_a_superseded_target_is_not_planned_and_an_old_one_not_started(
    suite_cfg,
) -> None:
    """Safety review: every target of a burst was planned in turn on the one planning
    thread, and the newest committed whenever its turn came, also after the web process
    had stopped waiting (30 s) and told the sender the outcome was unknown.  A target
    superseded before its turn is not planned; one committed over TARGET_MAX_AGE_S after
    it was accepted is refused and starts nothing."""
    twin, sup = _planning(suite_cfg)
    older = sup.plan_job("target", {"user": "a", "direction": [0.0, 0.0, 1.0]})
    newer = sup.plan_job("target", {"user": "a", "direction": [1.0, 0.0, 0.0]})
    assert older.compute(lambda: sup.motion_epoch) is None and older.wall_s == 0.0
    with pytest.raises(Refused) as e:
        sup.finish_plan_job(older, lambda: None)
    assert e.value.status == 409 and "superseded" in e.value.message
    plan = newer.compute(lambda: sup.motion_epoch)
    assert plan is not None
    newer.accepted_s -= sup.TARGET_MAX_AGE_S + 1.0  # as if the thread had been held up
    _to(sup, newer.join_s)
    with pytest.raises(Refused) as e:
        sup.finish_plan_job(newer, lambda: plan)
    assert e.value.status == 503 and "nothing was started" in e.value.message, e.value.message
    assert twin.target is None or twin.target["direction"] != pytest.approx([1.0, 0.0, 0.0])
    assert sup.state()["loop"]["plans_queued"]["target"] == 0


@pytest.mark.parametrize("late", ["target", "jog"])
def test_real_twin_an_older_command_during_a_plan_is_stale(suite_cfg, late) -> None:
    """Safety review: a target takes its number when it goes to be planned.  Before, the
    number moved only when the move started, so an older target (or jog) arriving during
    the plan passed the check, superseded the newer one and moved the machine to the
    older direction."""
    twin, sup = _planning(suite_cfg)
    sup.handle("target", {"user": "a", "direction": [1.0, 0.0, 0.0], "seq": 4})
    _run(sup, 1.0)
    job = sup.plan_job("target", {"user": "a", "direction": [0.0, 0.0, 1.0], "seq": 6})
    with pytest.raises(Refused) as e:
        if late == "target":
            sup.plan_job("target", {"user": "a", "direction": [0.0, 1.0, 1.0], "seq": 5})
        else:
            args = {"manipulator": "left", "joint": "theta", "velocity": 0.05, "seq": 5}
            sup.handle("jog", {"user": "a", **args})
    assert e.value.status == 409 and e.value.code == "stale_command", e.value.message
    plan = job.compute()
    _to(sup, job.join_s)
    sup.finish_plan_job(job, lambda: plan)  # the newer one still starts
    assert twin.target["direction"] == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)
    assert sup._last_seq == 6


def test_real_twin_a_fault_resets_only_once_its_category_1_stop_has_braked(suite_cfg) -> None:
    """Safety review: a fault's stop runs to rest, then brakes.  A jammed joint reads
    still meanwhile; a reset then cancelled the stop and kept torque on, and the
    standstill was stamped at the fault's instant."""
    twin, sup = _planning(suite_cfg)
    _moving(sup)
    twin.fault("following error of left.zeta (a jam, for the test)")
    sup.advance(1)
    assert sup.latched and twin.fault_stopping
    assert sup.last_stop is not None and sup.last_stop["standstill_time_s"] is None
    still = {m: {j: {"velocity": 0.0} for j in ("zeta", "theta", "phi")} for m in ("left", "right")}
    sup._snap = {**sup._snap, "joints": still}  # the jam: every joint reads at rest
    with pytest.raises(Refused) as e:
        sup.handle("reset", {"user": "a"})
    assert e.value.code == "stopping" and twin.mode == "fault" and twin.fault_stopping
    for _ in range(200):  # the stop runs out, the brakes come on
        _run(sup, 0.02)
        if not twin.fault_stopping:
            break
    assert not twin.fault_stopping and sup.last_stop["standstill_time_s"] is not None
    assert sup.last_stop["standstill_time_s"] > sup.last_stop["time_s"]


def test_real_twin_a_second_fault_during_a_fault_stop_is_said_and_audited(suite_cfg) -> None:
    """Safety review: a second fault during a fault's controlled stop brakes at once
    (twin.live); the supervisor says it in words and audits it once, the first cause
    standing as the latch's."""
    from servo import kernel as K

    twin, sup = _planning(suite_cfg)
    events: list[tuple[str, str]] = []
    sup.on_event = lambda a, p, r, t: events.append((a, r))
    _moving(sup)
    twin.fault("following error of left.zeta (a jam, for the test)")
    sup.advance(1)
    assert sup.latched and twin.fault_stopping
    twin.sim.set_fault(0, 2, K.FAULT_ENC_FREEZE, 0.0)
    for _ in range(10):
        _run(sup, 0.02)
    assert not twin.fault_stopping  # braked before the stop's end
    said = [r for a, r in events if a == "fault" and "during the fault stop" in r]
    assert len(said) == 1 and "encoder of left phi" in said[0], events
    s = sup.state()
    assert any("during the fault stop" in a for a in s["alarms"])
    assert sup.latch_reason == "fault: following error of left.zeta (a jam, for the test)"
    twin.sim.set_fault(0, 2, K.FAULT_NONE, 0.0)
    for _ in range(100):  # at rest, then reset: the next episode's words are audited again
        _run(sup, 0.02)
        try:
            sup.handle("reset", {"user": "a"})
            break
        except Refused:
            continue
    assert not sup.latched and twin.escalation is None and sup._escalation_audited is None


def test_previews_queue_at_most_two_and_targets_plan_further_ahead_behind_them(sup) -> None:
    sup.handle("acquire", {"user": "a", "role": "clinician"})
    alone = sup.plan_lead_s()
    jobs = [sup.plan_job("plan", {"direction": [1.0, 0.0, 0.0]}) for _ in range(2)]
    with pytest.raises(Refused) as e:
        sup.plan_job("plan", {"direction": [1.0, 0.0, 0.0]})
    assert e.value.status == 429 and e.value.code == "busy"
    assert sup.plan_lead_s() > 2 * alone  # behind two queued plans
    for j in jobs:
        sup.finish_plan_job(j, j.compute)
    assert sup.plans_queued == {"target": 0, "plan": 0}
    assert sup.plan_job("plan", {"direction": [1.0, 0.0, 0.0]}) is not None


def test_a_release_that_stops_a_motion_is_on_record_from_the_loop(suite_cfg) -> None:
    """Worker review 2026-12-21: a logout releases the lease, which stops a moving
    machine; the web process audits that release only if its row can be written, and the
    loop wrote nothing.  The loop's own record now has the stop."""
    sup, events = _heard(suite_cfg)
    sup.handle("acquire", {"user": "a", "role": "service"})
    sup.handle("release", {"user": "a"})  # at rest: nothing to record
    assert events == []
    sup.handle("acquire", {"user": "a", "role": "service"})
    sup.handle("jog", {"user": "a", "manipulator": "left", "joint": "phi", "velocity": 0.05})
    sup.advance(40)
    assert sup.state()["mode"] == "moving"
    sup.handle("release", {"user": "a"})
    assert events == [("stop", "a released control; controlled stop")]
    assert sup.state()["mode"] == "stopping"


class _Sessions:
    """A recorder that keeps who each recording was started for."""

    def __init__(self) -> None:
        self.started: list[str] = []
        self.active = False
        self.current_id: str | None = None

    def start(self, user: str, t: float) -> None:
        self.started.append(user)
        self.active, self.current_id = True, f"rec-{len(self.started)}"

    def append(self, chunk) -> None:  # type: ignore[no-untyped-def]
        pass

    def stop(self) -> None:
        self.active, self.current_id = False, None


def test_a_session_taken_up_during_the_last_ones_stop_is_recorded_as_its_own(suite_cfg) -> None:
    """Worker review 2026-12-21: a lease taken while the previous holder's release still
    brought the machine to rest went on in that holder's recording, under their name."""
    rec = _Sessions()
    sup = Supervisor(FakeTwin(suite_cfg), suite_cfg, recorder=rec)
    sup.handle("acquire", {"user": "a", "role": "service"})
    sup.handle("jog", {"user": "a", "manipulator": "left", "joint": "phi", "velocity": 0.05})
    sup.advance(40)
    sup.handle("release", {"user": "a"})
    assert sup.state()["mode"] == "stopping" and rec.active  # a's stop, still recorded
    sup.handle("acquire", {"user": "b", "role": "service"})
    assert rec.started == ["a", "b"] and rec.current_id == "rec-2"
