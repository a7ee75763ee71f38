"""``WS /telemetry``: login and Origin checked before accepting; >= 30 Hz of state."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time

import pytest
from conftest import ORIGIN, Api, password
from starlette.websockets import WebSocketDisconnect

WS = "/api/v1/telemetry"


def _login_cookie(api: Api) -> None:
    r = api.c.post("/api/v1/auth/login", json={"username": "obs", "password": password("obs")})
    assert r.status_code == 200


def test_cookie_and_own_origin_get_state_at_30_hz_or_more(api: Api) -> None:
    _login_cookie(api)
    times = []
    with api.c.websocket_connect(WS, headers={"Origin": ORIGIN}) as ws:
        for _ in range(40):
            s = ws.receive_json()
            times.append(s["time_s"])
            assert {"mode", "joints", "lease", "alarms", "field_T"} <= set(s)
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    # in simulated time: no gap between successive states longer than 1/30 s
    assert max(gaps) <= 1 / 30 + 1e-9, max(gaps)
    assert times[-1] > times[0]


@pytest.mark.parametrize("origin", ["http://evil.example", "null", "http://testserver.evil"])
def test_foreign_origin_is_refused_even_with_a_valid_cookie(api: Api, origin: str) -> None:
    _login_cookie(api)
    with pytest.raises(WebSocketDisconnect) as e:
        with api.c.websocket_connect(WS, headers={"Origin": origin}) as ws:
            ws.receive_json()
    assert e.value.code == 1008


def test_no_login_is_refused(api: Api) -> None:
    with pytest.raises(WebSocketDisconnect):
        with api.c.websocket_connect(WS, headers={"Origin": ORIGIN}) as ws:
            ws.receive_json()
    with pytest.raises(WebSocketDisconnect):
        with api.c.websocket_connect(WS, headers={"Authorization": "Bearer junk"}) as ws:
            ws.receive_json()


def test_scripts_use_a_bearer_token_without_origin(api: Api) -> None:
    with api.c.websocket_connect(WS, headers=api.headers("svc")) as ws:
        assert ws.receive_json()["mode"] in ("stopped", "ready")
    # a cookie without any Origin is not a browser we can check: refused
    _login_cookie(api)
    with pytest.raises(WebSocketDisconnect):
        with api.c.websocket_connect(WS) as ws:
            ws.receive_json()


# ---- the channel's backlog: a reader held up for a moment skips no state ------------------
class _HeldPipe:
    """A pipe end whose ``send`` blocks while ``held`` is clear (a reader behind)."""

    def __init__(self) -> None:
        self.sent: list = []
        self.held = threading.Event()
        self.entered = threading.Event()

    def send(self, msg) -> None:
        self.entered.set()
        assert self.held.wait(10)
        self.sent.append(msg)


def _drained(pipe: _HeldPipe, n: int) -> list:
    t_end = time.monotonic() + 10
    while len(pipe.sent) < n and time.monotonic() < t_end:
        time.sleep(0.005)
    return pipe.sent


def test_the_outbox_sends_the_states_a_held_up_reader_missed_in_order() -> None:
    from app.worker import STATE_BACKLOG, Outbox

    pipe = _HeldPipe()
    box = Outbox(pipe)  # type: ignore[arg-type]
    try:
        box.state(("state", 0))
        assert pipe.entered.wait(5)  # the sender holds state 0, blocked in send
        for i in range(1, STATE_BACKLOG + 1):
            box.state(("state", i))
        box.reply(("state", "reply"), ("ack", 1))
        box.state(("state", STATE_BACKLOG + 1))
        pipe.held.set()
        got = _drained(pipe, STATE_BACKLOG + 4)
        assert got == [("state", i) for i in range(STATE_BACKLOG + 1)] + [
            ("state", "reply"), ("ack", 1), ("state", STATE_BACKLOG + 1)]  # fmt: skip
        # further behind than the backlog: the oldest unsent ones go, the order stays
        pipe.held.clear()
        pipe.entered.clear()
        box.state(("state", "a"))
        assert pipe.entered.wait(5)
        for i in range(10):
            box.state(("state", 100 + i))
        n0 = len(pipe.sent)
        pipe.held.set()
        got = _drained(pipe, n0 + 1 + STATE_BACKLOG)[n0:]
        assert got == [("state", "a")] + [("state", 110 - STATE_BACKLOG + i)
                                          for i in range(STATE_BACKLOG)]  # fmt: skip
    finally:
        pipe.held.set()
        box.close()


def test_the_state_hub_encodes_each_state_once_for_all_clients(monkeypatch) -> None:
    """Twenty clients at 50 Hz encoded the same state a thousand times a second: the
    text is made once per state, the same that Starlette's send_json would write, and
    kept no longer than the state itself."""
    import json

    from app import worker
    from app.worker import STATE_BACKLOG, StateHub

    calls = []
    real = json.dumps
    monkeypatch.setattr(worker.json, "dumps", lambda *a, **k: calls.append(1) or real(*a, **k))

    async def scenario() -> None:
        hub = StateHub()
        hub.attach(asyncio.get_running_loop())
        snap = {"time_s": 1.5, "mode": "ready", "alarms": ["é"], "x": [float("nan")]}
        hub._publish(snap)
        texts = [await hub.next_text(-1) for _ in range(20)]
        assert len(calls) == 1 and all(t is texts[0][0] for t, _ in texts)
        assert texts[0][0] == real(snap, separators=(",", ":"), ensure_ascii=False)
        for i in range(3 * STATE_BACKLOG):
            hub._publish({"time_s": i})
            await hub.next_text(hub.version - 1)
        assert len(hub._texts) <= STATE_BACKLOG

    asyncio.run(scenario())


def test_the_state_hub_gives_a_late_sender_the_next_state_or_else_the_latest() -> None:
    from app.worker import STATE_BACKLOG, StateHub

    async def scenario() -> None:
        hub = StateHub()
        hub.attach(asyncio.get_running_loop())
        for i in range(3):
            hub._publish({"time_s": i})
        snap, v = await hub.next(-1)  # a new client: the latest
        assert snap == {"time_s": 2} and v == 3
        for i in range(3, 3 + STATE_BACKLOG):
            hub._publish({"time_s": i})  # the sender held up for STATE_BACKLOG states
        seen = []
        for _ in range(STATE_BACKLOG):
            snap, v = await hub.next(v)
            seen.append(snap["time_s"])
        assert seen == list(range(3, 3 + STATE_BACKLOG))  # each in order, none skipped
        for i in range(10):
            hub._publish({"time_s": 100 + i})  # further behind: jump to the latest
        snap, v = await hub.next(v)
        assert snap == {"time_s": 109} and v == hub.version
        t0 = time.monotonic()
        snap, v2 = await hub.next(v, timeout_s=0.05)  # nothing new: the latest again
        assert snap == {"time_s": 109} and v2 == v and time.monotonic() - t0 >= 0.04

    asyncio.run(scenario())


def test_one_user_cannot_open_telemetry_sockets_without_bound(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Past MAX_SOCKETS_PER_USER open sockets of one user the next is refused (1013
    "busy"); another user still gets in, and a closed socket frees its place."""
    from app.routes import state

    monkeypatch.setattr(state, "MAX_SOCKETS_PER_USER", 3)
    h = {"Origin": ORIGIN, **api.headers("obs")}
    with contextlib.ExitStack() as stack:
        socks = [stack.enter_context(api.c.websocket_connect(WS, headers=h)) for _ in range(3)]
        for s in socks:
            assert "mode" in s.receive_json()
        with pytest.raises(WebSocketDisconnect) as refused:
            with api.c.websocket_connect(WS, headers=h) as ws:
                ws.receive_json()
        assert refused.value.code == 1013
        other = {"Origin": ORIGIN, **api.headers("cli")}
        with api.c.websocket_connect(WS, headers=other) as ws:
            assert "mode" in ws.receive_json()
        socks[0].close()
        t_end = time.monotonic() + 5.0
        while api.app.state.telemetry_sockets["obs"] >= 3 and time.monotonic() < t_end:
            time.sleep(0.02)
        with api.c.websocket_connect(WS, headers=h) as ws:
            assert "mode" in ws.receive_json()


def test_the_server_bounds_its_telemetry_sockets_in_all(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    from app.routes import state

    monkeypatch.setattr(state, "MAX_SOCKETS", 2)
    with contextlib.ExitStack() as stack:
        for user in ("obs", "cli"):
            h = {"Origin": ORIGIN, **api.headers(user)}
            stack.enter_context(api.c.websocket_connect(WS, headers=h)).receive_json()
        with pytest.raises(WebSocketDisconnect) as refused:
            h = {"Origin": ORIGIN, **api.headers("svc")}
            with api.c.websocket_connect(WS, headers=h) as ws:
                ws.receive_json()
        assert refused.value.code == 1013
