"""``GET /state`` and ``WS /telemetry``: the live loop's state, for any role.

The WebSocket checks the login (session cookie, or a bearer token in the
``Authorization`` header for scripts) and the Origin before it accepts: a browser's
Origin must be this server's own (``http(s)://`` + the Host header) or one of
``MNS_ALLOWED_ORIGINS``; a connection without an Origin (not a browser) must use a
bearer token.  It then sends every state the worker publishes (``state_rate_hz``,
50 Hz of simulated time by default) and closes with 1008 when the login expires or
ends (a logout, a password change, a deleted user; checked every 2 s by
:func:`app.deps.watch_login`, which never holds up the sender), the reason being the
code: ``token_expired``, ``login_ended``, ``not_authenticated``.
A user has at most ``MAX_SOCKETS_PER_USER`` sockets open, the server ``MAX_SOCKETS``;
past them a socket is closed 1013 ``busy`` before it is accepted.

The socket is read-only: it carries no commands (the lease heartbeats and every command
go over HTTP, audited).  Whatever a client sends (text, bytes, JSON of any shape) is
read and discarded, so a client cannot fill the server's buffers nor hide its own
disconnect; a dropped socket ends only that client's stream, never a motion.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import time
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, ConfigDict, Field

from app.deps import SESSION_COOKIE, CurrentUser, Live, resolve_user, watch_login
from app.errors import ApiError
from app.routes.models import errors

router = APIRouter(tags=["state"])


class JointState(BaseModel):
    model_config = ConfigDict(extra="allow")
    position: float | None = Field(default=None, description="m (zeta) or rad (theta, phi)")
    velocity: float | None = Field(default=None, description="m/s or rad/s")
    following_error: float | None = Field(
        default=None, description="reference - position, m or rad"
    )
    motor_torque: float | None = Field(default=None, description="motor-shaft torque, N·m")


class StateOut(BaseModel):
    model_config = ConfigDict(extra="allow")
    time_s: float = Field(description="simulated time, s")
    mode: str = Field(description="stopped, ready, moving, stopping or fault")
    joints: dict[str, dict[str, JointState]] = Field(
        description="per manipulator (left, right) and joint (zeta, theta, phi)"
    )
    field_T: list[float] | None = Field(default=None, description="field at the target, T")
    target: dict[str, Any] | None = Field(default=None, description="the active field target")
    alarms: list[str] = Field(default_factory=list, description="alarms in words")
    eta_s: float | None = Field(default=None, description="time to the end of the move, s")
    lease: dict[str, Any] | None = Field(
        default=None, description="the operator in control, or null"
    )
    stop_latched: bool = Field(default=False, description="a STOP or fault awaits a reset")


@router.get("/state", response_model=StateOut, responses=errors(401, 503))
async def get_state(user: CurrentUser, worker: Live) -> Any:
    if worker.state is None:
        raise ApiError(503, "unavailable", "the live loop has not reported yet")
    return worker.state


def _origin_ok(ws: WebSocket) -> bool:
    origin = ws.headers.get("origin")
    if origin is None:
        return True
    host = ws.headers.get("host", "")
    allowed = {f"http://{host}", f"https://{host}", *ws.app.state.settings.allowed_origins}
    return origin in allowed


@router.websocket("/telemetry")
async def telemetry(ws: WebSocket) -> None:
    settings = ws.app.state.settings
    auth_header = ws.headers.get("authorization", "")
    bearer = auth_header[7:].strip() if auth_header.lower().startswith("bearer ") else None
    try:
        if not _origin_ok(ws):
            raise ApiError(403, "forbidden", "origin not allowed")
        if bearer is None and ws.headers.get("origin") is None:
            raise ApiError(401, "not_authenticated", "a script must send a bearer token")
        user, claims, _ = await resolve_user(
            settings, ws.app.state.db, bearer, ws.cookies.get(SESSION_COOKIE)
        )
    except ApiError as exc:
        await ws.close(code=1008, reason=exc.code)
        return
    counts: collections.Counter[str] | None = getattr(ws.app.state, "telemetry_sockets", None)
    if counts is None:
        counts = ws.app.state.telemetry_sockets = collections.Counter()
    if counts[user.name] >= MAX_SOCKETS_PER_USER or counts.total() >= MAX_SOCKETS:
        await ws.close(code=1013, reason="busy")  # try again later
        return
    counts[user.name] += 1
    try:
        await _serve(ws, settings, bearer, claims)
    finally:
        counts[user.name] -= 1
        if counts[user.name] <= 0:
            del counts[user.name]


#: open telemetry sockets of one user, and in all: past them a socket is refused (1013
#: "busy"), so that one login (a script gone wrong, a stolen token) cannot take the web
#: process's memory and time; generous against the pages (a console, a jog page, a few
#: wall displays) and the load benchmark's twenty clients of one user
MAX_SOCKETS_PER_USER = 32
MAX_SOCKETS = 128


async def _serve(ws: WebSocket, settings: Any, bearer: str | None, claims: dict) -> None:
    await ws.accept()
    tasks = {
        "drain": asyncio.create_task(_discard_incoming(ws)),
        "send": asyncio.create_task(_send_states(ws, float(claims["exp"]))),
        # on a task of its own: the sender never waits for the database
        "login": asyncio.create_task(
            watch_login(settings, ws.app.state.db, bearer, ws.cookies.get(SESSION_COOKIE))
        ),
    }
    try:
        # whichever ends first: the client gone (the sender, waiting for the next state,
        # would not notice until its next send), the sender done (expiry, an error), or
        # the login ended
        done, _ = await asyncio.wait(tasks.values(), return_when=asyncio.FIRST_COMPLETED)
        login = tasks["login"]
        if login in done and not login.cancelled() and login.exception() is None:
            tasks["send"].cancel()
            with contextlib.suppress(RuntimeError, WebSocketDisconnect, OSError):
                await ws.close(code=1008, reason=login.result())
    finally:
        for task in tasks.values():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task


async def _discard_incoming(ws: WebSocket) -> None:
    """Read and drop what the client sends; return when it goes away."""
    try:
        while True:
            msg = await ws.receive()
            if msg.get("type") == "websocket.disconnect":
                return
    except (WebSocketDisconnect, RuntimeError):
        return


async def _send_states(ws: WebSocket, exp: float) -> None:
    hub = ws.app.state.hub
    version = -1
    try:
        while True:
            if time.time() >= exp:
                await ws.close(code=1008, reason="token_expired")
                return
            text, version = await hub.next_text(version)
            if text is not None:
                await ws.send_text(text)
    except (WebSocketDisconnect, RuntimeError, OSError):
        return
