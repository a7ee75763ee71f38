"""The 3D scene on an origin of its own (app/scene_origin.py), on a real ``mns serve``.

The console page frames the scene from another port of its host, so that the scene's
work runs outside the page's thread (the measurement is in the module's docstring; the
browser-level check is tests/browser/test_pages.py::test_a_scene_reload_*).  Here: the
scene origin asks the same login as the console, frames only into the console, serves
nothing but the scene, and the WebSocket checks the Origin.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from pathlib import Path

import httpx
import msgspec
import pytest
import viser
import websockets
from conftest import FAKE, Server, keep_sending, make_settings, password, seed_users
from websockets.asyncio.client import connect


@pytest.fixture(scope="module")
def srv(tmp_path_factory) -> Server:  # type: ignore[misc]
    d = tmp_path_factory.mktemp("scene_origin") / "data"
    seed_users(make_settings(d))
    s = Server(d, FAKE).start()
    yield s
    s.stop()


def _session(srv: Server, host: str = "127.0.0.1", scene: bool = True) -> tuple[httpx.Client, int]:
    """A browser-like login (the session cookie) and the scene's port from /ui/config."""
    c = httpx.Client(base_url=f"http://{host}:{srv.port}", timeout=20)
    r = c.post("/api/v1/auth/login", json={"username": "cli", "password": password("cli")})
    assert r.status_code == 200, r.text
    port = c.get("/api/v1/ui/config").json()["scene_port"]
    if scene:
        assert isinstance(port, int) and port not in (0, srv.port), port
    return c, port


def test_the_scene_asks_the_console_login_and_frames_only_into_the_console(srv: Server) -> None:
    c, port = _session(srv)
    scene = f"http://127.0.0.1:{port}"
    framing = "frame-ancestors http://127.0.0.1:* https://127.0.0.1:*"
    # no cookie: nothing of the scene, and no login page of its own to send one to; the
    # refusal asks for the agent cluster of its own too (a browser keeps an origin's
    # first choice for the tab's life)
    for path in ("/viser/", "/viser/index.html", "/viser/assets/x.js", "/nothing"):
        r = httpx.get(scene + path, timeout=20)
        assert r.status_code in (401, 404), (path, r.status_code)
        assert r.headers["origin-agent-cluster"] == "?1", path
        assert r.headers["content-security-policy"] == framing, path
    r = httpx.get(scene + "/viser/", timeout=20)
    assert r.status_code == 401 and "Log in to the console" in r.text
    # the console's cookie (cookies do not carry ports): the scene, framed by the console
    r = httpx.get(scene + "/viser/", cookies=dict(c.cookies), timeout=20)
    assert r.status_code == 200, r.text[:200]
    assert "<html" in r.text.lower()
    assert r.headers["content-security-policy"] == framing
    assert r.headers["origin-agent-cluster"] == "?1"
    assert "x-frame-options" not in r.headers  # SAMEORIGIN would refuse the console
    # the console page may frame it (and nothing else)
    page = c.get("/")
    assert f"frame-src 'self' {scene};" in page.headers["content-security-policy"]
    # on the console's own origin the scene stays framed by that origin only
    r = c.get("/viser/")
    assert r.status_code == 200 and r.headers["x-frame-options"] == "SAMEORIGIN"
    assert "origin-agent-cluster" not in r.headers


def test_the_scene_names_the_host_the_console_was_reached_by(srv: Server) -> None:
    """Opened as http://localhost:PORT, the page frames http://localhost:SCENE, and the
    scene lets that origin frame it (cookies are per host name: 127.0.0.1's do not go)."""
    c, port = _session(srv, host="localhost")
    page = c.get("/")
    assert f"frame-src 'self' http://localhost:{port};" in page.headers["content-security-policy"]
    r = httpx.get(f"http://localhost:{port}/viser/", cookies=dict(c.cookies), timeout=20)
    assert r.status_code == 200
    assert r.headers["content-security-policy"] == (
        "frame-ancestors http://localhost:* https://localhost:*"
    )


def test_a_host_csp_cannot_name_frames_the_scene_from_the_console(srv: Server) -> None:
    """CSP has no syntax for IPv6 literals: reached by one, the console frames /viser/
    from its own origin (the page does the same by its location).  A host that is not
    the server's is not answered at all (app/hosts.py: DNS rebinding)."""
    c, _ = _session(srv)
    h = {"host": f"[::1]:{srv.port}"}
    assert c.get("/api/v1/ui/config", headers=h).json()["scene_port"] is None
    csp = c.get("/", headers=h).headers["content-security-policy"]
    assert "frame-src 'self';" in csp, csp
    assert c.get("/", headers={"host": f"bad_host:{srv.port}"}).status_code == 400


def test_the_console_still_writes_its_access_log(srv: Server) -> None:
    """The scene's listener leaves the console's logging alone (uvicorn's stock config
    with access_log off empties the shared uvicorn.access logger)."""
    c, _ = _session(srv)
    c.get("/api/v1/health?probe=scene-origin-log")
    log = srv.log.read_text()
    assert '"GET /api/v1/health?probe=scene-origin-log HTTP/1.1" 200' in log, log[-2000:]
    # and says where the scene is (a firewall or a proxy needs its port)
    _, port = _session(srv)
    assert f"3D scene on its own origin: port {port} (MNS_SCENE_PORT)" in log, log[-2000:]


def test_the_scene_origin_serves_the_scene_only(srv: Server) -> None:
    c, port = _session(srv)
    scene = f"http://127.0.0.1:{port}"
    bearer = {"Authorization": "Bearer " + srv.token("cli")}
    for path in ("/api/v1/state", "/api/v1/health", "/", "/login", "/docs", "/openapi.json"):
        r = httpx.get(scene + path, headers=bearer, cookies=dict(c.cookies), timeout=20)
        assert r.status_code == 404, (path, r.status_code)
    r = httpx.post(scene + "/api/v1/stop", headers=bearer, json={}, timeout=20)
    assert r.status_code in (404, 405), r.status_code


def _ws(url: str, origin: str, cookie: str | None, protocol: str = "") -> tuple[str, object]:
    """Open the scene's WebSocket as viser's client does (its version's subprotocol);
    ('open', first message), ('closed', close code) or ('refused', HTTP status)."""

    async def go() -> tuple[str, object]:
        headers = {"Cookie": cookie} if cookie else None
        try:
            async with connect(
                url,
                origin=origin,  # type: ignore[arg-type]
                additional_headers=headers,
                subprotocols=[protocol or f"viser-v{viser.__version__}"],  # type: ignore[list-item]
                open_timeout=20,
            ) as ws:
                msg = await asyncio.wait_for(ws.recv(), 20)
                return "open", msg
        except websockets.exceptions.InvalidStatus as exc:
            return "refused", exc.response.status_code
        except websockets.exceptions.ConnectionClosed as exc:
            return "closed", exc.rcvd.code if exc.rcvd else None

    return asyncio.run(go())


def test_the_scene_websocket_checks_the_origin_and_the_login(srv: Server) -> None:
    """The WebSocket opens only from the scene's own origin, with the login."""
    c, port = _session(srv)
    scene = f"http://127.0.0.1:{port}"
    url = f"ws://127.0.0.1:{port}/viser/"
    cookie = "; ".join(f"{k}={v}" for k, v in c.cookies.items())
    kind, what = _ws(url, scene, cookie)
    assert kind == "open" and what, (kind, what)  # viser's first message of the scene
    # another site's page, with the user's cookie: refused
    kind, what = _ws(url, "http://evil.example", cookie)
    assert kind in ("closed", "refused") and what in (1008, 403), (kind, what)
    # the console's own origin and another port of the host: same site, so the browser
    # sends the cookie; refused all the same (only the scene's frame opens it)
    for origin in (f"http://127.0.0.1:{srv.port}", f"http://127.0.0.1:{port + 1}"):
        kind, what = _ws(url, origin, cookie)
        assert kind in ("closed", "refused") and what in (1008, 403), (origin, kind, what)
    # a client of another viser version: viser's own refusal comes through
    kind, what = _ws(url, scene, cookie, "viser-v0.0.0")
    assert (kind, what) == ("closed", 1002), (kind, what)
    # the right Origin without the login: refused
    kind, what = _ws(url, scene, None)
    assert kind in ("closed", "refused") and what in (1008, 403), (kind, what)


def _scene_login(srv: Server, user: str) -> tuple[httpx.Client, str, str, str]:
    """A browser's login of ``user``: its client, the scene socket's URL on the scene's
    own origin, the cookie header, the CSRF token."""
    c = httpx.Client(base_url=f"http://127.0.0.1:{srv.port}", timeout=20)
    r = c.post("/api/v1/auth/login", json={"username": user, "password": password(user)})
    assert r.status_code == 200, r.text
    port = c.get("/api/v1/ui/config").json()["scene_port"]
    cookie = "; ".join(f"{k}={v}" for k, v in c.cookies.items())
    return c, f"ws://127.0.0.1:{port}/viser/", cookie, r.json()["csrf_token"]


def _scene_socket(url: str, cookie: str):  # type: ignore[no-untyped-def]
    """The scene's socket as viser's client in the console's frame opens it."""
    return connect(
        url,
        origin=url.replace("ws://", "http://").removesuffix("/viser/"),  # type: ignore[arg-type]
        additional_headers={"Cookie": cookie},
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        open_timeout=20,
    )


def test_the_scene_websocket_closes_when_its_login_ends(srv: Server) -> None:
    """Review: the scene's socket was checked at connect only, so a logged-out (or
    password-changed) login kept turning the gizmo the console reads."""
    c, url, cookie, csrf = _scene_login(srv, "svc")

    async def go() -> tuple[int | None, str | None, float]:
        async with _scene_socket(url, cookie) as ws:
            await asyncio.wait_for(ws.recv(), 20)
            r = await asyncio.to_thread(
                c.post, "/api/v1/auth/logout", headers={"X-CSRF-Token": csrf}
            )
            assert r.status_code == 204
            t0 = time.monotonic()
            try:
                while time.monotonic() - t0 < 8.0:
                    await asyncio.wait_for(ws.recv(), 8.0)
            except websockets.exceptions.ConnectionClosed as exc:
                rc = exc.rcvd
                return (rc.code if rc else None), (rc.reason if rc else None), time.monotonic() - t0
        return None, None, 8.0

    code, reason, after = asyncio.run(go())
    assert (code, reason) == (1008, "login_ended") and after < 3.0, (code, reason, after)


def test_with_isolation_off_the_scene_is_framed_from_the_console(tmp_path) -> None:
    d = tmp_path / "data"
    seed_users(make_settings(d))
    s = Server(d, FAKE, extra_env={"MNS_SCENE_ISOLATED": "0"}).start()
    try:
        c, port = _session(s, scene=False)
        assert port is None
        assert "frame-src 'self';" in c.get("/").headers["content-security-policy"]
        r = c.get("/viser/")
        assert r.status_code == 200 and r.headers["x-frame-options"] == "SAMEORIGIN"
    finally:
        s.stop()


def test_a_scene_port_in_use_fails_the_start_and_ends_the_worker(tmp_path) -> None:
    """A console whose scene cannot have its port does not start; the live-loop worker it
    had started ends with it (no orphan process holding the last pose)."""
    import socket

    from fastapi.testclient import TestClient

    from app.main import create_app

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        busy = held.getsockname()[1]
        app = create_app(make_settings(tmp_path / "data", scene_port=busy))
        with pytest.raises(
            RuntimeError, match=f"cannot serve the 3D scene on 127.0.0.1 port {busy}"
        ):
            with TestClient(app):
                pass
    pid = app.state.worker.pid
    assert pid is not None
    deadline = time.monotonic() + 10
    while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not Path(f"/proc/{pid}").exists(), f"the worker {pid} outlived the failed start"


def test_the_gizmo_takes_any_finite_non_zero_direction(srv: Server) -> None:
    """Fuzzing found a 500: a direction whose norm overflows (components near 1e250)
    passed the route's check and the scene refused it; it is a direction like any."""
    h = {"Authorization": f"Bearer {srv.token('cli')}"}
    url = srv.url + "/api/v1/scene/choice"
    r = httpx.post(url, json={"direction": [1800.0, 8.5e237, -7.2e252]}, headers=h, timeout=20)
    assert r.status_code == 200, r.text
    for bad in ([0.0, 0.0, 0.0], [1.0, float("inf"), 0.0]):
        r = httpx.post(
            url,
            content=json.dumps({"direction": bad}),
            headers={**h, "Content-Type": "application/json"},
            timeout=20,
        )
        assert r.status_code == 422, (bad, r.text)


def _bearer(srv: Server, user: str) -> dict[str, str]:
    return _auth(srv.token(user))


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@contextlib.contextmanager
def _holding(srv: Server, user: str, login=None):  # type: ignore[no-untyped-def]
    """``user`` holds the lease while the block runs (HTTP heartbeats every 0.1 s on a
    thread: the block may wait longer than the 0.5 s lease on a slow machine), and once
    the console's own state shows it.  The lease is the login's: the user's bearer
    token's, or ``login``'s (a browser's, from :func:`_scene_login`)."""
    if login is None:
        url, h = srv.url + "/api/v1", _bearer(srv, user)

        def post(path: str, **kw):  # type: ignore[no-untyped-def]
            return httpx.post(url + path, headers=h, timeout=20, **kw)

        def get(path: str):  # type: ignore[no-untyped-def]
            return httpx.get(url + path, headers=h, timeout=20)
    else:
        c, csrf = login[0], login[3]

        def post(path: str, **kw):  # type: ignore[no-untyped-def]
            return c.post("/api/v1" + path, headers={"X-CSRF-Token": csrf}, **kw)

        def get(path: str):  # type: ignore[no-untyped-def]
            return c.get("/api/v1" + path)

    assert post("/control/acquire", json={}).is_success
    try:
        with keep_sending(lambda: post("/control/heartbeat")):
            t_end = time.monotonic() + 10
            while (get("/state").json()["lease"] or {}).get("holder") != user:
                assert time.monotonic() < t_end, "the lease never showed in the state"
                time.sleep(0.05)
            yield
    finally:
        post("/control/release")


def test_the_shared_scene_shows_only_the_operators_choice_and_plan(srv: Server) -> None:
    """The scene is one for every page: turning its gizmo to a choice and showing a
    plan's ghost are a clinician's, while the lease is free or theirs.  An observer or a
    service engineer gets 403, a clinician while another holds the lease 409 naming the
    holder, and so does another login of the holder; reading the choice stays open to
    any role."""
    url = srv.url + "/api/v1"
    choice = {"direction": [0.0, 1.0, 0.0]}
    for user in ("obs", "svc", "adm"):
        for path, body in (("/scene/choice", choice), ("/scene/plan", {"plan": None})):
            r = httpx.post(url + path, json=body, headers=_bearer(srv, user), timeout=20)
            assert r.status_code == 403 and r.json()["detail"]["code"] == "forbidden", r.text
    r = httpx.post(url + "/scene/choice", json=choice, headers=_bearer(srv, "cli2"), timeout=20)
    assert r.status_code == 200, r.text  # the lease is free
    with _holding(srv, "cli"):
        for path, body in (("/scene/choice", choice), ("/scene/plan", {"plan": None})):
            r = httpx.post(url + path, json=body, headers=_bearer(srv, "cli2"), timeout=20)
            assert r.status_code == 409, r.text
            assert "cli is in control" in r.json()["detail"]["message"], r.text
            r = httpx.post(url + path, json=body, headers=_bearer(srv, "cli"), timeout=20)
            assert r.status_code == 200, r.text  # the holder's
        # the lease is the login's, not the name's: the same user logged in elsewhere
        again = httpx.post(
            url + "/auth/token", data={"username": "cli", "password": password("cli")}, timeout=20
        ).json()["access_token"]
        for path, body in (("/scene/choice", choice), ("/scene/plan", {"plan": None})):
            r = httpx.post(url + path, json=body, headers=_auth(again), timeout=20)
            assert r.status_code == 409, r.text
            assert "another login of cli is in control" in r.json()["detail"]["message"], r.text
        r = httpx.get(url + "/scene/choice", headers=_bearer(srv, "obs"), timeout=20)
        assert r.status_code == 200, r.text


#: a turn of the scene's gizmo ("/choice", twin/scene.py) as viser's client sends it:
#: its +x (the chosen direction) to +y or to +z
TURN_Y = [0.7071067811865476, 0.0, 0.0, 0.7071067811865476]
TURN_Z = [0.7071067811865476, 0.0, -0.7071067811865476, 0.0]


def _turn_gizmo_as(
    srv: Server, user: str, wxyz: list[float], expect_taken: bool, login=None
) -> int:  # type: ignore[no-untyped-def]
    """Turn the scene's gizmo as ``user``'s scene would (a TransformControlsUpdateMessage
    through the proxy of the scene's own origin, which the console frames), in a new
    browser login or in ``login`` (:func:`_scene_login`'s); the choice's seq after it:
    polled until it grows (``expect_taken``), or else after 1.5 s."""
    c, url, cookie, _ = login or _scene_login(srv, user)
    seq0 = int(c.get("/api/v1/scene/choice").json()["seq"])
    turn = msgspec.msgpack.encode(
        {
            "type": "TransformControlsUpdateMessage",
            "name": "/choice",
            "wxyz": wxyz,
            "position": [0.0, 0.0, 0.0],
            "owner": "",
        }
    )

    async def go() -> int:
        async with _scene_socket(url, cookie) as ws:
            await asyncio.wait_for(ws.recv(), 20)
            await ws.send(turn)
            t_end = time.monotonic() + (20.0 if expect_taken else 1.5)
            seq = seq0
            while time.monotonic() < t_end:
                with contextlib.suppress(TimeoutError):  # keep reading: viser answers
                    await asyncio.wait_for(ws.recv(), 0.1)
                seq = int((await asyncio.to_thread(c.get, "/api/v1/scene/choice")).json()["seq"])
                if expect_taken and seq > seq0:
                    break
            return seq

    return asyncio.run(go())


def test_a_view_only_users_turn_of_the_gizmo_is_dropped_at_the_proxy(srv: Server) -> None:
    """The gizmo is in viser's page, which sends its turns over the scene's socket: the
    proxy drops them for a user who may not steer the shared scene (an observer; a second
    clinician while another holds the lease; the holder's name in another login), so the
    operator's console never reads another client's choice; a clinician's while the
    lease is free, or the holding login's, is the choice."""
    h = _bearer(srv, "obs")
    seq0 = int(httpx.get(srv.url + "/api/v1/scene/choice", headers=h, timeout=20).json()["seq"])
    seq1 = _turn_gizmo_as(srv, "cli", TURN_Y, expect_taken=True)
    assert seq1 > seq0, (seq0, seq1)
    d = httpx.get(srv.url + "/api/v1/scene/choice", headers=h, timeout=20).json()["direction"]
    assert abs(d[1] - 1.0) < 1e-6, d  # the turn's +x to +y
    assert _turn_gizmo_as(srv, "obs", TURN_Z, expect_taken=False) == seq1
    with _holding(srv, "cli"):
        assert _turn_gizmo_as(srv, "cli2", TURN_Z, expect_taken=False) == seq1
        # the lease is the login's: the holder's name in another browser is view-only
        assert _turn_gizmo_as(srv, "cli", TURN_Z, expect_taken=False) == seq1
    mine = _scene_login(srv, "cli")  # a console page's login, its scene in its frame
    with _holding(srv, "cli", login=mine):
        seq2 = _turn_gizmo_as(srv, "cli", TURN_Z, expect_taken=True, login=mine)
    assert seq2 > seq1, (seq1, seq2)
    d = httpx.get(srv.url + "/api/v1/scene/choice", headers=h, timeout=20).json()["direction"]
    assert abs(d[2] - 1.0) < 1e-6, d  # the holder's turn: +x to +z


def _viser_messages(frame: bytes) -> list[dict]:
    """The messages of one frame viser sends a browser (infra._infra's wire format: the
    sizes of the msgpack, zstd-compressed, then the binary buffers)."""
    import zstandard

    size = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + size])
    return list(msgspec.msgpack.decode(inner)["messages"])


def test_a_view_only_users_gizmo_is_turned_back_in_their_browser(srv: Server) -> None:
    """Review: the proxy dropped an observer's turn, but the gizmo had turned under their
    hand in their browser and stayed there, showing a direction the console never took.
    Now, when they let go, the scene sends the gizmo's orientation again: the operator's
    choice.  A user who may steer gets none back (their turn is the choice; viser
    sends it to the others)."""
    import numpy as np
    import viser.transforms as vtf

    shown = np.array([1.0, -2.0, 0.5])  # the operator's preset, what the gizmo shows
    r = httpx.post(
        srv.url + "/api/v1/scene/choice",
        headers=_bearer(srv, "cli"),
        json={"direction": shown.tolist()},
        timeout=20,
    )
    assert r.status_code == 200, r.text
    h = _bearer(srv, "obs")
    before = httpx.get(srv.url + "/api/v1/scene/choice", headers=h, timeout=20).json()

    async def drag(user: str, wait_s: float) -> list[list[float]]:
        """Turn the gizmo and let go as ``user``'s scene; the orientations of the gizmo
        it is sent back within ``wait_s`` (the first one ends the wait)."""
        _, url, cookie, _ = await asyncio.to_thread(_scene_login, srv, user)
        async with _scene_socket(url, cookie) as ws:
            await asyncio.wait_for(ws.recv(), 20)
            with contextlib.suppress(TimeoutError):  # the scene as it is, first
                while True:
                    await asyncio.wait_for(ws.recv(), 1.0)
            for turn in (
                {"type": "TransformControlsDragStartMessage", "name": "/choice", "owner": ""},
                {"type": "TransformControlsUpdateMessage", "name": "/choice", "owner": "",
                 "wxyz": TURN_Z, "position": [0.0, 0.0, 0.0]},
                {"type": "TransformControlsDragEndMessage", "name": "/choice", "owner": ""},
            ):  # fmt: skip
                await ws.send(msgspec.msgpack.encode(turn))
            got: list[list[float]] = []
            t_end = time.monotonic() + wait_s
            while not got and time.monotonic() < t_end:
                with contextlib.suppress(TimeoutError):
                    frame = await asyncio.wait_for(ws.recv(), 0.25)
                    got += [
                        m["wxyz"]
                        for m in _viser_messages(frame)  # type: ignore[arg-type]
                        if m.get("type") == "SetOrientationMessage" and m.get("name") == "/choice"
                    ]
            return got

    got = asyncio.run(drag("obs", 10.0))
    assert got, "the observer's scene got no orientation of the gizmo back"
    x_axis = vtf.SO3(np.asarray(got[-1], dtype=float)).as_matrix()[:, 0]
    assert np.allclose(x_axis, shown / np.linalg.norm(shown), atol=1e-6), (x_axis, shown)
    after = httpx.get(srv.url + "/api/v1/scene/choice", headers=h, timeout=20).json()
    assert after == before  # and the observer's turn was not taken
    assert asyncio.run(drag("cli", 2.0)) == []  # the lease is free: the clinician steers
    taken = httpx.get(srv.url + "/api/v1/scene/choice", headers=h, timeout=20).json()
    assert taken["seq"] > before["seq"] and abs(taken["direction"][2] - 1.0) < 1e-6, taken


def test_the_proxy_passes_a_view_only_scene_its_camera_only_and_no_one_a_share_link() -> None:
    """Every message kind viser's server takes from a client (its handlers, viser's
    _scene_api/_gui_api/_viser): a view-only user's scene sends on only its camera and
    the answers to viser's own requests; the operator's everything but the share link
    (a tunnel to viser's public relay, no login); a frame that is no message, nothing."""
    from app.routes.viser_proxy import message_kind, passes

    handled = {
        "CommandTriggerMessage", "FileTransferPart", "FileTransferStartUpload",
        "GetRenderResponseMessage", "GuiButtonHoldMessage", "GuiFormDirtyMessage",
        "GuiFormSubmitMessage", "GuiUpdateMessage", "LocalStorageGetItemResponseMessage",
        "SceneNodeClickMessage", "SceneNodeDragMessage", "ScenePointerMessage",
        "ShareUrlDisconnect", "ShareUrlRequest", "TransformControlsDragEndMessage",
        "TransformControlsDragStartMessage", "TransformControlsUpdateMessage",
        "ViewerCameraMessage",
    }  # fmt: skip
    viewing = {"ViewerCameraMessage", "GetRenderResponseMessage",
               "LocalStorageGetItemResponseMessage"}  # fmt: skip
    for kind in handled:
        raw = msgspec.msgpack.encode({"type": kind})
        assert message_kind(raw) == kind
        assert passes(message_kind(raw), may_steer=False) == (kind in viewing), kind
        assert passes(message_kind(raw), may_steer=True) == (not kind.startswith("ShareUrl"))
    for junk in (b"", b"\xc1", msgspec.msgpack.encode([1, 2]), msgspec.msgpack.encode({"t": 1})):
        assert message_kind(junk) is None and not passes(message_kind(junk), may_steer=True)
