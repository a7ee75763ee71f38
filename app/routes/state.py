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

The socket takes two messages. The first is the operator lease's heartbeat (the
console's Web Worker sends its heartbeats here once the socket has answered one, and
over ``POST /control/heartbeat`` until then and whenever the socket is down or late):
``{"type": "heartbeat"}`` (with an optional integer ``"seq"``, echoed in the answer) is
checked as that POST is (the login, now; the role, operator; the lease, the worker's own
check) and answered on the socket with ``{"type": "heartbeat_ack", "lease": ...}`` or
``{"type": "heartbeat_refused", "status": 409, "detail": {"code", "message"}}``, a
refusal audited (as ``WS /telemetry heartbeat``, at most one row a second per socket,
the rest counted in the next, or in a last row when the socket closes) before its answer
goes out. One heartbeat per socket is checked at a time; those that arrive meanwhile
count as one more. A message of type heartbeat with any other key is refused 422
``invalid`` (one such refusal at a time: those arriving while one is answered are
dropped). The second is STOP, ``{"type": "stop"}`` (with an optional integer ``"seq"``),
the pages' second way for it beside ``POST /stop``: taken as that POST is (any role, a
login ended a moment ago: the socket closes within about 2 s of it), executed, answered
``{"type": "stop_ack", "latched", "time_s", "planned_stopping_time_s", "mode"}`` or
``{"type": "stop_refused", "status", "detail"}`` with its seq, then audited as ``WS
/telemetry stop`` (an alarm if the row cannot be written). A STOP that comes while one
is executed is executed once more after it (the newest seq answered), never dropped (nor
cancelled by the socket's close, nor held up by the previous one's audit row); one with
any other key is refused 422 as a heartbeat's would be, and refusals are audited as a
heartbeat's are, on a count of their own. A text of more than 256 characters is neither.
Nothing else is a command: whatever else a client sends (text, bytes, JSON of any shape)
is read and discarded, so a client cannot fill the server's buffers nor hide its own
disconnect; a dropped socket ends only that client's stream (and its heartbeats), never
a motion by itself.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, ConfigDict, Field

from app import audit
from app.auth import User
from app.deps import (
    OPERATOR_ROLES,
    SESSION_COOKIE,
    CurrentUser,
    Live,
    call_worker,
    check_role,
    from_login,
    resolve_user,
    watch_login,
)
from app.errors import ApiError, queue_refusal_row
from app.routes.models import errors
from app.routes.stop import raise_unaudited_alarm, stop_words

router = APIRouter(tags=["state"])
log = logging.getLogger("mns.telemetry")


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
    field_T: list[float | None] | None = Field(
        default=None, description="field at the target, T (null where not finite)"
    )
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
    sock = _Socket(ws, settings, bearer, user)
    try:
        await _serve(sock, float(claims["exp"]))
    finally:
        open_sockets(ws.app).discard(sock)
        counts[user.name] -= 1
        if counts[user.name] <= 0:
            del counts[user.name]


#: fault injection (``mute_socket_heartbeats``): until this time.monotonic(), the sockets
#: read heartbeats and STOPs and answer none, as a stalled socket or proxy would
_muted = {"until": 0.0}


def mute_heartbeats(seconds: float) -> None:
    """Fault injection only: the sockets answer no heartbeat and no STOP for ``seconds``."""
    _muted["until"] = time.monotonic() + seconds


def open_sockets(app: Any) -> set[_Socket]:
    """The telemetry sockets open now (for the fault injection that drops them all)."""
    found: set[_Socket] | None = getattr(app.state, "telemetry_open", None)
    if found is None:
        found = app.state.telemetry_open = set()
    return found


async def drop_all(app: Any) -> int:
    """Close every open telemetry socket from the server's side (1012, "dropped"), as a
    restart or a proxy's failure would; returns how many.  Fault injection only."""
    socks = list(open_sockets(app))
    for sock in socks:
        await sock.close_with(1012, "dropped")
    return len(socks)


#: open telemetry sockets of one user, and in all: past them a socket is refused (1013
#: "busy"), so that one login (a script gone wrong, a stolen token) cannot take the web
#: process's memory and time; generous against the pages (a console, a jog page, a few
#: wall displays) and the load benchmark's twenty clients of one user
MAX_SOCKETS_PER_USER = 32
MAX_SOCKETS = 128


#: the audit trail's name for a heartbeat refused on the socket
HEARTBEAT_ACTION = "WS /telemetry heartbeat"
#: the audit trail's name for a STOP sent on the socket (executed or refused)
STOP_ACTION = "WS /telemetry stop"
#: a socket's refused heartbeats are audited at most once in this many seconds; the
#: refusals in between are counted in the next row (a page sends one each 150 ms)
REFUSAL_ROW_PERIOD_S = 1.0
#: the longest text read as a possible heartbeat (the rest is discarded unparsed)
MAX_HEARTBEAT_TEXT = 256


@dataclass
class _Refusals:
    """One kind of refusal on a socket: when its last row was written, how many since."""

    row_at: float = -math.inf
    skipped: int = 0
    last_status: int = 0  # the latest refusal's status


#: STOPs taken on the sockets and their audit rows, still running: kept here, not by their
#: socket, so that a socket that closes cancels neither (a STOP taken is executed,
#: answered while its socket lasts, and on record)
_STOPS: set[asyncio.Future] = set()
#: how long a STOP's answer may wait for the socket's send lock (a client that reads
#: nothing holds it), s
SEND_WAIT_S = 1.0
#: STOP tasks and rows waiting at most (a disk that hangs under a flood of STOPs from
#: every socket); past it an executed STOP's row is counted, the count in the next row
MAX_STOP_ROWS = 1000
_unwritten = {"stops": 0}


def _keep(fut: asyncio.Future) -> asyncio.Future:
    _STOPS.add(fut)
    fut.add_done_callback(_STOPS.discard)
    return fut


class _Socket:
    """One telemetry socket: its login, its sends one at a time (the states and the
    heartbeats' answers come from two tasks), and its heartbeats."""

    def __init__(self, ws: WebSocket, settings: Any, bearer: str | None, user: User) -> None:
        self.ws, self.settings, self.bearer, self.user = ws, settings, bearer, user
        self.cookie = ws.cookies.get(SESSION_COOKIE)
        self.send_lock = asyncio.Lock()
        self.beating: asyncio.Task | None = None
        self.refusing: asyncio.Task | None = None
        self.again = False
        self.again_seq: int | None = None
        self.again_heard: float | None = None
        self.stopping: asyncio.Future | None = None
        self.stop_again = False
        self.stop_again_seq: int | None = None
        #: per audit action (heartbeat, stop): the refusals' rows, one a second at most
        self.refusals = {HEARTBEAT_ACTION: _Refusals(), STOP_ACTION: _Refusals()}
        self.closed = False  # its last count written: a later refusal has a row of its own

    async def send(self, text: str) -> None:
        async with self.send_lock:
            await self.ws.send_text(text)

    async def close_with(self, code: int, reason: str) -> None:
        """Close from the server's side, between two sends (a client that reads nothing
        holds the send lock: then 1 s at most, and the socket is left to its reader)."""

        async def close() -> None:
            async with self.send_lock:
                await self.ws.close(code=code, reason=reason)

        with contextlib.suppress(RuntimeError, WebSocketDisconnect, OSError, TimeoutError):
            await asyncio.wait_for(close(), 1.0)

    def take(self, text: str) -> None:
        """A text message: a heartbeat or a STOP is checked (on a task of its own, so
        the reader goes on reading and sees the client go); anything else is dropped."""
        heard = time.monotonic()  # the lease's stamp: when it came, not when it was checked
        if len(text) > MAX_HEARTBEAT_TEXT:
            return
        try:
            msg = json.loads(text)
        except ValueError:
            return
        kind = msg.get("type") if isinstance(msg, dict) else None
        if kind not in ("heartbeat", "stop"):
            return
        if time.monotonic() < _muted["until"]:
            return  # fault injection: a socket that stays open and answers nothing
        bad = sorted(str(k) for k in msg if k not in ("type", "seq"))
        seq = msg.get("seq")
        if "seq" in msg and not (
            isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq < 2**53
        ):
            bad.append("seq (not an integer from 0 to 2**53)")
        if kind == "stop" and not bad:
            self._take_stop(seq)
        elif bad:  # answered without the loop; one at a time, the rest dropped
            if self.refusing is None or self.refusing.done():
                self.refusing = asyncio.create_task(self._beat(bad, None, kind=str(kind)))
        elif self.beating is not None and not self.beating.done():
            # one more once this one is answered, stamped with when the newest came
            self.again, self.again_seq, self.again_heard = True, seq, heard
        else:
            self.beating = asyncio.create_task(self._beats(seq, heard))

    async def _beats(self, seq: int | None, heard: float | None) -> None:
        await self._beat([], seq, heard)
        while self.again:
            self.again = False
            await self._beat([], self.again_seq, self.again_heard)

    def _take_stop(self, seq: int | None) -> None:
        """A STOP: executed at once, or, while one is executed, once more after it (STOP
        is idempotent; the newest seq is answered), never dropped.  The task is not the
        socket's: a socket that closes does not cancel it (``_STOPS``)."""
        if self.stopping is not None and not self.stopping.done():
            self.stop_again, self.stop_again_seq = True, seq
        else:
            self.stopping = _keep(asyncio.ensure_future(self._stops(seq)))

    async def _stops(self, seq: int | None) -> None:
        await self._stop(seq)
        while self.stop_again:
            self.stop_again = False
            await self._stop(self.stop_again_seq)

    async def _stop(self, seq: int | None) -> None:
        """As ``POST /stop``: any role, an ended login too, executed first and audited
        after (``STOP_ACTION``; an alarm if the row cannot be written).  The answer goes
        out first, within ``SEND_WAIT_S`` (a client that reads nothing does not hold the
        next STOP up); the row is written on a task of its own, so neither a slow disk
        nor the socket's end holds up the next STOP or loses the row."""
        app, user = self.ws.app, self.user
        res: dict[str, Any] | None = None
        refused: ApiError | None = None
        try:
            user, _, _ = await resolve_user(
                self.settings,
                app.state.db,
                self.bearer,
                self.cookie,
                leeway_s=self.settings.stop_grace_s,
                for_stop=True,
            )
            res = await call_worker(
                app.state.worker, "stop", {"user": user.name, "role": user.role}
            )
            reply: dict[str, Any] = {"type": "stop_ack", **res}
        except Exception as exc:  # noqa: BLE001 - every STOP gets an answer
            if not isinstance(exc, ApiError):
                log.error("a STOP on the telemetry socket failed", exc_info=exc)
                exc = ApiError(
                    500, "internal", f"internal error ({type(exc).__name__}); it is in the log"
                )
            reply = {"type": "stop_refused", "status": exc.status, "detail": exc.detail()}
            refused = exc
        if res is not None:
            self._queue_stop_row(user, res)
        elif refused is not None:  # as a refused heartbeat's: one row a second at most
            _keep(asyncio.ensure_future(self._audit(refused, [], user, STOP_ACTION)))
        if seq is not None:
            reply["seq"] = seq
        with contextlib.suppress(RuntimeError, WebSocketDisconnect, OSError, TimeoutError):
            await asyncio.wait_for(self.send(json.dumps(reply, default=str)), SEND_WAIT_S)

    def _queue_stop_row(self, user: User, res: dict[str, Any]) -> None:
        """An executed STOP's row on a task of its own; past ``MAX_STOP_ROWS`` waiting (a
        disk that hangs under a flood of STOPs) it is counted, the count in the next row."""
        if len(_STOPS) >= MAX_STOP_ROWS:
            _unwritten["stops"] += 1
            log.error("a STOP by %s executed; its row not queued (%d wait)", user.name, len(_STOPS))
            if _unwritten["stops"] == 1:  # once a burst: the alarm says a STOP is not on record
                raise_unaudited_alarm(self.ws.app.state.worker, user.name)
            return
        _keep(asyncio.ensure_future(self._stop_row(user, res, audit.now_utc())))

    async def _stop_row(self, user: User, res: dict[str, Any], when: str) -> None:
        """An executed STOP's row (its time ``when``); an alarm if it cannot be written."""
        app = self.ws.app
        db = app.state.db
        params: dict[str, Any] = {}
        if _unwritten["stops"]:
            params["stops_not_audited_before"] = _unwritten["stops"]
            _unwritten["stops"] = 0
        try:
            await db.run(
                audit.append,
                db,
                user=user.name,
                role=user.role,
                action=STOP_ACTION,
                params=params,
                status=200,
                result=stop_words(res),
                sim_time_s=res.get("time_s"),
                time_utc=when,
                defer_on_failure=True,
            )
        except audit.AuditFailed:
            raise_unaudited_alarm(app.state.worker, user.name)
        except Exception:  # noqa: BLE001 - the STOP stands whatever the trail does
            log.exception("a STOP's audit row (telemetry socket) not written")
            raise_unaudited_alarm(app.state.worker, user.name)

    async def _beat(
        self, bad: list[str], seq: int | None, heard: float | None = None, kind: str = "heartbeat"
    ) -> None:
        user = self.user
        try:
            if bad:
                raise ApiError(
                    422,
                    "invalid",
                    f'a {kind} is {{"type": "{kind}"}} with at most an integer "seq"; '
                    f"it had {', '.join(bad)[:100]}",
                )
            user, _, _ = await resolve_user(
                self.settings, self.ws.app.state.db, self.bearer, self.cookie
            )
            check_role(user, OPERATOR_ROLES)
            res = await call_worker(
                self.ws.app.state.worker, "heartbeat", from_login(user), heard_s=heard
            )
            reply: dict[str, Any] = {"type": "heartbeat_ack", **res}
        except Exception as exc:  # noqa: BLE001 - every heartbeat gets an answer
            if not isinstance(exc, ApiError):  # as the HTTP side's 500: logged, answered
                log.error("a heartbeat on the telemetry socket failed", exc_info=exc)
                exc = ApiError(
                    500, "internal", f"internal error ({type(exc).__name__}); it is in the log"
                )
            try:
                await self._audit(
                    exc, bad, user, HEARTBEAT_ACTION if kind == "heartbeat" else STOP_ACTION
                )
            except Exception:  # noqa: BLE001 - the answer goes out whatever the trail does
                log.exception("a refused heartbeat's audit row not written")
            reply = {"type": f"{kind}_refused", "status": exc.status, "detail": exc.detail()}
        if seq is not None:
            reply["seq"] = seq
        with contextlib.suppress(RuntimeError, WebSocketDisconnect, OSError):
            await self.send(json.dumps(reply, default=str))

    async def _audit(
        self, exc: ApiError | None, bad: list[str], user: User, action: str = HEARTBEAT_ACTION
    ) -> None:
        """A refusal's row (``exc``; ``user`` as this heartbeat's check found them), or
        with ``None`` (the socket closing) a row that counts the refusals not audited
        since the last one, if any."""
        now = time.monotonic()
        rec = self.refusals[action]
        what = "heartbeats" if action == HEARTBEAT_ACTION else "stops"
        # one row a second, the rest counted in the next; but not after the socket's last
        # count (a STOP refused after its socket closed) nor for a command the loop had and
        # may have carried out (outcome unknown): those have a row each
        unknown = exc is not None and bool(exc.detail().get("outcome_unknown"))
        limited = not self.closed and not (action == STOP_ACTION and unknown)
        if exc is not None and limited and now - rec.row_at < REFUSAL_ROW_PERIOD_S:
            rec.skipped += 1
            rec.last_status = exc.status
            return
        if exc is None and not rec.skipped:
            return
        rec.row_at = now
        params: dict[str, Any] = {"keys": bad} if bad else {}
        carried = rec.skipped
        if carried:
            params[f"refused_{what}_not_audited_before"] = carried
            rec.skipped = 0
        db, when = self.ws.app.state.db, audit.now_utc()
        detail: Any
        if exc is None:
            status, detail = rec.last_status, "the socket closed"
            result = f"refused {what} counted when the socket closed (status: the last one's)"
        else:
            rec.last_status = exc.status
            status, detail = exc.status, exc.detail()
            # a heartbeat the live loop had, then died or went silent on, was not refused
            head = "outcome unknown" if detail.get("outcome_unknown") else "refused"
            result = f"{head}: {json.dumps(detail, default=str)}"

        def write(skipped: dict[str, int]) -> int | None:
            try:
                return audit.append(
                    db,
                    user=user.name,
                    role=user.role,
                    action=action,
                    params={**params, **skipped},
                    status=status,
                    result=result,
                    time_utc=when,
                )
            except audit.AuditFailed:
                return None

        count = carried + (exc is not None)
        await queue_refusal_row(db, write, action, detail, count=count)

    async def close(self) -> None:
        self.closed = True  # from here every refusal has a row of its own
        # a STOP being executed is not cancelled: it runs on, and its row is written
        for task in (self.beating, self.refusing):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        for action in self.refusals:
            with contextlib.suppress(Exception):  # the count of refusals not yet on record
                await self._audit(None, [], self.user, action)


async def _serve(sock: _Socket, exp: float) -> None:
    ws = sock.ws
    await ws.accept()
    open_sockets(ws.app).add(sock)  # accepted: the drop fault may close it from now on
    tasks = {
        "read": asyncio.create_task(_read_incoming(sock)),
        "send": asyncio.create_task(_send_states(sock, exp)),
        # on a task of its own: the sender never waits for the database
        "login": asyncio.create_task(
            watch_login(sock.settings, ws.app.state.db, sock.bearer, sock.cookie)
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
            await sock.close_with(1008, str(login.result()))
    finally:
        for task in tasks.values():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        await sock.close()


async def _read_incoming(sock: _Socket) -> None:
    """Read what the client sends: heartbeats to :meth:`_Socket.take`, the rest dropped;
    return when the client goes away."""
    try:
        while True:
            msg = await sock.ws.receive()
            if msg.get("type") == "websocket.disconnect":
                return
            text = msg.get("text")
            if text is not None:
                sock.take(text)
    except (WebSocketDisconnect, RuntimeError):
        return


async def _send_states(sock: _Socket, exp: float) -> None:
    ws = sock.ws
    hub = ws.app.state.hub
    version = -1
    try:
        while True:
            if time.time() >= exp:
                async with sock.send_lock:
                    await ws.close(code=1008, reason="token_expired")
                return
            text, version = await hub.next_text(version)
            if text is not None:
                await sock.send(text)
    except (WebSocketDisconnect, RuntimeError, OSError):
        return
