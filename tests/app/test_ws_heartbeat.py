"""The lease's heartbeats over ``WS /api/v1/telemetry`` (fake twin): they keep the lease
as ``POST /control/heartbeat`` does, are checked as it is (the login at each one, the
role, the lease bound to the login), their refusals answered on the socket and audited,
and a socket that stops sending them loses the lease like any silent client.

Timings of the lease are the supervisor's, in simulated time (``heartbeat_age_s``).
"""

from __future__ import annotations

import asyncio
import json
import time

from conftest import ORIGIN, Api, keep_sending, password
from starlette.testclient import WebSocketTestSession

WS = "/api/v1/telemetry"
HEARTBEAT_TIMEOUT_S = 0.5  # configs/suite.toml [safety] heartbeat_timeout_s
HEARTBEAT = json.dumps({"type": "heartbeat"})
ANSWERS = ("heartbeat_ack", "heartbeat_refused")


def _answer(ws: WebSocketTestSession, max_messages: int = 500) -> dict:
    """The socket's next answer to a heartbeat, skipping the states (50 Hz: 10 s)."""
    for _ in range(max_messages):
        msg = ws.receive_json()
        if msg.get("type") in ANSWERS:
            return msg
        assert "mode" in msg, msg  # anything else is a state
    raise AssertionError(f"no answer to a heartbeat in {max_messages} messages")


def _beat(ws: WebSocketTestSession, msg: str = HEARTBEAT) -> dict:
    ws.send_text(msg)
    return _answer(ws)


def _answers_until(
    ws: WebSocketTestSession, seq: int | None = None, quiet_s: float = 1.0
) -> list[dict]:
    """The answers read until the one to heartbeat ``seq`` (with ``seq``), or until
    ``quiet_s`` of states without an answer: those a refusal's audit row held back
    included, so none is left unread."""
    got: list[dict] = []
    last = time.monotonic()
    while time.monotonic() - last < (30.0 if seq is not None else quiet_s):
        msg = ws.receive_json()
        if msg.get("type") in ANSWERS:
            got.append(msg)
            last = time.monotonic()
            if seq is not None and msg.get("seq") == seq:
                return got
    assert seq is None, f"no answer to heartbeat {seq}: {got}"
    return got


def _seq(n: int) -> str:
    return json.dumps({"type": "heartbeat", "seq": n})


def _http_heartbeats(api: Api, user: str):  # type: ignore[no-untyped-def]
    """``user``'s lease kept by HTTP heartbeats while the block runs."""
    return keep_sending(lambda: api.post(user, "/control/heartbeat"))


def _login(api: Api, name: str) -> dict[str, str]:
    """A login of its own (a bearer token), as a second script or tab would have."""
    r = api.c.post("/api/v1/auth/token", data={"username": name, "password": password(name)})
    assert r.status_code == 200, r.text
    return {"Authorization": f"Bearer {r.json()['access_token']}"}


def test_heartbeats_over_the_socket_keep_the_lease_and_silence_loses_it(api: Api) -> None:
    """Four lease timeouts of heartbeats over the socket alone keep the lease; then
    silence: the supervisor frees it one timeout after the last, as for HTTP heartbeats.
    Accepted heartbeats are not audited (a keep-alive, as over HTTP)."""
    h = api.headers("cli")
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    top = max((r["id"] for r in api.audit()), default=0)
    with api.c.websocket_connect(WS, headers=h) as ws:
        ages = []
        t_end = time.monotonic() + 4 * HEARTBEAT_TIMEOUT_S
        while time.monotonic() < t_end:
            ack = _beat(ws)
            assert ack["type"] == "heartbeat_ack", ack
            assert ack["lease"]["holder"] == "cli"
            ages.append(api.state()["lease"]["heartbeat_age_s"])
            time.sleep(0.1)
        assert len(ages) >= 5 and max(ages) < HEARTBEAT_TIMEOUT_S, ages
        s = api.state()
        assert s["lease"]["holder"] == "cli" and not any("lost" in a for a in s["alarms"])
        # silence on an open socket: the lease lapses
        s = api.wait(lambda st: st["lease"] is None, timeout_s=5.0)
        assert any("lease of cli lost" in a for a in s["alarms"]), s["alarms"]
    new = [r for r in api.audit() if r["id"] > top]
    assert [r["action"] for r in new] == ["lease_lost"], new


def test_a_socket_heartbeat_is_refused_as_the_post_would_be_and_audited(api: Api) -> None:
    """Each refusal names its reason with the POST's status and code: an observer (403),
    a user not in control (409), a second login of the holder (409: the lease is bound
    to the login), a message with more than its type (422, the key named); each is an
    audit row under the socket's user, and none touches the lease."""
    assert api.post("cli", "/control/acquire", {}).status_code == 200
    top = max((r["id"] for r in api.audit()), default=0)
    cases = [
        (api.headers("obs"), HEARTBEAT, 403, "forbidden", "observer"),
        (api.headers("svc"), HEARTBEAT, 409, "lease_required", "cli is in control"),
        (_login(api, "cli"), HEARTBEAT, 409, "lease_required", "another login"),
        (api.headers("cli"), json.dumps({"type": "heartbeat", "user": "x"}), 422, "invalid", "us"),
    ]
    with _http_heartbeats(api, "cli"):
        for headers, msg, status, code, words in cases:
            with api.c.websocket_connect(WS, headers=headers) as ws:
                ans = _beat(ws, msg)
            assert ans["type"] == "heartbeat_refused", (msg, ans)
            assert ans["status"] == status and ans["detail"]["code"] == code, ans
            assert words in ans["detail"]["message"], ans
            assert api.state()["lease"]["holder"] == "cli"
    rows = [r for r in api.audit(action="WS /telemetry heartbeat") if r["id"] > top]
    got = sorted((r["user"], r["status"]) for r in rows)
    assert got == [("cli", 409), ("cli", 422), ("obs", 403), ("svc", 409)], rows
    assert all(r["result"].startswith("refused:") for r in rows), rows


def test_a_socket_heartbeat_checks_the_login_each_time(api: Api) -> None:
    """The login is checked at every heartbeat, not only when the socket opened: a
    logged-out login's next heartbeat is refused 401 at once (the socket itself closes at
    its next login check, up to 2 s later), and the lease lapses."""
    mine = _login(api, "cli")
    assert api.c.post("/api/v1/control/acquire", json={}, headers=mine).status_code == 200
    with api.c.websocket_connect(WS, headers=mine) as ws:
        assert _beat(ws)["type"] == "heartbeat_ack"
        assert api.c.post("/api/v1/auth/logout", headers=mine).status_code == 204
        ans = _beat(ws)
        assert ans["type"] == "heartbeat_refused" and ans["status"] == 401, ans
        assert ans["detail"]["code"] == "login_ended", ans
    api.wait(lambda st: st["lease"] is None, timeout_s=5.0)


def test_a_burst_of_heartbeats_is_answered_not_queued(api: Api, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """One heartbeat per socket is checked at a time and those arriving meanwhile count
    as one more, answered with the latest seq: with each check taking 50 ms, 200 sent at
    once are never two checks at once and get a few answers, the stream of states going
    on; a burst of refused ones is at most one audit row a second, every refusal counted
    in a row (the last ones in the row written when the socket closes)."""
    worker = api.app.state.worker
    real_call, running, most = worker.call, [0], [0]

    async def slow_call(kind, payload, **kw):  # type: ignore[no-untyped-def]
        if kind != "heartbeat":
            return await real_call(kind, payload, **kw)
        running[0] += 1
        most[0] = max(most[0], running[0])
        try:
            await asyncio.sleep(0.05)
            return await real_call(kind, payload, **kw)
        finally:
            running[0] -= 1

    assert api.post("cli", "/control/acquire", {}).status_code == 200
    monkeypatch.setattr(worker, "call", slow_call)
    with api.c.websocket_connect(WS, headers=api.headers("cli")) as ws:
        t0 = time.monotonic()
        for n in range(1, 201):
            ws.send_text(_seq(n))
        sent_s = time.monotonic() - t0
        got = _answers_until(ws, seq=200)  # the burst's last heartbeat counted in one
        assert most[0] == 1, most
        assert 1 <= len(got) <= 2 + sent_s / 0.05, (len(got), sent_s)
        assert all(a["type"] == "heartbeat_ack" for a in got), got
        assert [a["seq"] for a in got] == sorted(a["seq"] for a in got), got
        ack = _beat(ws, _seq(201))
        assert ack["type"] == "heartbeat_ack" and ack["seq"] == 201, ack
    monkeypatch.setattr(worker, "call", real_call)
    top = max((r["id"] for r in api.audit()), default=0)
    refused = 0
    with api.c.websocket_connect(WS, headers=api.headers("obs")) as ws:
        t0 = time.monotonic()
        n = 0
        for _ in range(3):
            for _ in range(20):
                n += 1
                ws.send_text(_seq(n))
            refused += len(_answers_until(ws, seq=n))
            time.sleep(0.3)
        time.sleep(1.1)  # past the row's period: the next refusal's row counts the rest
        for _ in range(4):  # the first written, the next three counted in the close's row
            n += 1
            ws.send_text(_seq(n))
            refused += len(_answers_until(ws, seq=n))
        refused += len(_answers_until(ws, quiet_s=1.0))  # none should be left
        spent_s = time.monotonic() - t0

    def on_record() -> tuple[list[dict], int]:
        """The rows, and the refusals they account for: one each, and those counted."""
        rows = [r for r in api.audit(action="WS /telemetry heartbeat") if r["id"] > top]
        n = sum(r["params"].get("refused_heartbeats_not_audited_before", 0) for r in rows)
        return rows, n + sum("socket closed" not in r["result"] for r in rows)

    t_end = time.monotonic() + 5.0
    while (got_rows := on_record())[1] < refused and time.monotonic() < t_end:
        time.sleep(0.05)  # the close's row is written after the socket has gone
    rows, accounted = got_rows
    assert accounted == refused, (rows, refused)
    assert 3 <= len(rows) <= 2 + spent_s / 1.0, (len(rows), spent_s)
    closing = rows[0]  # newest first
    assert closing["status"] == 403 and "socket closed" in closing["result"], closing


def test_a_browser_socket_heartbeat_needs_no_csrf_token_but_its_origin(api: Api) -> None:
    """A browser's socket is authenticated by its session cookie and its Origin, checked
    before the socket is accepted (a foreign page cannot open it: test_telemetry.py), so
    its heartbeats need no CSRF header, as they could not carry one."""
    r = api.c.post("/api/v1/auth/login", json={"username": "cli", "password": password("cli")})
    assert r.status_code == 200
    csrf = r.json().get("csrf_token") or api.c.cookies.get("mns_csrf")
    r = api.c.post("/api/v1/control/acquire", json={}, headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200, r.text
    with api.c.websocket_connect(WS, headers={"Origin": ORIGIN}) as ws:
        ans = _beat(ws)
    assert ans["type"] == "heartbeat_ack" and ans["lease"]["holder"] == "cli", ans


def test_a_heartbeat_is_stamped_with_when_it_came_not_after_its_login_check(api: Api) -> None:
    """Safety review: a heartbeat was stamped when the web process handed it to the loop,
    after its login's check, which a slow user table holds up to 0.5 s: a page that froze
    right after sending one kept the lease (and the motion) that much longer.  Now it is
    stamped when it came, over HTTP and over the socket alike: with reads held 0.3 s,
    its answer's heartbeat_age_s is the 0.3 s it waited, not about 0."""
    db = api.app.state.db
    with api.c.websocket_connect(WS, headers=api.headers("cli")) as ws:
        ws.receive_json()  # a state: the socket is up (its own login check is done)
        assert api.post("cli", "/control/acquire", {}).status_code == 200
        db.hold_reads(0.3)
        r = api.post("cli", "/control/heartbeat")
        assert r.status_code == 200, r.text
        age = r.json()["lease"]["heartbeat_age_s"]
        assert 0.2 <= age < HEARTBEAT_TIMEOUT_S, age
        fresh = api.post("cli", "/control/heartbeat").json()["lease"]["heartbeat_age_s"]
        assert fresh < 0.1, fresh  # reads not held: stamped about when handed over
        db.hold_reads(0.3)
        ack = _beat(ws)
    assert ack["type"] == "heartbeat_ack", ack
    assert 0.2 <= ack["lease"]["heartbeat_age_s"] < HEARTBEAT_TIMEOUT_S, ack
