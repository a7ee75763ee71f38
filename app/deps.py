"""FastAPI dependencies: who is asking, may they, and the handles routes hand over to.

Aliases for route signatures: ``CurrentUser`` (any role), ``Clinician``, ``Service``,
``Admin``, ``Operator`` (clinician or service; admin may hold the lease after a
takeover), ``ServiceOrAdmin``, ``StopUser`` (any role; a token expired less than
``stop_grace_s`` ago still counts), ``LeaseHolder`` (the user in control), ``Live``
(the worker), ``Db``, ``Cfg``, ``Audit``, ``Commands`` (the optional
``Idempotency-Key`` and ``X-Command-Seq`` of a motion command).

A bearer token wins over the cookie.  A cookie-authenticated request that changes state
must carry ``X-CSRF-Token`` equal to the token issued at login (double submit, the hash
of which is bound into the session JWT).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import json
import random
import sqlite3
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, replace
from typing import Annotated, Any

from fastapi import Depends, Header, Request, Response
from fastapi.encoders import jsonable_encoder
from fastapi.responses import JSONResponse
from fastapi.security import OAuth2PasswordBearer
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection

from app import audit
from app.auth import AuthError, User, csrf_hash, decode_token, login_state
from app.db import Database
from app.errors import ApiError
from app.settings import Settings
from app.worker import WorkerClient, WorkerRefused, WorkerUnavailable

SESSION_COOKIE = "mns_session"
CSRF_COOKIE = "mns_csrf"
CSRF_HEADER = "X-CSRF-Token"
SAFE_METHODS = ("GET", "HEAD", "OPTIONS")

oauth2 = OAuth2PasswordBearer(tokenUrl="/api/v1/auth/token", auto_error=False)


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_db(request: Request) -> Database:
    return request.app.state.db


async def get_worker(request: Request) -> WorkerClient:
    return request.app.state.worker


async def get_cfg(request: Request) -> Any:
    return request.app.state.cfg


# the getters are ``async`` so that FastAPI does not run them in the event loop's
# shared thread pool: a STOP must not wait for a thread there (app/db.py)
Db = Annotated[Database, Depends(get_db)]
Live = Annotated[WorkerClient, Depends(get_worker)]
Cfg = Annotated[Any, Depends(get_cfg)]
AppSettings = Annotated[Settings, Depends(get_settings)]


#: the role each user had at their last successful lookup in this process, for a STOP
#: when the user table cannot be read (:func:`resolve_user`)
_KNOWN_ROLES: dict[str, str] = {}
#: how long a login check waits for the user table (a read on a thread of its own,
#: app/db.py) before it answers 503 ``storage_unavailable``; a STOP waits this long at
#: most, then goes on with the role last seen
USER_READ_WAIT_S = 0.5
STOP_USER_READ_WAIT_S = 0.05


def forget_user(name: str) -> None:
    """A deleted user's role is no longer the one a STOP falls back to."""
    _KNOWN_ROLES.pop(name, None)


async def resolve_user(
    settings: Settings,
    db: Database,
    bearer: str | None,
    cookie: str | None,
    *,
    leeway_s: float = 0.0,
    for_stop: bool = False,
    background: bool = False,
) -> tuple[User, dict[str, Any], str]:
    """(user, claims, "bearer"|"cookie") or raises ApiError 401.

    The user table is read on a reading thread with its own connection (app/db.py), so
    this never waits for an audit write, and a read that the disk holds up holds up this
    request only, never the event loop.  If it cannot be read (an error, or no answer
    within ``USER_READ_WAIT_S``), a request is refused 503 ``storage_unavailable``, except
    a STOP (``for_stop``, which waits ``STOP_USER_READ_WAIT_S`` at most): a validly signed
    login is enough to stop the machine, and it is audited under the role its user had
    when last seen ("unknown" if never).  ``background`` checks (an open socket's, every
    few seconds: :func:`watch_login`) read in Starlette's thread pool instead, so that
    they never queue a heartbeat's or a STOP's check.
    """
    if bearer:
        token, kind, via = bearer, "access", "bearer"
    elif cookie:
        token, kind, via = cookie, "session", "cookie"
    else:
        raise ApiError(401, "not_authenticated", "log in first (bearer token or session)")
    try:
        claims = decode_token(settings.signing_key(), token, kind, leeway_s)
    except AuthError as exc:
        raise ApiError(401, exc.code, exc.message) from exc
    name = str(claims["sub"])
    login = str(claims.get("sid") or claims.get("jti") or "")
    wait_s = STOP_USER_READ_WAIT_S if for_stop else USER_READ_WAIT_S
    try:
        if background:
            found = await asyncio.wait_for(run_in_threadpool(login_state, db, name, login), wait_s)
        else:
            found = await db.read(login_state, db, name, login, wait_s=wait_s)
    except (sqlite3.Error, TimeoutError) as exc:
        if not for_stop:
            why = (
                f"does not answer within {wait_s:.1f} s"
                if isinstance(exc, TimeoutError)
                else f"cannot be read ({exc})"
            )
            raise ApiError(
                503, "storage_unavailable", f"the user database {why}; STOP still works"
            ) from exc
        found = None
        user = User(name, _KNOWN_ROLES.get(name, "unknown"))
    else:
        if found is None:
            forget_user(name)
            raise ApiError(401, "not_authenticated", "this user no longer exists")
        user = found.user
    if found is not None and not for_stop:
        # a STOP is never refused for a login that has ended (as for one that expired
        # minutes ago): it stops, it is audited under the name, and nothing else is done
        if found.ended:
            raise ApiError(401, "login_ended", "this login was ended (logged out); log in again")
        if found.gen != str(claims.get("gen", "")):
            raise ApiError(
                401,
                "login_ended",
                "this login was ended: the password was changed since; log in again",
            )
    _KNOWN_ROLES[name] = user.role
    return replace(user, login=login), claims, via


#: how often an open socket (telemetry, the 3D scene) checks that its login still
#: stands, s; each check waits a random tenth more or less, so sockets opened together
#: (after a restart) do not check together
LOGIN_RECHECK_S = 2.0


async def watch_login(
    settings: Settings, db: Database, bearer: str | None, cookie: str | None
) -> str:
    """Wait until the login of an open socket expires or ends (a logout, a password
    change, a deleted user); return its code (``token_expired``, ``login_ended``,
    ``not_authenticated``) for the close reason.  A database that does not answer ends
    no login: that check is tried again at the next period."""
    while True:
        await asyncio.sleep(LOGIN_RECHECK_S * random.uniform(0.9, 1.1))
        try:
            await resolve_user(settings, db, bearer, cookie, background=True)
        except ApiError as exc:
            if exc.status != 503:
                return exc.code


async def _authenticate(
    request: Request, bearer: str | None, leeway_s: float, csrf: bool, for_stop: bool = False
) -> User:
    settings: Settings = request.app.state.settings
    user, claims, via = await resolve_user(
        settings,
        request.app.state.db,
        bearer,
        request.cookies.get(SESSION_COOKIE),
        leeway_s=leeway_s,
        for_stop=for_stop,
    )
    request.state.user = user
    request.state.claims = claims  # GET /auth/me tells the page when its login expires
    if via == "cookie" and csrf and request.method not in SAFE_METHODS:
        if not csrf_ok(request, claims):
            raise ApiError(403, "csrf", f"the {CSRF_HEADER} header is missing or wrong")
    return user


def csrf_ok(conn: HTTPConnection, claims: dict[str, Any]) -> bool:
    """The connection's ``X-CSRF-Token`` is the one its session (``claims``) was issued
    with (double submit: the session JWT carries the token's hash)."""
    sent = conn.headers.get(CSRF_HEADER, "")
    return bool(sent) and hmac.compare_digest(csrf_hash(sent), str(claims.get("csrf", "")))


async def current_user(request: Request, bearer: Annotated[str | None, Depends(oauth2)]) -> User:
    return await _authenticate(request, bearer, 0.0, csrf=True)


async def stop_user(request: Request, bearer: Annotated[str | None, Depends(oauth2)]) -> User:
    """STOP must never be refused for a login that lapsed minutes ago, nor for CSRF: a
    forged stop is a nuisance (audited), a refused one a hazard.  SameSite=Strict on the
    cookie keeps other sites from sending it anyway."""
    grace = request.app.state.settings.stop_grace_s
    return await _authenticate(request, bearer, grace, csrf=False, for_stop=True)


CurrentUser = Annotated[User, Depends(current_user)]
StopUser = Annotated[User, Depends(stop_user)]


def check_role(user: User, roles: tuple[str, ...]) -> User:
    """``user``, or 403 ``forbidden`` naming the roles it needs."""
    if user.role not in roles:
        raise ApiError(
            403, "forbidden", f"this needs the role {' or '.join(roles)}; you are {user.role}"
        )
    return user


def require(*roles: str):
    async def check(user: CurrentUser) -> User:
        return check_role(user, roles)

    return check


#: who may hold the operator lease (and so send its heartbeats)
OPERATOR_ROLES = ("clinician", "service", "admin")


Clinician = Annotated[User, Depends(require("clinician"))]
Service = Annotated[User, Depends(require("service"))]
Admin = Annotated[User, Depends(require("admin"))]
Operator = Annotated[User, Depends(require(*OPERATOR_ROLES))]
ServiceOrAdmin = Annotated[User, Depends(require("service", "admin"))]


async def lease_holder(request: Request, user: CurrentUser) -> User:
    """A quick refusal from the latest state; the worker checks again, authoritatively."""
    state = request.app.state.worker.state or {}
    lease = state.get("lease")
    if lease is None:
        raise ApiError(409, "lease_required", "take control first (POST /control/acquire)")
    if lease.get("holder") != user.name:
        raise ApiError(
            409, "lease_required", f"{lease.get('holder')} is in control, not {user.name}"
        )
    return user


LeaseHolder = Annotated[User, Depends(lease_holder)]


def from_login(user: User) -> dict[str, str]:
    """Who a lease command comes from, for the worker: the name and the login (the
    lease is bound to the login, app/lease.py)."""
    return {"user": user.name, "login": user.login}


async def call_worker(
    worker: WorkerClient, kind: str, payload: dict[str, Any], heard_s: float | None = None
) -> Any:
    """Hand a command to the live loop; its refusals become ApiErrors.  ``heard_s``: when
    it was received (monotonic s; :func:`arrival_s`), the stamp of a heartbeat."""
    try:
        return await worker.call(kind, payload, heard_s=heard_s)
    except WorkerRefused as exc:
        raise ApiError(exc.status, exc.code, exc.message, **exc.extra) from exc
    except WorkerUnavailable as exc:
        if exc.sent:  # the loop had it: not a refusal, and the audit row must not say so
            raise ApiError(
                503,
                "unavailable",
                f"{exc}; it had the command: whether it was carried out is not known "
                "(GET /state shows what the machine does)",
                outcome_unknown=True,
            ) from exc
        raise ApiError(503, "unavailable", str(exc)) from exc


class Auditor:
    """The request's audit row.

    Commands that change the machine call :meth:`begin` before they are handed over
    (write-ahead: a command that cannot be audited is refused with 503
    ``audit_unavailable`` and never executed) and :meth:`ok` with the outcome.  Others
    call :meth:`ok` alone, before the answer goes out.  STOP calls ``ok(required=False,
    defer=True)`` after executing: it is never refused for the audit's sake.
    """

    def __init__(self, request: Request, response: Response) -> None:
        self.request = request
        self.response = response
        self.row: int | None = None

    def _fields(self) -> dict[str, Any]:
        user = getattr(self.request.state, "user", None)
        worker = self.request.app.state.worker
        state = worker.state if worker else None
        return {
            "user": getattr(user, "name", None),
            "role": getattr(user, "role", None),
            "action": audit.action_of(self.request),
            "sim_time_s": state.get("time_s") if state else None,
            # the event's time, not the insert's: a row may wait for a slow disk
            "time_utc": audit.now_utc(),
        }

    async def begin(self, params: Any) -> int:
        db = self.request.app.state.db
        try:
            row = await db.run(audit.begin, db, params=params, **self._fields())
        except audit.AuditFailed as exc:
            raise ApiError(
                503,
                "audit_unavailable",
                f"the audit trail cannot be written ({exc}); the command was not executed",
            ) from exc
        self.row = row
        self.request.state.audit_row = row
        self.response.headers["X-Audit-Id"] = str(row)
        return row

    async def ok(
        self,
        params: Any,
        result: Any,
        status: int = 200,
        *,
        required: bool = True,
        defer: bool = False,
    ) -> int | None:
        """The outcome's row; its id (also in ``X-Audit-Id``), or None if it could not
        be written and ``required`` is false."""
        db = self.request.app.state.db
        if self.row is not None:
            try:
                await db.run(audit.finish, db, self.row, status, result, params)
            except audit.AuditFailed:
                # executed and on record as pending: answer as executed (a 503 now would
                # invite a retry of a command that ran)
                self.response.headers["X-Audit-Incomplete"] = "true"
            return self.row
        try:
            row = await db.run(
                audit.append,
                db,
                params=params,
                status=status,
                result=result,
                defer_on_failure=defer,
                **self._fields(),
            )
        except audit.AuditFailed as exc:
            if required:
                raise ApiError(
                    503, "audit_unavailable", f"the audit trail cannot be written ({exc})"
                ) from exc
            return None
        self.response.headers["X-Audit-Id"] = str(row)
        return row


async def get_auditor(request: Request, response: Response) -> Auditor:
    return Auditor(request, response)  # async: no thread pool (see Db)


Audit = Annotated[Auditor, Depends(get_auditor)]


# ---- duplicated and reordered commands -------------------------------------------------
IDEMPOTENCY_HEADER = "Idempotency-Key"
SEQ_HEADER = "X-Command-Seq"
#: how long an answer is kept for replay, s, and how many are kept
IDEMPOTENCY_TTL_S = 600.0
IDEMPOTENCY_MAX = 4096


@dataclass
class _Answer:
    fingerprint: str
    status: int
    body: Any
    audit_id: str | None
    at: float


class IdempotencyStore:
    """Answers of commands sent with an ``Idempotency-Key``, per (user, action, key), in
    the web process's memory for ``IDEMPOTENCY_TTL_S``; one execution per key at a time."""

    def __init__(self) -> None:
        self.answers: OrderedDict[tuple[str, str, str], _Answer] = OrderedDict()
        self.locks: dict[tuple[str, str, str], asyncio.Lock] = {}

    def get(self, key: tuple[str, str, str]) -> _Answer | None:
        now = time.monotonic()
        while self.answers:
            k, a = next(iter(self.answers.items()))
            if now - a.at <= IDEMPOTENCY_TTL_S and len(self.answers) <= IDEMPOTENCY_MAX:
                break
            del self.answers[k]
        return self.answers.get(key)

    def lock(self, key: tuple[str, str, str]) -> asyncio.Lock:
        lk = self.locks.get(key)
        if lk is None:
            if len(self.locks) > IDEMPOTENCY_MAX:
                for k in [k for k, v in self.locks.items() if not v.locked()]:
                    del self.locks[k]
            lk = self.locks[key] = asyncio.Lock()
        return lk


class CommandIds:
    """The optional client command identifiers of a motion command (docs/reliability.md).

    - ``Idempotency-Key`` (1-128 visible ASCII characters, unique per command): a
      duplicate with the same key and the same body is not executed again; it gets the
      first answer (same status and body; ``Idempotent-Replayed: true``, ``X-Audit-Id`` of
      the execution) and an audit row of its own; the same key with another body is
      refused 422 ``idempotency_mismatch``.  Successful answers are kept for 10 minutes.
    - ``X-Command-Seq`` (an integer >= 0, increasing within one lease): a command whose
      number is not above the highest accepted in the current lease is stale (it was
      overtaken by a newer one) and refused 409 ``stale_command``; nothing moves.
    """

    def __init__(
        self,
        request: Request,
        response: Response,
        idempotency_key: Annotated[
            str | None,
            Header(
                alias=IDEMPOTENCY_HEADER,
                min_length=1,
                max_length=128,
                pattern=r"^[!-~]+$",
                description="client command id: a duplicate is answered, not executed again",
            ),
        ] = None,
        command_seq: Annotated[
            int | None,
            Header(
                alias=SEQ_HEADER,
                ge=0,
                le=2**53,
                description="increasing number of the command within the lease; an older "
                "one arriving after a newer one is refused (stale_command)",
            ),
        ] = None,
    ) -> None:
        self.request = request
        self.response = response
        self.key = idempotency_key
        self.seq = command_seq

    def payload(self) -> dict[str, Any]:
        return {} if self.seq is None else {"seq": self.seq}

    async def once(self, params: Any, run: Callable[[], Awaitable[Any]]) -> Any:
        """``run()`` once per key; a duplicate gets the stored answer."""
        if self.key is None:
            return await run()
        app_state = self.request.app.state
        store: IdempotencyStore | None = getattr(app_state, "idempotency", None)
        if store is None:
            store = app_state.idempotency = IdempotencyStore()
        user = getattr(self.request.state, "user", None)
        k = (str(getattr(user, "name", "")), audit.action_of(self.request), self.key)
        fp = hashlib.sha256(
            json.dumps(jsonable_encoder(params), sort_keys=True).encode()
        ).hexdigest()
        async with store.lock(k):
            done = store.get(k)
            if done is None:
                res = await run()
                body = jsonable_encoder(res)
                store.answers[k] = _Answer(
                    fp,
                    self.response.status_code or 200,
                    body,
                    self.response.headers.get("X-Audit-Id"),
                    time.monotonic(),
                )
                return body
        if done.fingerprint != fp:
            raise ApiError(
                422,
                "idempotency_mismatch",
                f"{IDEMPOTENCY_HEADER} {self.key!r} was used for another command; "
                "use a new key for a new command",
            )
        words = f"duplicate of audit #{done.audit_id} ({IDEMPOTENCY_HEADER} {self.key}); "
        words += "answered from the first execution, not executed again"
        with contextlib.suppress(ApiError):
            await Auditor(self.request, Response()).ok(params, words, done.status)
        headers = {"Idempotent-Replayed": "true"}
        if done.audit_id is not None:
            headers["X-Audit-Id"] = done.audit_id
        return JSONResponse(done.body, done.status, headers=headers)


Commands = Annotated[CommandIds, Depends(CommandIds)]


def now_s() -> float:
    return time.time()


# -------------------------------------------------------------------- arrival
ARRIVED = "mns.arrived_s"


class StampArrival:
    """Stamps each HTTP request with when it reached the server (monotonic s), before
    anything reads the database: a heartbeat is the lease's evidence of the operator at
    that instant, not after its login's check (:func:`arrival_s`).  The telemetry
    socket's heartbeats are stamped as each frame comes (``routes.state``)."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "http":
            scope[ARRIVED] = time.monotonic()
        await self.app(scope, receive, send)


def arrival_s(request: Request) -> float | None:
    """When ``request`` reached the server (:class:`StampArrival`), or None."""
    v = request.scope.get(ARRIVED)
    return float(v) if isinstance(v, int | float) else None
