"""The 3D scene behind the console's login: a cookie-authenticated reverse proxy of viser.

Viser has no authentication and cannot be mounted inside FastAPI (it runs its own HTTP
and WebSocket server).  It listens on 127.0.0.1 only; browsers reach it here, under
``/viser/``, after login:

- ``GET /viser/...``: viser's page and files, relayed with httpx;
- ``WS /viser/``: viser's WebSocket, relayed with the ``websockets`` library (the client's
  ``viser-v<version>`` subprotocol passed through), after the session cookie and the Origin
  are checked.

And a small bridge between the scene and the console page (the scene never moves a magnet;
the page sends the REST command with its own login, lease and audit):

- ``GET /api/v1/scene/choice``: the direction the gizmo points at, with a sequence number
  that grows each time a user turns it;
- ``POST /api/v1/scene/choice``: turn the gizmo to the page's choice (a preset);
- ``POST /api/v1/scene/plan``: show (or, with ``{"plan": null}``, hide) the ghost of a
  planned pose with its ETA.

The scene is one, shared by every page that shows it, so what it shows of a choice (the
gizmo) and a plan (the ghost) is the operator's: only a clinician (the role that chooses
the field, CONTRACT.md) may change them, and only while the lease is free or theirs
(:func:`steering_refusal`).  The two POSTs answer 403 or 409 otherwise, and the proxy
passes on from such a user's scene only what does not steer it (:data:`VIEW_ONLY`: its
camera, answers to viser's requests), so an observer's or a second clinician's hand on
the gizmo can neither change the choice the operator's console reads nor put a ghost in
front of the operator (their browser's gizmo, which turns under their hand, is turned
back to the operator's choice when they let go); a ghost is hidden when the lease
passes to another user.  No one's scene may ask for viser's share link (:data:`NEVER`).

The console page embeds the scene from an origin of its own (:mod:`app.scene_origin`,
which serves :data:`proxy_router` on a second port); ``/viser/`` stays on the console's
origin too, for a full-window view and for ``settings.scene_isolated`` off.

Wiring (``app/main.py``): ``app.include_router(viser_proxy.router)`` and
``app.include_router(viser_proxy.proxy_router)``, and at start-up
``app.state.scene`` (a :class:`twin.scene.Scene`) and ``app.state.viser_port``
(``server.get_port()``).  The proxy checks the session cookie (a frame and a WebSocket
carry no bearer token) with :func:`app.deps.resolve_user`; the bridge takes the API's
usual login.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import threading
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlsplit

import httpx
import msgspec
from fastapi import APIRouter, Depends, HTTPException, Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from pydantic import BaseModel, Field
from starlette.requests import HTTPConnection
from starlette.websockets import WebSocketDisconnect

from app.auth import User
from app.deps import CurrentUser
from app.errors import ApiError
from app.lease import login_tag
from twin import scene_guard

log = logging.getLogger(__name__)

router = APIRouter()  # the scene bridge, on the console's origin
proxy_router = APIRouter()  # the scene itself: on the console's origin and on its own

PREFIX = "/viser"
_HOP = {
    "connection",
    "keep-alive",
    "proxy-authenticate",
    "proxy-authorization",
    "te",
    "trailers",
    "transfer-encoding",
    "upgrade",
    "content-length",
}


# ------------------------------------------------------------------------------ auth
async def session_user(conn: HTTPConnection, csrf: bool = False) -> Any:
    """The logged-in user of a browser connection's session cookie (and, with ``csrf``,
    the matching X-CSRF-Token), or None; 503 if the user table does not answer."""
    from app import deps
    from app.errors import ApiError

    token = conn.cookies.get(deps.SESSION_COOKIE)
    if not token:
        return None
    try:
        user, claims, _ = await deps.resolve_user(
            conn.app.state.settings, conn.app.state.db, None, token
        )
    except ApiError as exc:
        if exc.status == 503:  # the user table does not answer: not a logged-out user
            raise HTTPException(503, exc.detail()) from exc
        return None
    if csrf and not deps.csrf_ok(conn, claims):
        raise HTTPException(403, {"code": "csrf", "message": "missing or wrong X-CSRF-Token"})
    return user


def _same_origin(conn: HTTPConnection) -> bool:
    origin = conn.headers.get("origin")
    if origin is None:
        return False
    host = conn.headers.get("host", "")
    o = urlsplit(origin)
    if o.netloc == host:
        return True
    settings = getattr(conn.app.state, "settings", None)
    return origin in (getattr(settings, "allowed_origins", None) or [])


def _port(conn: HTTPConnection) -> int:
    port = getattr(conn.app.state, "viser_port", None) or os.environ.get("MNS_VISER_PORT")
    if not port:
        raise HTTPException(503, {"code": "unavailable", "message": "the 3D scene is not running"})
    return int(port)


def _own_origin(conn: HTTPConnection) -> bool:
    """True on the scene's own origin (:mod:`app.scene_origin`, whose middleware adds the
    framing headers), False on the console's."""
    return bool(getattr(conn.app.state, "own_origin", False))


# ------------------------------------------------------------------------------ HTTP
def _client(conn: HTTPConnection) -> httpx.AsyncClient:
    c = getattr(conn.app.state, "_viser_http", None)
    if c is None or c.is_closed:
        c = httpx.AsyncClient(timeout=httpx.Timeout(10.0, connect=2.0))
        conn.app.state._viser_http = c
    return c


@proxy_router.get(PREFIX, include_in_schema=False)
async def viser_root() -> RedirectResponse:
    return RedirectResponse(PREFIX + "/", status_code=307)


#: the console's STOP keys in the scene's frame, loaded by viser's page (see _with_keys)
SCENE_KEYS = Path(__file__).resolve().parents[2] / "static" / "js" / "scene-keys.js"
SCENE_KEYS_PATH = PREFIX + "/__mns_keys.js"
_KEYS_TAG = f'<script src="{SCENE_KEYS_PATH}"></script>'.encode()


@proxy_router.get(SCENE_KEYS_PATH, include_in_schema=False)
async def scene_keys() -> Response:
    return Response(
        SCENE_KEYS.read_bytes(),
        media_type="text/javascript",
        headers={"cache-control": "no-store", "x-content-type-options": "nosniff"},
    )


def _with_keys(body: bytes) -> bytes:
    """Viser's page with the console's STOP keys: a key pressed while the scene has the
    focus goes to the scene's document, never to the console page around it."""
    i = body.lower().find(b"</head>")
    return body if i < 0 else body[:i] + _KEYS_TAG + body[i:]


@proxy_router.api_route(PREFIX + "/{path:path}", methods=["GET", "HEAD"], include_in_schema=False)
async def viser_http(path: str, request: Request) -> Response:
    if await session_user(request) is None:
        if path in ("", "index.html"):
            if _own_origin(request):  # the scene's own origin has no login page
                return Response(
                    "Log in to the console first.", status_code=401, media_type="text/plain"
                )
            return RedirectResponse("/login?next=/", status_code=303)
        raise HTTPException(401, {"code": "not_authenticated", "message": "log in first"})
    port = _port(request)
    url = f"http://127.0.0.1:{port}/{path}"
    page = path in ("", "index.html")
    # the page is rewritten (the STOP keys): plain; the rest as the browser accepts
    enc = "identity" if page else request.headers.get("accept-encoding", "identity")
    headers = {"accept-encoding": enc, scene_guard.KEY_HEADER: scene_guard.key()}
    try:
        req = _client(request).build_request(
            request.method, url, params=request.query_params, headers=headers
        )
        up = await _client(request).send(req, stream=True)
    except httpx.HTTPError as exc:
        raise HTTPException(
            502, {"code": "unavailable", "message": f"the 3D scene does not answer: {exc}"}
        ) from exc
    try:
        body = b"".join([chunk async for chunk in up.aiter_raw()])
    finally:
        await up.aclose()
    out = {k: v for k, v in up.headers.items() if k.lower() not in _HOP}
    if page and up.status_code == 200 and "text/html" in up.headers.get("content-type", ""):
        body = _with_keys(body)
    out["cache-control"] = "no-store"
    if not _own_origin(request):
        out["x-frame-options"] = "SAMEORIGIN"
    return Response(body, status_code=up.status_code, headers=out)


# ------------------------------------------------------------------------- WebSocket
@proxy_router.websocket(PREFIX)
@proxy_router.websocket(PREFIX + "/")
@proxy_router.websocket(PREFIX + "/{path:path}")
async def viser_ws(ws: WebSocket, path: str = "") -> None:
    import websockets
    from websockets.asyncio.client import connect

    if not _same_origin(ws):
        await ws.close(code=1008, reason="origin not allowed")
        return
    try:
        user = await session_user(ws)
    except HTTPException as exc:
        if exc.status_code == 503:
            await ws.close(code=1011, reason="storage unavailable")
            return
        user = None
    if user is None:
        await ws.close(code=1008, reason="not authenticated")
        return
    try:
        port = _port(ws)
    except HTTPException:
        await ws.close(code=1011, reason="the 3D scene is not running")
        return
    asked = [
        p.strip() for p in ws.headers.get("sec-websocket-protocol", "").split(",") if p.strip()
    ]
    try:
        upstream = await connect(
            f"ws://127.0.0.1:{port}/",
            subprotocols=asked or None,  # type: ignore[arg-type]
            max_size=50 * 1024 * 1024,
            compression=None,
            open_timeout=5,
            additional_headers={scene_guard.KEY_HEADER: scene_guard.key()},
        )
    except (OSError, websockets.exceptions.WebSocketException, TimeoutError):
        await ws.close(code=1011, reason="the 3D scene does not answer")
        return
    await ws.accept(subprotocol=upstream.subprotocol)

    async def down() -> None:
        async for msg in upstream:
            if isinstance(msg, bytes):
                await ws.send_bytes(msg)
            else:
                await ws.send_text(msg)

    async def up() -> None:
        while True:
            m = await ws.receive()
            if m["type"] == "websocket.disconnect":
                return
            if m.get("bytes") is not None:
                raw = m["bytes"]
                kind = message_kind(raw)
                if not passes(kind, steering_refusal(ws.app, user) is None):
                    # this user's scene is view-only now (or it was a share link); a
                    # gizmo it turned in the browser is turned back when let go
                    if kind == GIZMO_TURN_END:
                        _restate_choice(ws.app)
                    continue
                await upstream.send(raw)
            elif m.get("text") is not None:
                await upstream.send(m["text"])

    from app import deps

    login = asyncio.create_task(
        deps.watch_login(
            ws.app.state.settings, ws.app.state.db, None, ws.cookies.get(deps.SESSION_COOKIE)
        )
    )  # a login that ends (or expires) ends its scene too: the gizmo is a control
    tasks = [asyncio.create_task(down()), asyncio.create_task(up()), login]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        if login in done and not login.cancelled() and login.exception() is None:
            for t in tasks:
                t.cancel()
            with contextlib.suppress(RuntimeError, WebSocketDisconnect, OSError):
                await ws.close(code=1008, reason=login.result())
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        await upstream.close()
        # viser's own close code and reason (a version mismatch is 1002) reach the browser
        code = upstream.close_code if upstream.close_code not in (None, 1005, 1006) else 1000
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await ws.close(code=code, reason=(upstream.close_reason or "")[:120])


# -------------------------------------------------------------------- who steers
#: the only messages a view-only user's scene sends on (by viser's message type): its own
#: camera (viser draws each client's view) and the answers to the server's own requests;
#: everything else a client sends steers the scene (the gizmo's turns, the one the scene
#: listens to, and GUI values, clicks, drags, pointer events, commands, uploads)
VIEW_ONLY = frozenset(
    {"ViewerCameraMessage", "GetRenderResponseMessage", "LocalStorageGetItemResponseMessage"}
)
#: the end of a drag of the gizmo: when the proxy dropped the drag's turns, the browser's
#: gizmo is turned back then (:func:`_restate_choice`; it goes to every scene, so once a
#: drag, not at each of its turns, which would jostle the operator's own drag)
GIZMO_TURN_END = "TransformControlsDragEndMessage"
#: never from anyone: viser's share link would open a tunnel to its public relay and
#: hand every page a URL that reaches viser with no login and no proxy
NEVER = ("ShareUrl",)


def _console_attr(app: Any, name: str) -> Any:
    """The console's ``name`` (its live loop's client, its scene): the app's own, also
    from the scene's origin (whose app holds the console's state, :mod:`app.scene_origin`)."""
    value = getattr(app.state, name, None)
    if value is None:
        value = getattr(getattr(app.state, "console", None), name, None)
    return value


def _console_worker(app: Any) -> Any:
    """The live loop's client (:func:`_console_attr`)."""
    return _console_attr(app, "worker")


def _restate_choice(app: Any) -> None:
    """Turn every scene's gizmo back to the shared scene's choice (twin.scene.Scene)."""
    restate = getattr(_console_attr(app, "scene"), "restate_choice", None)
    if restate is not None:
        restate()


def steering_refusal(app: Any, user: User) -> ApiError | None:
    """Why ``user`` may not change what the shared scene shows of a choice or a plan
    now (403: not a clinician; 409: another user holds the lease), or None."""
    if user.role != "clinician":
        return ApiError(
            403,
            "forbidden",
            f"the 3D scene's gizmo and ghost are the clinician's; you are {user.role}",
        )
    lease = (getattr(_console_worker(app), "state", None) or {}).get("lease")
    if lease and lease.get("holder") != user.name:
        return ApiError(
            409,
            "lease_required",
            f"{lease.get('holder')} is in control: the shared 3D scene shows their choice and plan",
        )
    if lease and lease.get("login_tag") != login_tag(user.login):
        return ApiError(
            409,
            "lease_required",
            f"another login of {user.name} is in control: the shared 3D scene shows its "
            "choice and plan; take over to steer from here",
        )
    return None


def message_kind(raw: bytes) -> str | None:
    """The viser message type of a client's frame (one message a frame), or None."""
    try:
        mapping = msgspec.msgpack.decode(raw)
    except msgspec.DecodeError:
        return None
    kind = mapping.get("type") if isinstance(mapping, dict) else None
    return kind if isinstance(kind, str) else None


def passes(kind: str | None, may_steer: bool) -> bool:
    """Whether a client's message of ``kind`` goes on to viser."""
    if kind is None or kind.startswith(NEVER):
        return False
    return may_steer or kind in VIEW_ONLY


async def _scene_operator(request: Request, user: CurrentUser) -> User:
    refused = steering_refusal(request.app, user)
    if refused is not None:
        raise refused
    return user


#: a route's user who may steer the shared scene now (:func:`steering_refusal`)
SceneOperator = Annotated[User, Depends(_scene_operator)]


# -------------------------------------------------------------------- scene bridge
class _ChoiceBook:
    """The gizmo's latest direction, written from viser's thread, read by requests."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.seq = 0
        self.direction: list[float] | None = None

    def publish(self, d: Any) -> None:
        with self.lock:
            self.seq += 1
            self.direction = [float(x) for x in d]


def _book(conn: HTTPConnection) -> _ChoiceBook:
    """The choice book, registered with the scene's gizmo the first time it is needed."""
    book = getattr(conn.app.state, "_scene_choice", None)
    if book is None:
        book = _ChoiceBook()
        conn.app.state._scene_choice = book
        scene = getattr(conn.app.state, "scene", None)
        if scene is not None:
            scene.on_direction(book.publish)
    return book


def attach(app: Any, scene: Any) -> None:
    """Register the scene with the app (call at start-up, after building the scene)."""
    app.state.scene = scene
    book = _ChoiceBook()
    app.state._scene_choice = book
    scene.on_direction(book.publish)


class Choice(BaseModel):
    direction: tuple[float, float, float] = Field(
        description="field direction to show on the gizmo, world frame (any length > 0)"
    )


class ChoiceOut(BaseModel):
    seq: int = Field(description="grows by one each time a user turns the gizmo")
    direction: list[float] | None = Field(description="unit vector, world frame")


class PlanIn(BaseModel):
    plan: dict[str, Any] | None = Field(description="a /field/plan answer; null hides the ghost")


@router.get("/api/v1/scene/choice", response_model=ChoiceOut, tags=["scene"])
async def get_choice(request: Request, user: CurrentUser) -> ChoiceOut:
    """The direction chosen with the 3D gizmo (the page decides what to do with it)."""
    book = _book(request)
    with book.lock:
        return ChoiceOut(seq=book.seq, direction=book.direction)


@router.post("/api/v1/scene/choice", response_model=ChoiceOut, tags=["scene"])
async def set_choice(body: Choice, request: Request, user: SceneOperator) -> ChoiceOut:
    """Turn the gizmo to the page's choice; visual only, moves nothing.  The operator's:
    a clinician while the lease is free or theirs (else 403, 409)."""
    d = body.direction
    if not all(math.isfinite(x) for x in d) or not any(d):
        raise HTTPException(
            422, {"code": "invalid", "message": "direction must be finite, non-zero"}
        )
    scene = getattr(request.app.state, "scene", None)
    if scene is not None:
        try:
            scene.set_choice(d)
        except ValueError as exc:
            raise HTTPException(422, {"code": "invalid", "message": str(exc)}) from exc
    book = _book(request)
    with book.lock:
        return ChoiceOut(seq=book.seq, direction=book.direction)


@router.post("/api/v1/scene/plan", tags=["scene"])
async def show_plan(body: PlanIn, request: Request, user: SceneOperator) -> dict[str, bool]:
    """Show the ghost of a planned pose of both magnets with its ETA; visual only.  The
    operator's: a clinician while the lease is free or theirs (else 403, 409)."""
    scene = getattr(request.app.state, "scene", None)
    if scene is None:
        return {"shown": False}
    await asyncio.to_thread(scene.show_plan, body.plan, user.name, login_tag(user.login))
    return {"shown": body.plan is not None}
