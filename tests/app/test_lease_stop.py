"""The lease, STOP latch and reset, heartbeat loss, through the REST API (fake twin).

Timings are asserted in simulated time, from the supervisor's ``last_stop`` record and
the lease's heartbeat times in ``/state``.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from datetime import UTC, datetime

from conftest import Api, disk_hangs, password

FIELD = {"direction": [1.0, 0.0, 0.0]}
HEARTBEAT_TIMEOUT_S = 0.5  # configs/suite.toml [safety] heartbeat_timeout_s
PERIOD_S = 0.0005  # configs/suite.toml [servo] period_s


def test_single_lease_second_user_409(api: Api) -> None:
    r = api.post("cli", "/control/acquire", {})
    assert r.status_code == 200 and r.json()["lease"]["holder"] == "cli"
    assert api.post("cli", "/control/acquire", {}).status_code == 200  # idempotent
    r = api.post("svc", "/control/acquire", {})
    assert r.status_code == 409
    assert r.json()["detail"]["code"] == "lease_held" and "cli" in r.json()["detail"]["message"]
    r = api.post("svc", "/control/heartbeat")
    assert r.status_code == 409 and r.json()["detail"]["code"] == "lease_required"
    assert api.state()["lease"]["holder"] == "cli"
    assert api.post("cli", "/control/release").status_code == 200
    assert api.state()["lease"] is None
    assert api.post("svc", "/control/acquire", {}).status_code == 200


def test_the_lease_is_bound_to_the_login_not_only_to_the_name(api: Api) -> None:
    """A second login of the holder (a forgotten tab, a second script) is a second
    client: 409 on acquire, and its heartbeats and commands do not count for the lease;
    a refresh stays the same login; a takeover moves the lease to the new login."""
    first = api.headers("cli")
    r = api.c.post("/api/v1/auth/token", data={"username": "cli", "password": password("cli")})
    second = {"Authorization": f"Bearer {r.json()['access_token']}"}

    def post(h: dict, path: str, body: dict | None = None):
        return api.c.post("/api/v1" + path, headers=h, json=body)

    assert post(first, "/control/acquire", {}).status_code == 200
    r = post(second, "/control/acquire", {})
    assert r.status_code == 409 and r.json()["detail"]["code"] == "lease_held"
    assert "another login of cli" in r.json()["detail"]["message"]
    for path, body in (("/control/heartbeat", {}), ("/field/target", FIELD), ("/reset", {})):
        r = post(second, path, body)
        assert r.status_code == 409 and r.json()["detail"]["code"] == "lease_required", path
        assert "another login of cli" in r.json()["detail"]["message"], path
    assert "login" not in api.state()["lease"]  # the login's id is not published
    # the lease lapses after 0.5 s without the holder's heartbeat; the refused requests
    # above may take that long on a loaded machine (a flake under -n 2), so renew it
    assert post(first, "/control/heartbeat", {}).status_code == 200
    r = post(first, "/auth/refresh")
    refreshed = {"Authorization": f"Bearer {r.json()['access_token']}"}
    assert post(refreshed, "/control/heartbeat", {}).status_code == 200  # the same login
    r = post(second, "/control/acquire", {"takeover": True})
    assert r.status_code == 200 and r.json()["took_over_from"] == "cli"
    row = api.audit(action="/control/acquire", who="cli")[0]
    assert "cli took over control from another login of cli" in row["result"]
    assert post(first, "/control/heartbeat", {}).status_code == 409  # it moved
    assert post(second, "/control/heartbeat", {}).status_code == 200


def test_logging_in_again_in_the_same_browser_keeps_its_login(api: Api) -> None:
    """A browser's second login (its session cookie still good) continues its login, so
    the lease one of its tabs holds stays held; another browser is another login."""

    def login() -> dict[str, str]:
        r = api.c.post("/api/v1/auth/login", json={"username": "cli", "password": password("cli")})
        assert r.status_code == 200, r.text
        return {"X-CSRF-Token": r.json()["csrf_token"]}

    h = login()
    assert api.c.post("/api/v1/control/acquire", json={}, headers=h).status_code == 200
    h = login()  # the same cookie jar: the same browser
    assert api.c.post("/api/v1/control/heartbeat", json={}, headers=h).status_code == 200
    api.c.cookies.clear()  # another browser
    h = login()
    r = api.c.post("/api/v1/control/heartbeat", json={}, headers=h)
    assert r.status_code == 409 and "another login of cli" in r.json()["detail"]["message"]


def test_a_renewal_goes_on_with_the_same_login_or_changes_nothing(api: Api) -> None:
    """Review: the pages' "stay logged in" posted a plain login, which starts a new login
    when the old one cannot be taken up (another browser, a database that does not
    answer), so the lease was lost where the banner promised it would not be.  With
    ``continue_login`` the answer says ``continued``, or the request is refused and the
    cookies stay as they were."""

    def login(**more: object):  # type: ignore[no-untyped-def]
        body = {"username": "cli", "password": password("cli"), **more}
        return api.c.post("/api/v1/auth/login", json=body)

    r = login()
    assert r.status_code == 200 and r.json()["continued"] is False, r.text
    h = {"X-CSRF-Token": r.json()["csrf_token"]}
    assert api.c.post("/api/v1/control/acquire", json={}, headers=h).status_code == 200
    r = login(continue_login=True)
    assert r.status_code == 200 and r.json()["continued"] is True, r.text
    h = {"X-CSRF-Token": r.json()["csrf_token"]}
    assert api.c.post("/api/v1/control/heartbeat", json={}, headers=h).status_code == 200
    cookie = api.c.cookies.get("mns_session")
    api.c.cookies.clear()  # another browser
    r = login(continue_login=True)
    assert r.status_code == 409 and r.json()["detail"]["code"] == "login_not_continued", r.text
    assert "set-cookie" not in r.headers
    api.c.cookies.set("mns_session", cookie or "")
    r = login(continue_login=True, username="svc", password=password("svc"))
    assert r.status_code == 409, r.text  # not another user's login either


def test_takeover_same_role_or_admin_audited_with_both_names(api: Api) -> None:
    api.post("cli", "/control/acquire", {})
    r = api.post("svc", "/control/acquire", {"takeover": True})
    assert r.status_code == 403  # service may not take over from a clinician
    r = api.post("cli2", "/control/acquire", {"takeover": True})
    assert r.status_code == 200 and r.json()["took_over_from"] == "cli"
    row = api.audit(action="/control/acquire", who="cli2")[0]
    assert row["status"] == 200 and "cli2 took over control from cli" in row["result"]
    assert row["params"]["previous_holder"] == "cli"
    r = api.post("adm", "/control/acquire", {"takeover": True})
    assert r.status_code == 200 and r.json()["took_over_from"] == "cli2"
    r = api.post("cli2", "/field/target", FIELD)
    assert r.status_code == 409 and r.json()["detail"]["code"] == "lease_required"


def test_an_admin_takes_control_only_by_a_takeover(api: Api) -> None:
    """CONTRACT.md: the lease is the clinician's and the service engineer's; an admin
    takes it by an explicit takeover, audited, also when it is free."""
    r = api.post("adm", "/control/acquire", {})
    assert r.status_code == 403 and r.json()["detail"]["code"] == "forbidden"
    assert "takeover" in r.json()["detail"]["message"]
    assert api.state("adm")["lease"] is None  # nothing taken
    r = api.post("adm", "/control/acquire", {"takeover": True})
    assert r.status_code == 200 and r.json()["lease"]["holder"] == "adm"
    assert api.post("adm", "/control/acquire", {}).status_code == 200  # it holds it now
    assert api.post("adm", "/control/release", {}).status_code == 200


def test_motion_needs_the_lease(api: Api) -> None:
    r = api.post("cli", "/field/target", FIELD)
    assert r.status_code == 409 and r.json()["detail"]["code"] == "lease_required"
    r = api.post("svc", "/jog", {"manipulator": "left", "joint": "theta", "velocity": 0.1})
    assert r.status_code == 409


def test_stop_latches_until_the_holder_resets(api: Api) -> None:
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    r = api.post("cli", "/field/target", FIELD)
    assert r.status_code == 200, r.text
    api.wait(lambda s: s["mode"] == "moving", heartbeat="cli")
    r = api.post("obs", "/stop")  # any role, no lease needed
    assert r.status_code == 200 and r.json()["latched"] is True
    planned = r.json()["planned_stopping_time_s"]
    r = api.post("cli", "/field/target", FIELD)
    assert r.status_code == 423 and r.json()["detail"]["code"] == "stop_latched"
    s = api.wait(lambda s: s["last_stop"]["standstill_time_s"] is not None, heartbeat="cli")
    # the fake decelerates at a_max: standstill within the plan plus one chunk of ticks
    assert s["last_stop"]["stopping_time_s"] <= planned + 0.02 + 1e-9
    assert s["stop_latched"] and s["mode"] == "stopped"
    assert any("STOP by obs" in a for a in s["alarms"])
    r = api.post("obs", "/reset")
    assert r.status_code == 409 and r.json()["detail"]["code"] == "lease_required"
    r = api.post("cli", "/reset")
    assert r.status_code == 200 and r.json()["reset"] is True
    s = api.state()
    assert not s["stop_latched"] and s["mode"] == "ready"
    assert api.post("cli", "/field/target", {"direction": [0, 0, 1]}).status_code == 200


def test_stop_is_never_rate_limited(api: Api) -> None:
    for _ in range(100):
        assert api.post("obs", "/stop").status_code == 200
    # a STOP's row may come after its answer on a slow disk (0.5 s at most waited)
    api.wait(lambda s: len(api.audit(who="obs", action="/stop")) == 100)


def test_stop_does_not_wait_behind_a_slow_audit_write(api: Api) -> None:
    """An audit row's fsync on a slow disk holds the writing connection: the login check
    of a STOP (and of everything else) reads on its own connection, so the event loop
    never waits for it and the STOP takes effect at once; its answer waits for its row
    0.5 s at most (``audited: false``, ``X-Audit-Pending``) and the row comes later."""
    db = api.app.state.db
    api.state()  # warm
    release, disk = disk_hangs(db)
    db.writes.submit(db.execute, "SELECT 1")  # a write ahead of the STOP's waits too
    answers: list = []
    sender = threading.Thread(target=lambda: answers.append(api.post("obs", "/stop")))
    t0 = time.monotonic()
    sent_utc = datetime.now(UTC)
    try:
        sender.start()
        s = api.wait(lambda s: s["stop_latched"], timeout_s=2.5)
        latched_after = time.monotonic() - t0
        assert s["mode"] in ("stopping", "stopped")
        sender.join(2.5)
        answered_after = time.monotonic() - t0
        assert answers  # answered while the disk still hangs (released in finally)
        time.sleep(1.5)  # the disk hangs on after the answer
    finally:
        release.set()
        disk.join()
        sender.join(10.0)
    assert latched_after < 1.0, latched_after
    assert answered_after < 2.0, answered_after
    r = answers[0]
    assert r.status_code == 200 and r.json()["audited"] is False, r.text
    assert r.headers.get("X-Audit-Pending") == "true"
    api.wait(lambda s: bool(api.audit(who="obs", action="/stop")), timeout_s=5.0)
    # the row, written 2 s or more after the STOP, carries the STOP's time
    row = api.audit(who="obs", action="/stop")[0]
    at = datetime.strptime(row["time_utc"], "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=UTC)
    assert abs((at - sent_utc).total_seconds()) < 0.5, (row["time_utc"], sent_utc)


def test_stop_does_not_wait_for_reads_the_disk_holds_up(api: Api) -> None:
    """Reads that hang (a disk that does not answer them) hold up only the requests that
    read, on their reading threads, never the event loop: a STOP is executed and
    answered at once (its login check waits 0.05 s at most, then goes on with the role
    last seen), /health answers, and a request that needs the user table gets 503
    ``storage_unavailable`` after 0.5 s.  Before, the login check read on the event loop,
    and one read held every request, STOP included, for as long as the disk did."""
    db = api.app.state.db
    assert api.state("cli")  # cli seen: its role is known to the process
    db.hold_reads(3.0)
    try:
        t0 = time.monotonic()
        r = api.post("cli", "/stop")
        stop_s = time.monotonic() - t0
        assert r.status_code == 200 and r.json()["latched"] is True, r.text
        t0 = time.monotonic()
        assert api.c.get("/api/v1/health").status_code == 200
        health_s = time.monotonic() - t0
        t0 = time.monotonic()
        r = api.get("cli", "/state")
        state_s = time.monotonic() - t0
        assert r.status_code == 503 and r.json()["detail"]["code"] == "storage_unavailable"
        assert "does not answer within 0.5 s; STOP still works" in r.json()["detail"]["message"]
    finally:
        db.hold_reads(0.0)
    assert stop_s < 0.5, stop_s  # 0.05 s for the read at most, the rest is the request
    assert health_s < 0.5, health_s
    assert 0.45 < state_s < 2.0, state_s
    time.sleep(3.0)  # the held reads finish
    assert api.state("cli")["stop_latched"]
    api.wait(lambda s: bool(api.audit(who="cli", action="/stop")))
    assert api.audit(who="cli", action="/stop")[0]["role"] == "clinician"


def test_long_reads_do_not_queue_the_login_checks(api: Api, monkeypatch) -> None:
    """Six audit searches that take 2 s each (long scans) run in Starlette's thread pool:
    the login checks' own reading threads stay free, so heartbeats and state reads are
    answered at once, not 503 after queueing 0.5 s behind the scans."""
    import app.audit as audit_mod

    page = audit_mod.page

    def slow_page(*a, **kw):
        time.sleep(2.0)
        return page(*a, **kw)

    monkeypatch.setattr(audit_mod, "page", slow_page)
    api.audit()  # adm logged in (argon2 first) before the scans start
    scans = [threading.Thread(target=api.audit) for _ in range(6)]
    for t in scans:
        t.start()
    time.sleep(0.3)  # the scans are running
    answers = []
    for _ in range(5):
        t0 = time.monotonic()
        r = api.get("cli", "/state")
        answers.append((r.status_code, time.monotonic() - t0))
    for t in scans:
        t.join(10)
    assert all(code == 200 for code, _ in answers), answers
    assert max(dt for _, dt in answers) < 0.4, answers


def test_stop_works_when_the_user_table_cannot_be_read(api: Api, monkeypatch) -> None:
    """A validly signed login stops the machine even if the user table cannot be read;
    anything else is a 503 that says STOP still works."""
    db = api.app.state.db
    assert api.state("cli")  # cli seen: its role is known to the process

    def unreadable(sql, params=()):
        raise sqlite3.OperationalError("disk I/O error")

    monkeypatch.setattr(db, "query", unreadable)
    r = api.get("cli", "/state")
    assert r.status_code == 503 and r.json()["detail"]["code"] == "storage_unavailable"
    assert "STOP still works" in r.json()["detail"]["message"]
    r = api.post("cli", "/stop")
    assert r.status_code == 200 and r.json()["latched"] is True, r.text
    # a token that is not validly signed is still refused
    r = api.c.post("/api/v1/stop", headers={"Authorization": "Bearer not-a-token"})
    assert r.status_code == 401
    monkeypatch.undo()
    assert api.state()["stop_latched"]
    api.wait(lambda s: bool(api.audit(who="cli", action="/stop")))
    assert api.audit(who="cli", action="/stop")[0]["role"] == "clinician"


def test_a_refusal_on_a_slow_disk_holds_up_neither_stop_nor_its_answer(api: Api) -> None:
    """A refused command is audited too: on the database's own threads, its answer
    waiting 0.5 s at most, so a refusal sent while the disk hangs does not freeze the
    event loop for the STOP sent after it."""
    db = api.app.state.db
    api.state()
    release, disk = disk_hangs(db)
    refusals: list = []
    refused = threading.Thread(
        target=lambda: refusals.append(api.post("obs", "/control/acquire", {}))
    )  # an observer may not hold the lease: 403, audited
    t0 = time.monotonic()
    try:
        refused.start()
        time.sleep(0.1)  # the refusal's row is waiting for the disk
        r = api.post("cli", "/stop")
        stop_after = time.monotonic() - t0
        refused.join(2.0)
        refusal_after = time.monotonic() - t0
    finally:
        release.set()
        disk.join()
        refused.join(10.0)
    assert r.status_code == 200 and r.json()["latched"] is True, r.text
    assert stop_after < 1.5, stop_after  # its own row waited 0.5 s at most
    assert refusal_after < 2.0, refusal_after
    assert refusals and refusals[0].status_code == 403
    assert "X-Audit-Id" not in refusals[0].headers  # answered before its row was written
    api.wait(lambda s: bool(api.audit(who="obs", action="/control/acquire")))


def test_heartbeat_loss_stops_and_frees_the_lease(api: Api) -> None:
    api.post("cli", "/control/acquire", {})
    # keep the lease alive over a while of wall time: it survives
    for _ in range(10):
        assert api.post("cli", "/control/heartbeat").status_code == 200
        time.sleep(0.1)
    assert api.state()["lease"]["holder"] == "cli"
    # one request between heartbeats from here on: the lease outlives a slow machine
    assert api.post("cli", "/control/heartbeat").status_code == 200
    r = api.post("cli", "/field/target", {"direction": [-1.0, 0.3, 0.2]})
    assert r.status_code == 200, (r.text, api.state())
    hb = api.post("cli", "/control/heartbeat").json()["lease"]["last_heartbeat_s"]
    s = api.wait(lambda s: s["lease"] is None, timeout_s=5)
    s = api.wait(lambda s: s["last_stop"] and s["last_stop"]["standstill_time_s"] is not None)
    stop = s["last_stop"]
    assert "lease of cli lost" in stop["reason"]
    # the stop starts at the heartbeat deadline, to the servo tick (simulated time)
    assert abs(stop["time_s"] - (hb + HEARTBEAT_TIMEOUT_S)) <= PERIOD_S + 1e-9
    assert stop["stopping_time_s"] <= stop["planned_stopping_time_s"] + 0.02 + 1e-9
    assert s["stop_latched"] and s["mode"] == "stopped"
    rows = api.audit(who="supervisor", action="lease_lost")
    assert rows and "cli" in rows[0]["result"]
    r = api.post("cli", "/field/target", FIELD)
    assert r.status_code == 409  # the lease is gone


def test_idle_lease_loss_frees_without_latching(api: Api) -> None:
    api.post("svc", "/control/acquire", {})
    s = api.wait(lambda s: s["lease"] is None, timeout_s=5)
    assert not s["stop_latched"]
    assert any("lease of svc lost" in a for a in s["alarms"])


def test_jog_velocity_and_delta(api: Api) -> None:
    api.post("svc", "/control/acquire", {})
    r = api.post("svc", "/jog", {"manipulator": "right", "joint": "theta", "delta": 0.05})
    assert r.status_code == 200, r.text
    s = api.wait(lambda s: s["mode"] == "ready", heartbeat="svc")
    assert abs(s["joints"]["right"]["theta"]["position"] - 0.05) < 1e-4
    r = api.post("svc", "/jog", {"manipulator": "left", "joint": "phi", "velocity": 0.1})
    assert r.status_code == 200
    # a velocity jog lasts 200 ms unless repeated
    s = api.wait(lambda s: s["mode"] == "ready", timeout_s=3, heartbeat="svc")
    assert 0.015 < s["joints"]["left"]["phi"]["position"] < 0.03


def test_a_jog_held_up_on_its_way_is_refused_not_run_late(tmp_path) -> None:
    """Worker review 2026-12-21: a jog waits for its audit row before it reaches the
    live loop, and nothing bounded how long: behind a disk that hung for 2 s a delta jog
    pressed twice (nothing seemed to happen) ran twice when the disk answered.  One that
    reaches the loop more than safety.jog_max_age_s (here 1 s) after it reached the
    server is refused 503 ``late`` and moves nothing; the next one, on time, runs."""
    from conftest import keep_sending, make_settings, running_app

    body = {"manipulator": "left", "joint": "phi", "delta": 0.01}
    with running_app(make_settings(tmp_path / "data", jog_max_age_s=1.0)) as api:
        assert api.post("svc", "/control/acquire", {}).status_code == 200
        before = api.state()["joints"]["left"]["phi"]["position"]
        answers: list = []

        def press() -> None:
            answers.append(api.post("svc", "/jog", body))

        with keep_sending(lambda: api.post("svc", "/control/heartbeat", {})):
            release, disk = disk_hangs(api.app.state.db)
            presser = threading.Thread(target=press)
            try:
                presser.start()
                time.sleep(2.0)  # the disk hangs on
            finally:
                release.set()
                disk.join()
                presser.join(10.0)
            r = answers[0]
            assert r.status_code == 503 and r.json()["detail"]["code"] == "late", r.text
            assert "press again" in r.json()["detail"]["message"]
            time.sleep(0.5)
            assert api.state()["joints"]["left"]["phi"]["position"] == before  # not moved
            r = api.post("svc", "/jog", body)  # on time: it runs
            assert r.status_code == 200, r.text
