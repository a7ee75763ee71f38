"""Hypothesis on ``WS /api/v1/telemetry``: arbitrary text, bytes and JSON sent by an
authenticated client to a real server (fake twin).  The socket's commands are the
lease's heartbeat, ``{"type": "heartbeat"}`` with at most an integer ``seq``, and STOP
(the same form; never sent here, it would stop): a message of either type with anything
more is refused on the socket (422), and whatever else arrives is discarded.
So no message may be an error on the server, end the stream, or change the machine (no
command accepted but a heartbeat: mode, lease, target stay as they were, and the audit
trail has nothing but the lease's own rows and refused heartbeats).

``MNS_FUZZ_EXAMPLES`` sets the number of messages (default 40; ``make fuzz`` 1000).
"""

from __future__ import annotations

import collections
import json
import os
import time

import httpx
import pytest
from conftest import Server, make_settings, password, seed_users
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from websockets.sync.client import connect

EXAMPLES = int(os.environ.get("MNS_FUZZ_EXAMPLES", "40"))

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=50),
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=20), kids),
    max_leaves=20,
)
commands = st.fixed_dictionaries(
    {
        "type": st.sampled_from(["heartbeat", "stop", "target", "jog", "reset", "acquire"]),
        "direction": st.lists(st.floats(), min_size=0, max_size=4),
        "user": st.sampled_from(["cli", "adm", "svc"]),
    }
)
heartbeats = st.one_of(
    st.just({"type": "heartbeat"}),
    st.fixed_dictionaries({"type": st.just("heartbeat"), "seq": json_values}),
    st.fixed_dictionaries(
        {"type": st.just("heartbeat")}, optional={"seq": st.integers(), "x": json_values}
    ),
)
messages = st.one_of(
    st.text(max_size=2000),
    st.binary(max_size=4000),
    json_values.map(lambda v: json.dumps(v, allow_nan=True)),
    commands.map(json.dumps),
    heartbeats.map(json.dumps),
)


@pytest.fixture(scope="module")
def ws_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("wsfuzz") / "data"
    seed_users(make_settings(d))
    srv = Server(d).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def tokens(ws_server) -> dict[str, str]:
    out = {}
    for u in ("obs", "cli", "adm"):
        r = httpx.post(
            ws_server.url + "/api/v1/auth/token", data={"username": u, "password": password(u)}
        )
        out[u] = r.json()["access_token"]
    return out


def _audit_top(srv, tokens) -> tuple[int, dict]:
    r = httpx.get(
        srv.url + "/api/v1/audit",
        params={"limit": 1},
        headers={"Authorization": f"Bearer {tokens['adm']}"},
    )
    row = r.json()["items"][0]
    return row["id"], row


def _command_kind(msg: str | bytes) -> tuple[str, str] | None:
    """What the server takes ``msg`` for (app/routes/state.py): (type, "exact"), a
    heartbeat or a STOP (its type, and at most an integer seq from 0 to 2**53); (type,
    "more"), one it refuses (other keys, another seq); None, neither (bytes, over 256
    characters, not a JSON object of either type)."""
    if not isinstance(msg, str) or len(msg) > 256:
        return None
    try:
        data = json.loads(msg)
    except ValueError:
        return None
    if not isinstance(data, dict) or data.get("type") not in ("heartbeat", "stop"):
        return None
    seq = data.get("seq", 0)
    seq_ok = isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq < 2**53
    return str(data["type"]), "exact" if set(data) <= {"type", "seq"} and seq_ok else "more"


#: the socket's answers to commands (the rest of what it sends is states)
ANSWERS = ("heartbeat_ack", "heartbeat_refused", "stop_ack", "stop_refused")


def test_arbitrary_messages_are_discarded(ws_server, tokens) -> None:
    url = ws_server.url.replace("http", "ws") + "/api/v1/telemetry"
    h = {"Authorization": f"Bearer {tokens['cli']}"}
    # the clinician is in control: a message that acted as a command could move something
    assert httpx.post(ws_server.url + "/api/v1/control/acquire", headers=h).status_code == 200
    audit0, _ = _audit_top(ws_server, tokens)
    sent = {"exact": 0, "more": 0}
    answers: list[dict] = []
    with connect(url, additional_headers=h, open_timeout=10, max_size=2**24) as ws:
        first = json.loads(ws.recv(timeout=10))

        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            derandomize=True,
            suppress_health_check=list(HealthCheck),
        )
        @given(msg=messages)
        def send_one(msg) -> None:
            kind = _command_kind(msg)
            # a real STOP would stop (what it must do: tests/app/test_ws_stop.py), and this
            # test asserts that nothing here changes the machine
            assume(kind != ("stop", "exact"))
            ws.send(msg)
            if kind:
                sent[kind[1]] += 1
            # every message that has come, read (states come at 50 Hz: a client that reads
            # one per example falls behind, its queue fills, its keepalive pong is not read
            # and the connection is closed 20 s later, as a 1000-example run found), and at
            # least one state after this message: the stream goes on
            states = 0
            while True:
                try:
                    s = json.loads(ws.recv(timeout=0 if states else 10))
                except TimeoutError:
                    break
                if s.get("type") in ANSWERS:
                    answers.append(s)  # to this or an earlier message: they answer as they go
                    continue
                states += 1
                assert s["mode"] == first["mode"] and s["target"] is None
                assert not s["stop_latched"]
                assert s["lease"] is None or s["lease"]["holder"] == "cli"
            assert states >= 1
            hb = httpx.post(ws_server.url + "/api/v1/control/heartbeat", headers=h)
            if hb.status_code == 409:  # lapsed while hypothesis was generating: take it again
                httpx.post(ws_server.url + "/api/v1/control/acquire", headers=h)

        send_one()
        # the answers still on their way (a refusal waits up to 0.5 s for its audit row)
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            s = json.loads(ws.recv(timeout=10))
            if s.get("type") in ANSWERS:
                answers.append(s)
            else:
                assert s["mode"] == first["mode"] and not s["stop_latched"]
    # a heartbeat or STOP with more than its type is refused 422 (those that come while
    # one is being refused are not answered), an exact heartbeat acknowledged (or refused
    # 409 once the lease lapsed between examples); nothing else is answered
    assert not [a for a in answers if a["type"] == "stop_ack"], answers
    status = collections.Counter(a.get("status", 200) for a in answers)
    assert set(status) <= {200, 409, 422}, answers
    assert min(1, sent["more"]) <= status[422] <= sent["more"], (status, sent)
    assert min(1, sent["exact"]) <= status[200] + status[409] <= sent["exact"], (status, sent)
    rows = httpx.get(
        ws_server.url + "/api/v1/audit",
        params={"limit": 1000},
        headers={"Authorization": f"Bearer {tokens['adm']}"},
    ).json()["items"]
    new = [r for r in rows if r["id"] > audit0]
    # no command but ours was audited, so none ran; the lease may lapse between examples
    # (the heartbeats here follow the messages): the supervisor records it, we retake it
    ours = {
        "lease_lost",
        "POST /control/acquire",
        "POST /control/heartbeat",
        "WS /telemetry heartbeat",
    }
    # and the STOPs refused for their keys
    new = [r for r in new if not (r["action"] == "WS /telemetry stop" and r["status"] == 422)]
    assert all(r["action"] in ours for r in new), [r for r in new if r["action"] not in ours]
    log = ws_server.log.read_text()
    assert "Traceback" not in log and "Exception in ASGI" not in log, log[-3000:]
