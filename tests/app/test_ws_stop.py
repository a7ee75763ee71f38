"""STOP over ``WS /api/v1/telemetry`` (fake twin), the pages' second way for it beside
``POST /stop``: taken as the POST is (any role, an ended login too), executed, answered
on the socket with its seq, audited as ``WS /telemetry stop`` after the answer; a burst
is executed, never dropped; a STOP with more than its type is refused and stops nothing.
"""

from __future__ import annotations

import json
import time

from conftest import Api, disk_hangs, password
from starlette.testclient import WebSocketTestSession

WS = "/api/v1/telemetry"
ACTION = "WS /telemetry stop"
FIELD = {"direction": [0.0, 1.0, 0.0]}


def _stop(n: int | None = None, **more: object) -> str:
    msg: dict[str, object] = {"type": "stop", **more}
    if n is not None:
        msg["seq"] = n
    return json.dumps(msg)


def _answer(ws: WebSocketTestSession, max_messages: int = 1000) -> dict:
    """The socket's next answer to a STOP, skipping the states (50 Hz: 20 s)."""
    for _ in range(max_messages):
        msg = ws.receive_json()
        if msg.get("type") in ("stop_ack", "stop_refused"):
            return msg
        assert "mode" in msg, msg  # anything else is a state
    raise AssertionError(f"no answer to a STOP in {max_messages} messages")


def _rows(api: Api, top: int) -> list[dict]:
    return [r for r in api.audit(action=ACTION) if r["id"] > top]


def _top(api: Api) -> int:
    return max((r["id"] for r in api.audit()), default=0)


def test_a_stop_on_the_socket_stops_a_move_and_is_audited(api: Api) -> None:
    """An observer's STOP on its telemetry socket, during a clinician's move: answered
    with the POST's keys and its seq, latched, the move decelerated to standstill, one
    audit row under the observer with the planned stopping time."""
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    assert api.post("cli", "/field/target", FIELD).status_code == 200
    api.wait(lambda s: s["mode"] == "moving", heartbeat="cli")
    top = _top(api)
    with api.c.websocket_connect(WS, headers=api.headers("obs")) as ws:
        ws.send_text(_stop(7))
        ans = _answer(ws)
    assert ans["type"] == "stop_ack" and ans["seq"] == 7, ans
    assert ans["latched"] is True and ans["planned_stopping_time_s"] > 0, ans
    assert set(ans) >= {"latched", "time_s", "planned_stopping_time_s", "mode"}, ans
    s = api.wait(lambda s: s["last_stop"]["standstill_time_s"] is not None, heartbeat="cli")
    assert s["stop_latched"] and any("STOP by obs" in a for a in s["alarms"]), s["alarms"]
    r = api.post("cli", "/field/target", FIELD)
    assert r.status_code == 423 and r.json()["detail"]["code"] == "stop_latched"
    api.wait(lambda s: bool(_rows(api, top)))
    (row,) = _rows(api, top)
    assert row["user"] == "obs" and row["role"] == "observer" and row["status"] == 200, row
    assert row["result"].startswith("STOP latched; planned stopping time"), row
    assert api.post("cli", "/reset").status_code == 200


def test_a_stop_on_the_socket_of_an_ended_login_is_still_taken(api: Api) -> None:
    """As POST /stop: a login logged out a moment ago (its socket closes at its next
    login check, up to 2 s later) still stops the machine; its heartbeats do not count."""
    r = api.c.post("/api/v1/auth/token", data={"username": "obs", "password": password("obs")})
    h = {"Authorization": f"Bearer {r.json()['access_token']}"}
    with api.c.websocket_connect(WS, headers=h) as ws:
        ws.receive_json()
        assert api.c.post("/api/v1/auth/logout", headers=h).status_code in (200, 204)
        assert api.c.get("/api/v1/state", headers=h).status_code == 401
        ws.send_text(_stop(1))
        ans = _answer(ws)
    assert ans["type"] == "stop_ack" and ans["latched"] is True, ans
    assert api.state()["stop_latched"]
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    assert api.post("cli", "/reset").status_code == 200


def test_a_burst_of_stops_is_executed_not_dropped(api: Api) -> None:
    """Twenty STOPs at once on one socket: each is executed, or coalesced into the one
    after the STOP being executed (idempotent), so the newest is always answered and
    on record; the rest are not queued without bound."""
    top = _top(api)
    with api.c.websocket_connect(WS, headers=api.headers("svc")) as ws:
        for n in range(1, 21):
            ws.send_text(_stop(n))
        seqs = []
        while not seqs or seqs[-1] != 20:
            ans = _answer(ws)
            assert ans["type"] == "stop_ack", ans
            seqs.append(ans["seq"])
    assert seqs[0] == 1 and seqs == sorted(seqs) and len(seqs) <= 20, seqs
    api.wait(lambda s: len(_rows(api, top)) == len(seqs))
    assert all(r["status"] == 200 and r["user"] == "svc" for r in _rows(api, top))
    assert api.post("svc", "/control/acquire", {}).status_code == 200
    assert api.post("svc", "/reset").status_code == 200


def test_a_stop_with_more_than_its_type_is_refused_and_stops_nothing(api: Api) -> None:
    top = _top(api)
    with api.c.websocket_connect(WS, headers=api.headers("cli")) as ws:
        ws.send_text(_stop(3, user="adm"))
        ans = _answer(ws)
        ws.send_text(json.dumps({"type": "stop", "seq": -1}))
        bad_seq = _answer(ws)
    assert ans["type"] == "stop_refused" and ans["status"] == 422, ans
    assert ans["detail"]["code"] == "invalid" and "user" in ans["detail"]["message"], ans
    assert bad_seq["type"] == "stop_refused" and "seq" in bad_seq["detail"]["message"], bad_seq
    assert not api.state()["stop_latched"]
    api.wait(lambda s: len(_rows(api, top)) >= 1)
    assert all(r["status"] == 422 for r in _rows(api, top)), _rows(api, top)


def test_a_stop_on_the_socket_that_cannot_be_audited_stops_and_says_so(api: Api) -> None:
    """The audit trail refuses writes: the STOP is executed and answered all the same,
    and an alarm in words says it is not yet on record; its row is written late."""
    db = api.app.state.db
    db.fail_audit_writes = True
    try:
        with api.c.websocket_connect(WS, headers=api.headers("obs")) as ws:
            ws.send_text(_stop(2))
            ans = _answer(ws)
        assert ans["type"] == "stop_ack" and ans["latched"] is True, ans
        s = api.wait(lambda s: any("not yet recorded" in a for a in s["alarms"]))
        assert any("STOP by obs executed" in a for a in s["alarms"]), s["alarms"]
    finally:
        db.fail_audit_writes = False
    time.sleep(0.1)
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    assert api.post("cli", "/reset").status_code == 200


def test_a_stop_on_the_socket_is_on_record_when_the_socket_closes_before_its_row(
    api: Api,
) -> None:
    """Review: the row of a socket's STOP waited on the socket's task, which its close
    cancelled (a reload, a tab closed): with the disk slow the STOP was executed and
    never on record, and a second STOP waited behind the first one's row.  Now the rows
    are written on tasks of their own: a second STOP is answered while the disk still
    hangs, and both rows are written once it answers, after the socket closed."""
    db = api.app.state.db
    top = _top(api)
    release, disk = disk_hangs(db)
    try:
        with api.c.websocket_connect(WS, headers=api.headers("obs")) as ws:
            ws.send_text(_stop(1))
            assert _answer(ws)["type"] == "stop_ack"
            t0 = time.monotonic()
            ws.send_text(_stop(2))
            second = _answer(ws)
            second_s = time.monotonic() - t0
        time.sleep(0.5)  # the socket closed; the disk hangs on
        assert not _rows(api, top)
    finally:
        release.set()
        disk.join()
    assert second["type"] == "stop_ack" and second["seq"] == 2, second
    assert second_s < 1.0, second_s  # not behind the first one's row
    api.wait(lambda s: len(_rows(api, top)) == 2, timeout_s=5.0)
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    assert api.post("cli", "/reset").status_code == 200


def test_stop_rows_past_the_cap_are_counted_and_alarmed(api: Api, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """With the disk hanging and STOP rows waiting at the cap (MAX_STOP_ROWS, 1000; 2
    here: the socket's STOP task and one row), a further STOP is executed and answered,
    its row counted, an alarm says a STOP is not on record, and the next row names the
    count."""
    import app.routes.state as state_mod

    monkeypatch.setattr(state_mod, "MAX_STOP_ROWS", 2)
    db = api.app.state.db
    top = _top(api)
    release, disk = disk_hangs(db)
    try:
        with api.c.websocket_connect(WS, headers=api.headers("obs")) as ws:
            for n in (1, 2):
                ws.send_text(_stop(n))
                assert _answer(ws)["type"] == "stop_ack"
        s = api.wait(lambda s: any("not yet recorded" in a for a in s["alarms"]))
        assert any("STOP by obs executed" in a for a in s["alarms"]), s["alarms"]
    finally:
        release.set()
        disk.join()
    api.wait(lambda s: len(_rows(api, top)) == 1, timeout_s=5.0)
    monkeypatch.setattr(state_mod, "MAX_STOP_ROWS", 1000)
    with api.c.websocket_connect(WS, headers=api.headers("obs")) as ws:
        ws.send_text(_stop(3))
        assert _answer(ws)["type"] == "stop_ack"
    api.wait(lambda s: len(_rows(api, top)) == 2, timeout_s=5.0)
    newest = _rows(api, top)[0]
    assert newest["params"] == {"stops_not_audited_before": 1}, newest
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    assert api.post("cli", "/reset").status_code == 200
