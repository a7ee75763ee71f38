"""The app-level fault catalogue of issue 8, one fault at a time, against a real server
(``mns serve`` under uvicorn) driving the real twin (twin.live.LiveTwin).

For each fault: detected within its stated time, the safe state reached, an alarm in
words in ``/state``, an audit entry, and the deviation of the recorded joints from the
planned stop at most 0.05 rad / 5 mm (faultkit.stop_deviation: the planned stop is
recomputed from the recording, not taken from the twin).  The figures go to
docs/reliability.md; ``MNS_FAULT_REPORT=FILE`` appends each test's figures to FILE as
JSON lines (``make faults`` does).

Fault injection (stalls, audit write failure) needs ``MNS_FAULT_INJECTION=1`` in the
server's environment; these servers have it, no other server in the suite does.
The stall tests run at the product's lag fault, 100 ms (configs/suite.toml); the others
at the suite's loaded-machine override (5 s, conftest.py), since a scheduling hiccup of
this shared 2-core machine is not the fault under test there.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import time
import uuid

import httpx
import numpy as np
import pytest
from conftest import REAL, Server, make_settings, seed_users
from faultkit import Client, DelayProxy, Heartbeats, recording, stop_deviation, top_speed
from faultkit import worker_pid as find_worker

from twin.bench import RETARGET_DIRECTIONS

DEV_RAD, DEV_M = 0.05, 0.005  # issue 8: deviation from the planned stop
HEARTBEAT_TIMEOUT_S = 0.5  # configs/suite.toml [safety]
PERIOD_S = 0.0005  # configs/suite.toml [servo]
DETECTION_S = 0.002  # configs/suite.toml [safety] stop_detection_s
STATE_PERIOD_S = 1 / 50  # Settings.state_rate_hz
MAX_CHUNK_S = 0.02  # app.worker: the longest chunk of ticks between checks
MOVES = RETARGET_DIRECTIONS  # one list: `mns bench --only retarget` sweeps these


def report(fault: str, **figures) -> None:
    line = {"fault": fault, **figures}
    print("FAULT", json.dumps(line))
    out = os.environ.get("MNS_FAULT_REPORT")
    if out:
        with open(out, "a") as f:
            f.write(json.dumps(line) + "\n")


def _server(tmp_path_factory, name: str, lag_fault_s: str, hang_timeout_s: float = 20.0):
    d = tmp_path_factory.mktemp(name) / "data"
    seed_users(make_settings(d))
    env = {"MNS_FAULT_INJECTION": "1", "MNS_LAG_FAULT_S": lag_fault_s, "MNS_SCENE": "0",
           "MNS_WORKER_HANG_TIMEOUT_S": str(hang_timeout_s)}  # fmt: skip
    return Server(d, REAL, extra_env=env).start(timeout_s=240)


HANG_TIMEOUT_S = 1.5  # MNS_WORKER_HANG_TIMEOUT_S of this module's server (default 2 s)


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    s = _server(tmp_path_factory, "faults", "5.0", hang_timeout_s=HANG_TIMEOUT_S)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def stall_srv(tmp_path_factory):
    s = _server(tmp_path_factory, "stalls", "0.1")
    yield s
    s.stop()


@pytest.fixture
def a_max(suite_cfg) -> dict[str, float]:
    return {j: suite_cfg.manipulator.joints[j].limits.acceleration_max for j in JOINTS}


JOINTS = ("zeta", "theta", "phi")
_move = iter(range(10**6))


@pytest.fixture
def c(srv):
    cl = Client(srv)
    yield _ready(cl)
    cl.close()


@pytest.fixture
def cs(stall_srv):
    cl = Client(stall_srv)
    yield _ready(cl)
    cl.close()


def _ready(cl: Client) -> Client:
    """The clinician in control, nothing latched, at standstill."""
    cl.wait(lambda s: s["mode"] not in ("moving", "stopping"), 30)
    if cl.state()["lease"] is not None:  # whoever holds it: admin takes it and lets go
        assert cl.post("adm", "/control/acquire", {"takeover": True}).status_code == 200
        assert cl.post("adm", "/control/release").status_code == 200
    assert cl.post("cli", "/control/acquire", {}).status_code == 200
    hb = Heartbeats(cl, "cli").start()  # the reset's audited writes can outlast a lease
    try:
        t_end = time.monotonic() + 30
        while True:  # a fault's braking (mode "fault") may not be at standstill yet
            r = cl.post("cli", "/reset")
            if r.status_code != 423 or r.json()["detail"]["code"] != "stopping":
                break
            assert time.monotonic() < t_end, r.text
            time.sleep(0.05)
        assert r.status_code == 200, r.text
        assert cl.state()["mode"] in ("ready", "stopped"), cl.state()["alarms"]
    finally:
        hb.stop()  # the test starts its own at once
    return cl


class Faulted(AssertionError):
    """The loop faulted (or a STOP latched) while a move was being started."""


def _why_refused(cl: Client, hb: Heartbeats | None, r: httpx.Response) -> str:
    """A refused move's answer with what explains a lost lease: the heartbeat thread's
    last sends (wall s before now, status, answer time), the supervisor's lease rows and
    the loop's lag."""
    now = time.monotonic()
    sent = [(round(t - now, 3), code, round(rtt, 3)) for t, code, rtt in (hb.sent if hb else [])]
    rows = [
        (row["sim_time_s"], row["action"], row["result"])
        for row in cl.audit(limit=30)
        if row["action"] in ("lease_lost", "/control/acquire", "/control/release", "fault")
    ]
    loop = {k: cl.state()["loop"].get(k) for k in ("lag_s", "max_lag_s", "lag_histogram")}
    return f"{r.text}; heartbeats {sent[-12:]}; audit {rows[:8]}; loop {loop}"


def _start_move(
    cl: Client, hb: Heartbeats | None, speed: float = 1.0, min_eta_s: float = 0.0
) -> dict:
    """A field move, waited for until a rotary joint runs faster than ``speed`` rad/s
    with at least ``min_eta_s`` of it left (the next of MOVES if one is already reached,
    or too short to get that fast with that much left).
    Raises :class:`Faulted` if the loop faults meanwhile (a lag of the machine's own
    on the stall server: the tests there try again)."""
    for _ in range(2 * len(MOVES)):
        d = MOVES[next(_move) % len(MOVES)]
        r = cl.post("cli", "/field/target", {"direction": d})
        if r.status_code == 422:  # unreachable from here, or already there
            continue
        if r.status_code == 423:
            raise Faulted(f"latched before the move: {r.text}; {cl.state()['alarms']}")
        assert r.status_code == 200, _why_refused(cl, hb, r)
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end:
            s = cl.state()
            if s["mode"] == "fault":
                raise Faulted(f"fault while starting a move: {s['alarms']}")
            if s["mode"] == "moving" and top_speed(s) > speed and (s["eta_s"] or 0.0) >= min_eta_s:
                return s
            if s["mode"] not in ("moving", "stopping") and s.get("eta_s") in (None, 0.0):
                break  # over without getting that fast
            time.sleep(0.005)
    raise AssertionError(f"no move reached {speed} rad/s")


def _after_stop(cl: Client, since_s: float) -> dict:
    """The state once a stop that began after ``since_s`` (simulated) is at standstill."""

    def done(s: dict) -> bool:
        ls = s["last_stop"] or {}
        return ls.get("time_s", -1.0) > since_s and ls.get("standstill_time_s") is not None

    s = cl.wait(done, 20)
    time.sleep(0.8)  # the recorder writes every 0.25 s of simulated time
    return s


def _stop_figures(stop_rtt: float, ls: dict, dev) -> dict:  # type: ignore[no-untyped-def]
    """A STOP's figures for the report: its answer time, the planned and the measured
    stop, the deviation from the planned one."""
    return {
        "stop_answer_s": round(stop_rtt, 3),
        "speed_at_stop_rad_s": round(dev.speed_at_stop, 3),
        "planned_stop_s": round(ls["planned_stopping_time_s"], 4),
        "stopping_time_s": round(ls["stopping_time_s"], 4),
        "deviation_rad": dev.rad,
        "deviation_m": dev.m,
    }


def _deviation(cl: Client, s: dict, a_max, rec_id: str | None = None):
    rec = recording(cl, rec_id or s["recording"])
    return stop_deviation(rec, s["last_stop"]["time_s"], a_max)


# ---- loop stalls -----------------------------------------------------------------------
def test_short_stalls_are_absorbed_and_logged(cs: Client) -> None:
    """5 ms: in the lag histogram, no fault; 50 ms: a lag warning counted, no fault.

    The machine's own scheduling noise (load ~4-8 on 2 cores) can exceed the 100 ms lag
    fault by itself; such an episode (a fault the stall cannot have caused: its lag is
    the stall plus that noise) is retried, at most twice, and reported."""
    hb = Heartbeats(cs, "cli").start()
    try:
        for seconds in (0.005, 0.05):
            for attempt in range(3):
                _ready(cs)
                try:
                    _start_move(cs, hb, 0.5)
                except Faulted:
                    if attempt < 2:
                        continue
                    raise
                before = cs.state()["loop"]
                res = cs.inject(fault="stall", seconds=seconds)
                time.sleep(0.3)
                s = cs.state()
                if s["mode"] == "fault" and attempt < 2:
                    continue
                break
            loop = s["loop"]
            assert s["mode"] != "fault", s["alarms"]
            stall = loop["injected_stall"]
            assert stall["seconds"] == seconds and stall["time_s"] == res["time_s"], stall
            assert stall["behind_s"] >= seconds  # measured as lag by the loop itself
            if stall["behind_s"] - MAX_CHUNK_S > loop["lag_warn_s"]:
                # the lag after the catch-up chunk is over 20 ms: a warning is counted
                assert loop["lag_warnings"] > before["lag_warnings"], (loop, before)
                assert any("loop lag over 20 ms counted" in a for a in s["alarms"])
            row = cs.audit(action="/control/fault-injection")[0]
            assert row["status"] == 200 and f"{seconds:.3f} s" in row["result"]
            report(
                f"loop stall {seconds * 1e3:.0f} ms",
                injected_at_s=res["time_s"],
                behind_after_stall_ms=round(stall["behind_s"] * 1e3, 1),
                lag_warnings_added=loop["lag_warnings"] - before["lag_warnings"],
                mode_after=s["mode"],
                attempts=attempt + 1,
            )
            cs.wait(lambda s: s["mode"] not in ("moving", "stopping"), 30)
    finally:
        hb.stop()


def test_200ms_stall_is_a_fault_stop(cs: Client, a_max) -> None:
    """A 200 ms stall: a fault stop at the stalled instant.  A lag fault of the
    machine's own before the stall (see the test above) is retried, at most twice."""
    hb = Heartbeats(cs, "cli").start()
    try:
        for attempt in range(3):
            if attempt:
                _ready(cs)
            try:
                m = _start_move(cs, hb, 1.0)
            except Faulted:
                if attempt < 2:
                    continue
                raise
            t_wall = time.monotonic()
            res = cs.inject(fault="stall", seconds=0.2)
            s = cs.wait(lambda s: s["mode"] == "fault", 10, 0.005)
            wall_detect = time.monotonic() - t_wall
            s = _after_stop(cs, m["time_s"])
            ls = s["last_stop"]
            if ls["time_s"] < res["time_s"] - 1e-9 and attempt < 2:
                continue  # a fault before the stall: not the stall's
            break
        assert "loop lag" in ls["reason"] and ls["category"] == 1, ls
        assert any("fault: loop lag" in a and "exceeds 0.100 s" in a for a in s["alarms"])
        # judged before the late chunk runs: the stop starts at the stalled instant
        sim_delay = ls["time_s"] - res["time_s"]
        assert 0.0 <= sim_delay <= 0.02 + 1e-9, (ls, res)
        assert ls["stopping_time_s"] <= ls["planned_stopping_time_s"] + 0.02, ls
        dev = _deviation(cs, s, a_max)
        assert dev.rad <= DEV_RAD and dev.m <= DEV_M, dev
        row = next(r for r in cs.audit(who="supervisor") if r["action"] == "fault")
        assert "loop lag" in row["result"]
        report(
            "loop stall 200 ms",
            attempts=attempt + 1,
            detected_sim_s_after_stall=round(sim_delay, 4),
            detected_wall_s_in_loop=round(cs.state()["loop"]["injected_stall"]["behind_s"], 4),
            seen_by_client_wall_s=round(wall_detect, 3),
            speed_at_stop_rad_s=round(dev.speed_at_stop, 3),
            planned_stop_s=round(ls["planned_stopping_time_s"], 4),
            stopping_time_s=round(ls["stopping_time_s"], 4),
            deviation_rad=dev.rad,
            deviation_m=dev.m,
        )
    finally:
        hb.stop()


# ---- drive faults (the twin-level catalogue, through the console) -------------------------
#: per drive fault: what the alarm names, and the detection bound in simulated time
#: (tests/twin/test_faults.py).  A saturated amplifier has none: it is found when its
#: joint falls behind at the torque limit (following error past a quarter of its bound,
#: twin/live.py), which takes as long as the move's demand makes it (140 ms in one
#: move, 586 ms in another): its criterion is asserted instead
DRIVE = {
    "encoder_freeze": ("left phi", 0.0005),
    "encoder_jump": ("left theta", 0.0005),
    "encoder_nan": ("right phi", 0.0005),
    "amplifier_saturation": ("left phi", None),
    "amplifier_fault": ("right theta", 0.0005),
}


@pytest.mark.parametrize("name", sorted(DRIVE))
def test_a_drive_fault_is_detected_braked_said_and_audited(c: Client, name: str, suite_cfg) -> None:
    """Issue 8's catalogue through the console, for the drives' faults: injected in a
    move, detected within its bound (simulated time), the brakes on at standstill, an
    alarm in words naming the joint, a supervisor's audit row, and the joints' motion
    after the detection at most 0.05 rad / 5 mm (from the session's recording)."""
    joint, bound_s = DRIVE[name]
    hb = Heartbeats(c, "cli").start()
    try:
        _start_move(c, hb, 0.5)
        res = c.inject(fault="drive", drive=name)
        s = c.wait(lambda s: s["mode"] == "fault", 10, 0.005)
        # a non-finite encoder's joint reports no velocity (null): the others stand still
        s = c.wait(
            lambda s: max(
                abs(v["velocity"]) for m in s["joints"].values() for v in m.values()
                if v["velocity"] is not None
            ) < 1e-3,
            10,
            0.02,
        )  # fmt: skip
        time.sleep(0.8)  # the recorder writes every 0.25 s of simulated time
        s = c.state()
    finally:
        hb.stop()
        c.inject(fault="drive", drive="clear")  # the drives repaired for the next case
    ls = s["last_stop"]
    detected_after = ls["time_s"] - res["time_s"]
    assert detected_after >= 0.0, (ls, res)
    if bound_s is not None:
        assert detected_after <= bound_s + MAX_CHUNK_S + 1e-9, (ls, res)
    else:  # at the torque limit and behind by a quarter of the bound (one check a block)
        err_deg = float(re.search(r"following error ([0-9.]+) deg", ls["reason"]).group(1))
        fe_deg = math.degrees(suite_cfg.safety.following_error_max[2])
        assert 0.25 * fe_deg <= err_deg <= 0.5 * fe_deg, ls
    assert ls["category"] == 1 and s["stop_latched"], ls
    words = " | ".join(s["alarms"])
    assert "fault:" in words and joint in words, words
    row = next(r for r in c.audit(who="supervisor") if r["action"] == "fault")
    assert joint in row["result"], row
    rec = recording(c, s["recording"])
    t = rec["t_s"]
    k0 = int(np.searchsorted(t, ls["time_s"]))
    moved = {
        j: max(float(np.ptp(rec[f"{m}.{j}.position_load"][k0:])) for m in ("left", "right"))
        for j in JOINTS
    }
    assert max(moved["theta"], moved["phi"]) <= DEV_RAD and moved["zeta"] <= DEV_M, moved
    report(
        f"drive {name}",
        detected_sim_s=round(detected_after, 4),
        motion_after_detection_rad=round(max(moved["theta"], moved["phi"]), 5),
        motion_after_detection_m=round(moved["zeta"], 6),
        alarm=s["alarms"][-1],
    )


# ---- heartbeat loss ----------------------------------------------------------------------
def test_heartbeat_loss_stops_the_move(c: Client, a_max) -> None:
    hb = Heartbeats(c, "cli").start()
    m = _start_move(c, hb, 1.0, min_eta_s=1.0)  # still moving when the lease goes
    hb.stop()
    last_hb = hb.last_ok["lease"]["last_heartbeat_s"]
    rec_id = c.state()["recording"]
    s = _after_stop(c, m["time_s"])
    ls = s["last_stop"]
    assert "lease of cli lost" in ls["reason"], ls
    detect = ls["time_s"] - last_hb
    assert abs(detect - HEARTBEAT_TIMEOUT_S) <= PERIOD_S + 1e-9, (ls, last_hb)
    assert ls["stopping_time_s"] <= ls["planned_stopping_time_s"] + 0.02, ls
    # at rest (below safety.standstill_velocity, mode "stopped") after the servo settles
    s = c.wait(lambda s: s["last_stop"]["at_rest_time_s"] is not None, 5)
    rest = s["last_stop"]["at_rest_time_s"]
    assert ls["stopping_time_s"] <= rest <= ls["planned_stopping_time_s"] + 0.5, s["last_stop"]
    assert s["mode"] == "stopped"
    assert s["lease"] is None and s["stop_latched"]
    assert any("no heartbeat for 0.50 s" in a for a in s["alarms"])
    row = next(r for r in c.audit(who="supervisor") if r["action"] == "lease_lost")
    assert row["params"]["holder"] == "cli"
    dev = _deviation(c, s, a_max, rec_id)
    assert dev.rad <= DEV_RAD and dev.m <= DEV_M, dev
    report(
        "heartbeat loss",
        detected_s_after_last_heartbeat=round(detect, 4),
        speed_at_stop_rad_s=round(dev.speed_at_stop, 3),
        planned_stop_s=round(ls["planned_stopping_time_s"], 4),
        stopping_time_s=round(ls["stopping_time_s"], 4),
        at_rest_time_s=round(rest, 4),
        deviation_rad=dev.rad,
        deviation_m=dev.m,
    )


@pytest.mark.parametrize("stall_s", [0.3])
def test_a_late_loop_does_not_cost_the_lease(c: Client, stall_s: float) -> None:
    """The loop ``stall_s`` late (a stall, as a descheduled process is; this server's lag
    fault is 5 s) while the holder's heartbeats come every 0.1 s of wall time: the lease
    holds, and its longest gap is what the heartbeats' own timing makes it.  Each is
    stamped with when the web process handed it to the loop, on the loop's schedule.
    One at a time, the next leaves a period after the answer, which the stall holds up:
    the gap is at most the stall, a period and an answer's time, so a stall over about
    0.39 s costs such a client the lease whatever the stamps (the product's lag fault,
    0.1 s, stops the machine long before).  The stamping itself is proven in
    tests/app/test_supervisor.py (test_a_late_loop_stamps_heartbeats_on_its_schedule)."""
    hb = Heartbeats(c, "cli").start()
    try:
        time.sleep(0.3)
        s0 = c.state()
        res = c.inject(fault="stall", seconds=stall_s)
        time.sleep(1.0)
        s = c.state()
    finally:
        hb.stop()
    sent = [(round(t - hb.sent[0][0], 3), code, round(rtt, 3)) for t, code, rtt in hb.sent]
    assert s["lease"] is not None, (s["alarms"], sent[-15:])
    assert s["lease"]["acquired_s"] == s0["lease"]["acquired_s"], (s["lease"], s0["lease"])
    rows = c.audit(who="supervisor")
    assert not [r for r in rows if r["action"] == "lease_lost" and r["sim_time_s"] >= res["time_s"]]
    stall = s["loop"]["injected_stall"]
    assert stall["seconds"] == stall_s and stall["behind_s"] >= stall_s, stall
    assert s["loop"]["lag_warnings"] > s0["loop"]["lag_warnings"], (s["loop"], s0["loop"])
    gap = s["lease"]["heartbeat_gap_max_s"]
    # the lease's longest gap is the client's own (between two sends), give or take the
    # web process's few ms on each; stamped with the stalled instant, the heartbeat that
    # waited out the stall made it longer by as much as it was sent into the stall
    client_gap = max(b[0] - a[0] for a, b in zip(hb.sent, hb.sent[1:], strict=False))
    assert client_gap > stall_s - hb.period_s  # the stall held a heartbeat up
    assert gap <= client_gap + 0.02, (s["lease"], sent)
    report(
        f"loop late {stall_s * 1e3:.0f} ms, heartbeats on",
        behind_after_stall_ms=round(stall["behind_s"] * 1e3, 1),
        heartbeat_gap_max_s=round(gap, 3),
        client_gap_max_s=round(client_gap, 3),
        lease="kept",
    )


# ---- network latency ---------------------------------------------------------------------
@pytest.mark.parametrize("latency_s", [0.15, 0.6])
def test_heartbeats_through_a_slow_network(c: Client, srv, a_max, latency_s: float) -> None:
    """The holder's heartbeats (one at a time, 0.15 s apart, as the console sends them)
    through a proxy that delays each request by ``latency_s``: at 150 ms the lease
    holds (heartbeats arrive every ~0.3 s < 0.5 s), at 600 ms it is lost and the move
    stops."""
    with DelayProxy(srv.port, latency_s, lifetime_s=60) as proxy:
        # the move is started with heartbeats sent directly (finding a move that gets
        # under way takes longer than a lease on a slow machine); once it is, they go
        # through the proxy only
        # this test's lease: a stop since it was taken is this test's (the previous
        # test's holder may have lost theirs, stopping its move, a moment before)
        since_s = c.state()["lease"]["acquired_s"]
        direct = Heartbeats(c, "cli").start()
        try:
            _start_move(c, direct, 0.2, min_eta_s=1.0)
        except BaseException:
            direct.stop()
            raise
        rec_id = c.state()["recording"]  # the session's, before its lease may lapse
        direct.stop()  # first, so no direct heartbeat comes after a proxied one leaves
        t0 = time.monotonic()
        hb = Heartbeats(c, "cli", period_s=0.15, base_url=proxy.url).start()
        try:
            if latency_s < HEARTBEAT_TIMEOUT_S / 2:
                time.sleep(2.5)
                s = c.state()
                assert s["lease"] is not None and s["lease"]["holder"] == "cli", s["alarms"]
                assert not s["stop_latched"], s["alarms"]
                rtts = [rtt for _, code, rtt in hb.sent if code == 200]
                gaps = [b[0] - a[0] for a, b in zip(hb.sent, hb.sent[1:], strict=False)]
                assert rtts and min(rtts) >= latency_s
                report(
                    f"network latency {latency_s * 1e3:.0f} ms",
                    heartbeats_ok=len(rtts),
                    rtt_median_s=round(sorted(rtts)[len(rtts) // 2], 3),
                    heartbeat_interval_max_s=round(max(gaps), 3),
                    lease_kept=True,
                    mode=s["mode"],
                )
                return
            s = _after_stop(c, since_s)
            ls = s["last_stop"]
            assert "lease of cli lost" in ls["reason"], ls
            assert s["lease"] is None and s["stop_latched"]
            dev = _deviation(c, s, a_max, rec_id)
            assert dev.rad <= DEV_RAD and dev.m <= DEV_M, dev
            report(
                f"network latency {latency_s * 1e3:.0f} ms",
                lease_lost_wall_s_after_start=round(time.monotonic() - t0, 2),
                speed_at_stop_rad_s=round(dev.speed_at_stop, 3),
                planned_stop_s=round(ls["planned_stopping_time_s"], 4),
                stopping_time_s=round(ls["stopping_time_s"], 4),
                deviation_rad=dev.rad,
                deviation_m=dev.m,
            )
        finally:
            hb.stop()


# ---- telemetry socket dropped --------------------------------------------------------------
def test_dropped_telemetry_socket_does_not_stop_the_move(c: Client, srv) -> None:
    from websockets.sync.client import connect

    ws_url = srv.url.replace("http", "ws") + "/api/v1/telemetry"
    hb = Heartbeats(c, "cli").start()
    try:
        ws = connect(ws_url, additional_headers=c.h("obs"), open_timeout=10)
        assert "mode" in json.loads(ws.recv(timeout=5))
        _start_move(c, hb, 0.5, min_eta_s=0.8)  # moving 0.3 s on
        t_drop = time.monotonic()
        ws.socket.close()  # torn down, no close frame: a cable pulled
        time.sleep(0.3)
        s = c.state()
        assert s["mode"] == "moving" and s["lease"]["holder"] == "cli", s["alarms"]
        t_re = time.monotonic()
        with connect(ws_url, additional_headers=c.h("obs"), open_timeout=10) as ws2:
            got = json.loads(ws2.recv(timeout=5))
        reconnect = time.monotonic() - t_re
        assert got["lease"]["holder"] == "cli" and got["mode"] in ("moving", "ready")
        assert not got["stop_latched"]
        report(
            "telemetry socket dropped",
            mode_0_3s_after_drop=s["mode"],
            reconnect_to_first_state_s=round(reconnect, 3),
            mode_after_reconnect=got["mode"],
            wall_s=round(time.monotonic() - t_drop, 2),
        )
    finally:
        hb.stop()


# ---- duplicated and reordered commands ------------------------------------------------------
def test_duplicated_command_is_executed_once_and_answered_identically(c: Client) -> None:
    key = {"Idempotency-Key": str(uuid.uuid4())}
    assert c.post("cli", "/control/release").status_code == 200
    hb = Heartbeats(c, "svc").start()
    try:
        assert c.post("svc", "/control/acquire", {}).status_code == 200
        assert c.post("svc", "/reset").status_code == 200
        q0 = c.state()["joints"]["left"]["theta"]["position"]
        body = {"manipulator": "left", "joint": "theta", "delta": 0.05}
        r1 = c.post("svc", "/jog", body, headers=key)
        r2 = c.post("svc", "/jog", body, headers=key)  # the retry of a lost answer
        assert r1.status_code == r2.status_code == 200, (r1.text, r2.text)
        assert r1.content == r2.content and r2.headers["idempotent-replayed"] == "true"
        assert r1.headers["x-audit-id"] == r2.headers["x-audit-id"]
        s = c.wait(lambda s: s["mode"] == "ready" and top_speed(s) < 1e-3, 10)
        moved = s["joints"]["left"]["theta"]["position"] - q0
        assert abs(moved - 0.05) < 0.005, moved  # once, not twice
        r3 = c.post("svc", "/jog", {**body, "delta": -0.05}, headers=key)
        assert r3.status_code == 422 and r3.json()["detail"]["code"] == "idempotency_mismatch"
        rows = c.audit(action="/jog", who="svc")[:3]
        assert "idempotency_mismatch" in rows[0]["result"]
        assert "duplicate of audit #" + r1.headers["x-audit-id"] in rows[1]["result"]
        assert rows[2]["id"] == int(r1.headers["x-audit-id"]) and rows[2]["status"] == 200
        assert c.post("svc", "/control/release").status_code == 200
        report(
            "duplicated command",
            executions=1,
            theta_moved_rad=round(moved, 4),
            asked_rad=0.05,
            identical_answer=True,
        )
    finally:
        hb.stop()


def test_reordered_command_is_refused_as_stale(c: Client) -> None:
    hb = Heartbeats(c, "cli").start()
    try:
        r = c.post("cli", "/field/target", {"direction": [0, 1, 0]}, {"X-Command-Seq": "7"})
        assert r.status_code == 200, r.text
        target = c.state()["target"]
        r = c.post("cli", "/field/target", {"direction": [1, 0, 0]}, {"X-Command-Seq": "6"})
        assert r.status_code == 409 and r.json()["detail"]["code"] == "stale_command", r.text
        assert c.state()["target"] == target  # the newer one stands
        row = c.audit(action="/field/target", who="cli")[0]
        assert row["status"] == 409 and "stale_command" in row["result"]
        assert row["params"]["seq"] == 6
        # the newer number is taken once seq 7's move is over: mid-move a new target may
        # be refused for where the stop of that move would go, a matter of timing here
        c.wait(lambda s: s["mode"] not in ("moving", "stopping"), 30)
        r = c.post("cli", "/field/target", {"direction": [1, 0, 0]}, {"X-Command-Seq": "8"})
        assert r.status_code == 200, r.text
        report("reordered command", stale_answer=409, code="stale_command", target_kept=True)
        t = c.state()["time_s"]
        c.post("cli", "/stop")
        _after_stop(c, t - 1e-6)
    finally:
        hb.stop()


# ---- database write failure -----------------------------------------------------------------
def test_audit_write_failure_refuses_commands_but_stops(c: Client, a_max) -> None:
    hb = Heartbeats(c, "cli").start()
    try:
        m = _start_move(c, hb, 1.0)
        target = c.state()["target"]
        c.inject(fault="audit_write_failure", on=True)
        try:
            r = c.post("cli", "/field/target", {"direction": [0, 0, -1]})
            assert r.status_code == 503, r.text
            assert r.json()["detail"]["code"] == "audit_unavailable"
            assert c.state()["target"] == target  # not executed
            t_stop = time.monotonic()
            r = c.post("obs", "/stop")
            stop_rtt = time.monotonic() - t_stop
            assert r.status_code == 200 and r.json()["audited"] is False, r.text
            assert r.headers["x-audit-failed"] == "true"
            s = _after_stop(c, m["time_s"])
            assert any("audit trail unavailable: STOP by obs" in a for a in s["alarms"])
            ls = s["last_stop"]
            assert ls["reason"] == "STOP by obs"
            assert ls["stopping_time_s"] <= ls["planned_stopping_time_s"] + 0.02, ls
        finally:
            c.inject(fault="audit_write_failure", on=False)
        rows = c.audit()
        late = [r for r in rows if r["action"] == "POST /stop" and "recorded late" in r["result"]]
        assert late and late[0]["user"] == "obs", rows[:5]
        dev = _deviation(c, s, a_max)
        assert dev.rad <= DEV_RAD and dev.m <= DEV_M, dev
        report(
            "audit write failure",
            command_answer="503 audit_unavailable",
            stop_executed=True,
            **_stop_figures(stop_rtt, ls, dev),
        )
    finally:
        hb.stop()


def test_slow_disk_holds_up_neither_stop_nor_heartbeats(c: Client, a_max) -> None:
    """Database writes hang for 2 s (web process and worker), as an fsync on a slow disk
    would: the lease's heartbeats and a STOP get through at once (the login check reads
    on its own connection), the STOP's answer waits 0.5 s at most for its row, and the
    row comes when the disk does."""
    hb = Heartbeats(c, "cli").start()
    try:
        m = _start_move(c, hb, 1.0, min_eta_s=1.5)
        c.inject(fault="slow_disk", seconds=2.0)
        time.sleep(0.8)  # past the 0.5 s lease timeout: only heartbeats keep it
        s = c.state()
        assert s["mode"] == "moving" and (s["lease"] or {}).get("holder") == "cli", s["alarms"]
        t_stop = time.monotonic()
        r = c.post("obs", "/stop")
        stop_rtt = time.monotonic() - t_stop
        assert r.status_code == 200 and r.json()["latched"] is True, r.text
        assert r.json()["audited"] is False and r.headers["x-audit-pending"] == "true"
        assert stop_rtt < 1.2, stop_rtt  # 0.5 s for the row at most, and the request
        s = _after_stop(c, m["time_s"])
        ls = s["last_stop"]
        assert ls["reason"] == "STOP by obs"
        assert ls["stopping_time_s"] <= ls["planned_stopping_time_s"] + 0.02, ls
        c.wait(lambda s: any(r["action"] == "POST /stop" for r in c.audit()[:20]), 10)
        dev = _deviation(c, s, a_max)
        assert dev.rad <= DEV_RAD and dev.m <= DEV_M, dev
        report(
            "slow disk",
            heartbeats_kept_lease=True,
            **_stop_figures(stop_rtt, ls, dev),
        )
    finally:
        hb.stop()


def test_slow_reads_hold_up_no_stop(c: Client, a_max) -> None:
    """The web process's database reads hang for 2 s, as on a disk that does not answer
    them: the login checks wait on their reading threads, never on the event loop, so a
    STOP is executed and answered at once (its check waits 0.05 s at most, then goes on
    with the role last seen), while the heartbeats' checks, which cannot confirm their
    user, are refused 503 ``storage_unavailable`` after 0.5 s each."""
    hb = Heartbeats(c, "cli").start()
    try:
        m = _start_move(c, hb, 1.0, min_eta_s=1.5)
        rec_id = m["recording"]  # the lease lapses meanwhile, and its session's recording ends
        t_inject = time.monotonic()
        c.inject(fault="slow_reads", seconds=2.0)
        t_stop = time.monotonic()
        r = c.post("obs", "/stop")
        stop_rtt = time.monotonic() - t_stop
        assert r.status_code == 200 and r.json()["latched"] is True, r.text
        assert stop_rtt < 0.5, stop_rtt  # 0.05 s for the read at most, and the request
        t_health = time.monotonic()
        assert c.http.get(c.base + "/health").status_code == 200  # the event loop is free
        health_s = time.monotonic() - t_health
        assert health_s < 0.3, health_s
        # heartbeats meanwhile: refused after their 0.5 s wait, one at a time (a heartbeat
        # is recorded when its answer comes: the one in flight at the STOP and the next
        # may both still be waiting a second later on a slow day)
        deadline = time.monotonic() + 1.8  # the hold's 2 s, from the injection
        refused: list[int] = []
        while not refused and time.monotonic() < deadline:
            time.sleep(0.05)
            refused = [st for t, st, _ in list(hb.sent) if t >= t_inject and st == 503]
        assert refused, hb.sent[-5:]
        s = _after_stop(c, m["time_s"])  # polls through the 503s until the disk answers
        ls = s["last_stop"]
        assert ls["reason"] == "STOP by obs", ls
        assert ls["stopping_time_s"] <= ls["planned_stopping_time_s"] + 0.02, ls
        assert s["lease"] is None and any("lease of cli lost" in a for a in s["alarms"])
        c.wait(lambda s: any(r["action"] == "POST /stop" for r in c.audit()[:20]), 10)
        row = next(r for r in c.audit()[:20] if r["action"] == "POST /stop")
        assert row["user"] == "obs" and row["role"] == "observer", row
        dev = _deviation(c, s, a_max, rec_id)
        assert dev.rad <= DEV_RAD and dev.m <= DEV_M, dev
        report(
            "slow reads",
            heartbeats_refused_503=len(refused),
            health_answer_s=round(health_s, 3),
            **_stop_figures(stop_rtt, ls, dev),
        )
    finally:
        hb.stop()


# ---- worker crash (last: the worker restarts) -------------------------------------------------
def test_worker_crash_is_detected_and_comes_back_stopped(c: Client, srv) -> None:
    hb = Heartbeats(c, "cli").start()
    try:
        _start_move(c, hb, 1.0)
        pid = find_worker(srv.proc.pid)
        seen = c.state()
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        s = c.wait(lambda s: s["mode"] == "fault", 10, 0.002)
        detect = time.monotonic() - t_kill
        assert any("the live loop crashed (exit -9)" in a for a in s["alarms"]), s["alarms"]
        last = s["joints"]  # what the web process last heard, now the frozen state
        r = c.post("cli", "/field/target", {"direction": [0, 0, 1]})
        assert r.status_code in (409, 503), r.text  # the loop is restarting / lease gone
        s2 = c.wait(lambda s: (s.get("live_loop") or {}).get("alive") is True, 120, 0.05)
        restart = time.monotonic() - t_kill
        assert s2["mode"] == "fault" and s2["stop_latched"] and s2["lease"] is None
        jump = max(
            abs(s2["joints"][m][j]["position"] - last[m][j]["position"])
            for m in last
            for j in last[m]
        )
        # restarted where it last reported: the new twin starts at rest there and its
        # servo takes up the load (the velocity at the kill is lost, as a drive's would be)
        assert jump <= DEV_RAD, jump
        time.sleep(1.0)
        s3 = c.state()
        drift = max(
            abs(s3["joints"][m][j]["position"] - s2["joints"][m][j]["position"])
            for m in last
            for j in last[m]
        )
        assert drift <= DEV_RAD and s3["mode"] == "fault" and s3["target"] is None, s3
        row = next(r for r in c.audit(who="supervisor") if r["action"] == "worker_restart")
        assert "crashed (exit -9)" in row["result"]
        hb.stop()
        assert c.post("cli", "/control/acquire", {}).status_code == 200
        assert c.post("cli", "/reset").status_code == 200
        assert c.state()["mode"] == "ready"
        report(
            "worker crash (SIGKILL)",
            detected_wall_s=round(detect, 4),
            restarted_wall_s=round(restart, 2),
            speed_when_killed_rad_s=round(top_speed(seen), 3),
            pose_jump_rad=jump,
            drift_1s_after_restart_rad=drift,
            pose_age_bound_rad=round(top_speed(seen) * STATE_PERIOD_S, 4),
        )
    finally:
        hb.stop()


def test_hung_worker_is_ended_and_comes_back_stopped(c: Client, srv) -> None:
    """A worker that stops answering without dying (SIGSTOP: a deadlock, a stuck driver
    call): the web side's watchdog hears nothing for MNS_WORKER_HANG_TIMEOUT_S, ends it and
    starts a new one, latched in a fault at the last reported pose, with no motion."""
    hb = Heartbeats(c, "cli").start()
    try:
        _start_move(c, hb, 1.0)
        pid = find_worker(srv.proc.pid)
        os.kill(pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        last = c.state()["joints"]
        s = c.wait(lambda s: s["mode"] == "fault", 10, 0.005)
        detect = time.monotonic() - t_stop
        assert any("stopped answering" in a for a in s["alarms"]), s["alarms"]
        # from its last message, up to one state period before the SIGSTOP
        assert HANG_TIMEOUT_S - STATE_PERIOD_S <= detect <= HANG_TIMEOUT_S + 1.0, detect
        s2 = c.wait(lambda s: (s.get("live_loop") or {}).get("alive") is True, 120, 0.05)
        restart = time.monotonic() - t_stop
        assert s2["mode"] == "fault" and s2["stop_latched"] and s2["lease"] is None
        assert s2["target"] is None
        jump = max(
            abs(s2["joints"][m][j]["position"] - last[m][j]["position"])
            for m in last
            for j in last[m]
        )
        assert jump <= DEV_RAD, jump  # a stopped worker simulated nothing: the pose held
        assert not os.path.exists(f"/proc/{pid}") or _zombie(pid), "the hung worker lives on"
        row = next(r for r in c.audit(who="supervisor") if r["action"] == "worker_restart")
        assert "stopped answering" in row["result"]
        hb.stop()
        time.sleep(1.0)  # the new twin's servo takes up the load at rest, then a reset
        assert c.post("cli", "/control/acquire", {}).status_code == 200
        r = c.post("cli", "/reset")
        assert r.status_code == 200, (r.text, c.state())
        assert c.state()["mode"] == "ready"
        report(
            "worker hang (SIGSTOP)",
            hang_timeout_s=HANG_TIMEOUT_S,
            detected_wall_s=round(detect, 3),
            restarted_wall_s=round(restart, 2),
            pose_jump_rad=jump,
        )
    finally:
        hb.stop()
        try:
            os.kill(pid, signal.SIGCONT)
        except (ProcessLookupError, UnboundLocalError):
            pass


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] == "Z"
    except OSError:
        return True


def test_fault_injection_is_off_by_default(server_factory) -> None:
    srv = server_factory()
    h = {"Authorization": f"Bearer {srv.token('svc')}"}
    ha = {"Authorization": f"Bearer {srv.token('adm')}"}
    r = httpx.post(
        srv.url + "/api/v1/control/fault-injection",
        headers=h,
        json={"fault": "stall", "seconds": 0.2},
    )
    assert r.status_code == 403 and r.json()["detail"]["code"] == "fault_injection_disabled"
    rows = httpx.get(srv.url + "/api/v1/audit", headers=ha).json()["items"]
    assert rows[0]["action"] == "POST /control/fault-injection" and rows[0]["status"] == 403
    assert (
        "/api/v1/control/fault-injection"
        not in httpx.get(srv.url + "/openapi.json", headers=ha).json()["paths"]
    )
