"""``WS /telemetry``: login and Origin checked before accepting; >= 30 Hz of state."""

from __future__ import annotations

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
