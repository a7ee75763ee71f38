"""Logins: bearer tokens for scripts, an HttpOnly session cookie (+ CSRF) for browsers.

A few failed passwords in a row for one name slow that name down (429 for 30 s); the
stop endpoint never passes through here, so nothing slows a STOP.
"""

from __future__ import annotations

import asyncio
import contextlib
import secrets
import sqlite3
import threading
import time
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse
from fastapi.security import OAuth2PasswordRequestForm
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from app import auth
from app.deps import (
    CSRF_COOKIE,
    SESSION_COOKIE,
    USER_READ_WAIT_S,
    AppSettings,
    Audit,
    CurrentUser,
    Db,
    Live,
    call_worker,
    csrf_ok,
    from_login,
    oauth2,
    resolve_user,
)
from app.errors import ApiError
from app.routes.models import Strict, errors

router = APIRouter(prefix="/auth", tags=["auth"])

MAX_FAILURES = 5
LOCKOUT_S = 30.0
#: failures per (user name, client address): a run of wrong passwords from one address
#: locks the name out there, not everywhere (security review 2026-12-21: five wrong
#: tries every 30 s from anywhere kept a clinician from logging in with the right one);
#: the address is the socket's peer unless MNS_FORWARDED_ALLOW_IPS names a proxy (mns
#: serve), so behind an unnamed proxy every client is the proxy's and the lockout the name's
_failures: dict[tuple[str, str], tuple[int, float]] = {}
#: names whose failures are counted at once; past it the lapsed ones are forgotten, then
#: the oldest (a stream of made-up names must not grow the process without bound)
MAX_TRACKED_NAMES = 10_000


def _count_failure(name: tuple[str, str], n: int) -> None:
    now = time.monotonic()
    _failures.pop(name, None)  # re-inserted last: the dict's order is the failures' age
    _failures[name] = (n, now + LOCKOUT_S)
    if len(_failures) > MAX_TRACKED_NAMES:
        for k in [k for k, (_, until) in _failures.items() if until <= now]:
            del _failures[k]
        while len(_failures) > MAX_TRACKED_NAMES:
            del _failures[next(iter(_failures))]


class TokenOut(BaseModel):
    access_token: str
    token_type: str = Field(default="bearer", description='always "bearer"')
    expires_in: int = Field(description="lifetime of the token, s")


class LoginIn(Strict):
    username: str = Field(min_length=1, max_length=64)
    password: str = Field(min_length=1, max_length=1024)
    continue_login: bool = Field(
        default=False,
        description="renew this browser's login (the pages' \"stay logged in\"): go on "
        "with the login of its session cookie, or be refused (409 login_not_continued; "
        "503 storage_unavailable when the server cannot tell) and change nothing, never "
        "start a new login, which would lose a lease the old one holds",
    )


LOGIN_DESCRIPTION = (
    "an opaque name of the login (one per password login; the same after a refresh or a "
    "renewal): a page tells its own login from a newer one in the same cookie"
)


class SessionOut(BaseModel):
    user: str
    role: str
    csrf_token: str = Field(description="send it back in X-CSRF-Token on POST/PUT/DELETE")
    expires_in: int = Field(description="lifetime of the session, s")
    continued: bool = Field(
        default=False,
        description="true: the login of this browser's session cookie goes on (a lease "
        "it holds stays held); false: a new login",
    )
    login: str = Field(default="", description=LOGIN_DESCRIPTION)


class MeOut(BaseModel):
    user: str
    role: str
    expires_in: int = Field(
        description="seconds until the credential of this request expires (the session "
        "cookie, or the bearer token); a browser renews its session by logging in again "
        "(POST /auth/login: the same login goes on, a lease it holds stays held), a script "
        "its token by POST /auth/refresh"
    )
    login: str = Field(default="", description=LOGIN_DESCRIPTION)


#: password checks at once: argon2id takes 64 MiB and a core's tens of milliseconds each,
#: so a burst of logins (made-up ones included) waits here, not in memory and every core
#: (a thread's semaphore: the checks run on Starlette's threads, whatever the event loop;
#: the login checks of requests read on threads of their own, app/db.py)
MAX_HASHING = 2
_hashing = threading.BoundedSemaphore(MAX_HASHING)


def _authenticate(db, name: str, password: str) -> tuple[auth.User, str] | None:
    with _hashing:
        return auth.check_credentials(db, name, password)


class _NameTurns:
    """One password check at a time per user name, so the failure count each reads is
    the one the last check left (concurrent attempts all read 0 and all were checked);
    a name's lock is dropped when nobody waits on it (made-up names do not pile up)."""

    def __init__(self) -> None:
        self._locks: dict[str, tuple[asyncio.Lock, int]] = {}

    @contextlib.asynccontextmanager
    async def turn(self, name: str) -> AsyncIterator[None]:
        lock, users = self._locks.get(name, (None, 0))
        if lock is None:
            lock = asyncio.Lock()
        self._locks[name] = (lock, users + 1)
        try:
            async with lock:
                yield
        finally:
            lock, users = self._locks[name]
            if users <= 1:
                del self._locks[name]
            else:
                self._locks[name] = (lock, users - 1)


_turns = _NameTurns()


def client_address(request: Request) -> str:
    return request.client.host if request.client else ""


async def _check_password(db, name: str, password: str, client: str = "") -> tuple[auth.User, str]:
    """(user, login generation), or 401 / 429; a run of failures from ``client`` slows
    the name down there."""
    key = (name, client)
    async with _turns.turn(name):
        n, until = _failures.get(key, (0, 0.0))
        if n >= MAX_FAILURES and time.monotonic() < until:
            raise ApiError(
                429,
                "busy",
                f"too many failed logins for {name!r} from this address; wait {LOCKOUT_S:.0f} s",
            )
        found = await run_in_threadpool(_authenticate, db, name, password)
        if found is None:
            _count_failure(key, n + 1 if n < MAX_FAILURES else 1)
            raise ApiError(401, "not_authenticated", "wrong user name or password")
        _failures.pop(key, None)
        return found


@router.post("/token", response_model=TokenOut, responses=errors(401, 422, 429))
async def token(
    request: Request,
    form: Annotated[OAuth2PasswordRequestForm, Depends()],
    db: Db,
    settings: AppSettings,
    au: Audit,
) -> TokenOut:
    """OAuth2 password flow: form fields ``username``, ``password``."""
    if len(form.username) > auth.MAX_NAME:
        # no user has such a name: refused before the password check, the failure count
        # and the name's lockout, and audited as a refusal with no login (rate-bounded)
        request.state.audit_params = {"username_chars": len(form.username)}
        raise ApiError(
            422,
            "invalid",
            f"username: at most {auth.MAX_NAME} characters; got {len(form.username)}",
        )
    request.state.audit_params = {"username": form.username}
    request.state.audit_user = form.username
    user, gen = await _check_password(db, form.username, form.password, client_address(request))
    request.state.user = user
    tok, exp = auth.make_token(
        settings.signing_key(), user, "access", settings.token_expire_s, gen=gen
    )
    await au.ok({"username": user.name}, "token issued")
    return TokenOut(access_token=tok, expires_in=exp)


@router.post("/refresh", response_model=TokenOut, responses=errors(401))
async def refresh(
    request: Request,
    settings: AppSettings,
    db: Db,
    bearer: Annotated[str | None, Depends(oauth2)],
    au: Audit,
) -> TokenOut:
    """A fresh bearer token for a valid (unexpired) bearer token or session of a login
    that stands (not logged out, no password change since), younger than
    ``login_max_s``; the token expires with the login at the latest."""
    user, claims, _ = await resolve_user(settings, db, bearer, request.cookies.get(SESSION_COOKIE))
    auth_time = int(claims.get("auth_time", claims.get("iat", 0)))
    left = auth_time + settings.login_max_s - time.time()
    if left < 1.0:
        raise ApiError(
            401,
            "token_expired",
            f"this login is older than {settings.login_max_s / 3600:g} h; log in again",
        )
    tok, exp = auth.make_token(
        settings.signing_key(),
        user,
        "access",
        min(settings.token_expire_s, left),
        sid=user.login,  # the same login: a lease it holds stays its own
        gen=str(claims.get("gen", "")),
        auth_time=auth_time,
    )
    request.state.user = user
    # a credential issued, as /auth/token's is (security review 2026-12-21: unaudited)
    await au.ok({"username": user.name}, "token refreshed")
    return TokenOut(access_token=tok, expires_in=exp)


def _same_browser_login(request: Request, settings: Any, name: str, gen: str) -> str | None:
    """The login (``sid``) of this browser's session cookie if it is ``name``'s, of the
    user's current generation and still good (within the STOP grace): logging in again
    in one browser continues its login, so a lease one of its tabs holds stays held (the
    lease is bound to the login).  A login ended by a logout is not continued (the
    logout wiped this browser's cookie anyway)."""
    old = request.cookies.get(SESSION_COOKIE)
    if not old:
        return None
    try:
        claims = auth.decode_token(settings.signing_key(), old, "session", settings.stop_grace_s)
    except auth.AuthError:
        return None
    sid = claims.get("sid")
    same = claims.get("sub") == name and str(claims.get("gen", "")) == gen
    return str(sid) if same and sid else None


@router.post("/login", response_model=SessionOut, responses=errors(401, 409, 429, 503))
async def login(
    request: Request, body: LoginIn, response: Response, db: Db, settings: AppSettings, au: Audit
) -> SessionOut:
    """Browser login: sets the HttpOnly session cookie and the CSRF cookie."""
    request.state.audit_user = body.username
    user, gen = await _check_password(db, body.username, body.password, client_address(request))
    request.state.user = user
    csrf = secrets.token_urlsafe(24)
    sid = _same_browser_login(request, settings, user.name, gen)
    unknown = False
    if sid is not None:
        try:
            state = await db.read(auth.login_state, db, user.name, sid, wait_s=USER_READ_WAIT_S)
        except (sqlite3.Error, TimeoutError):
            state, unknown = None, True  # cannot tell whether it was logged out: a new login
        if state is None or state.ended:
            sid = None  # a login that was logged out is not taken up again
    if body.continue_login and sid is None:
        if unknown:
            raise ApiError(
                503,
                "storage_unavailable",
                "the user database cannot tell whether this browser's login still stands; "
                "try again (nothing was changed)",
            )
        raise ApiError(
            409,
            "login_not_continued",
            f"this browser has no login of {user.name} that still stands to go on with; "
            "log in again (a lease the old login held is lost)",
        )
    continued = sid is not None
    sid = sid or secrets.token_hex(8)
    tok, exp = auth.make_token(
        settings.signing_key(), user, "session", settings.session_expire_s, csrf, sid=sid, gen=gen
    )
    # the cookie outlives the session by the STOP grace so an expired page can still stop
    max_age = exp + int(settings.stop_grace_s)
    common = {"samesite": "strict", "secure": settings.cookie_secure, "path": "/"}
    response.set_cookie(SESSION_COOKIE, tok, max_age=max_age, httponly=True, **common)  # type: ignore[arg-type]
    response.set_cookie(CSRF_COOKIE, csrf, max_age=max_age, httponly=False, **common)  # type: ignore[arg-type]
    await au.ok({"username": user.name}, "session opened")
    return SessionOut(
        user=user.name, role=user.role, csrf_token=csrf, expires_in=exp, continued=continued,
        login=auth.login_id(sid),
    )  # fmt: skip


@router.post("/logout", status_code=204, responses=errors(503))
async def logout(
    request: Request,
    settings: AppSettings,
    db: Db,
    worker: Live,
    au: Audit,
    bearer: Annotated[str | None, Depends(oauth2)],
) -> Response:
    """Ends this login (the bearer token's, or the session cookie's with its
    ``X-CSRF-Token``): its tokens are refused from now on (``login_ended``), but for a
    STOP, which they may still send until they expire; a lease this login holds is
    released (a move in progress comes to a controlled stop).  Clears the session
    cookies in any case; a cookie without its CSRF token only clears them (another
    page of the site must not end a login and stop a move)."""
    out: Response = Response(status_code=204)
    user = None
    try:
        user, claims, via = await resolve_user(
            settings, db, bearer, request.cookies.get(SESSION_COOKIE)
        )
    except ApiError as exc:
        if exc.status == 503:  # not known to have ended: say so, and clear the cookies
            out = JSONResponse({"detail": exc.detail()}, status_code=503)
    if user is not None and via == "cookie" and not csrf_ok(request, claims):
        user = None  # cookies cleared, the login left as it is
    if user is not None:
        request.state.user = user
        # every token of this login was issued by now and lives at most its lifetime;
        # after that the row is of no use (a refresh of an ended login is refused)
        lifetime = max(settings.session_expire_s, settings.token_expire_s)
        until = time.time() + lifetime + settings.stop_grace_s
        try:
            await db.run(auth.end_login, db, user.name, user.login, until)
        except Exception as exc:  # noqa: BLE001 - the disk: the login is not ended
            out = JSONResponse(
                {
                    "detail": {
                        "code": "storage_unavailable",
                        "message": f"the logout cannot be stored ({exc}); the login "
                        "stands until it expires",
                    }
                },
                status_code=503,
            )
        else:
            lease = (worker.state or {}).get("lease") or {}
            if lease.get("holder") == user.name:  # this login's, or the worker refuses
                with contextlib.suppress(ApiError):
                    await call_worker(worker, "release", from_login(user))
            await au.ok({}, "login ended (logged out)", status=204, required=False)
    return _cookies_cleared(out)


def _cookies_cleared(out: Response) -> Response:
    out.delete_cookie(SESSION_COOKIE, path="/")
    out.delete_cookie(CSRF_COOKIE, path="/")
    return out


class PasswordIn(Strict):
    old_password: str = Field(min_length=1, max_length=1024)
    new_password: str = Field(min_length=auth.MIN_PASSWORD, max_length=1024)


@router.post("/password", status_code=204, responses=errors(401, 403, 422, 429))
async def change_password(
    request: Request, body: PasswordIn, user: CurrentUser, db: Db, au: Audit
) -> Response:
    """Change one's own password (the old one is checked as at a login, with its lockout;
    a wrong one is 403 ``wrong_password``): every login of
    the user ends, this one included; log in again with the new one.  A lease one of
    them holds lapses for want of heartbeats (a move comes to a controlled stop): the
    change is also how a user shuts out a login that is not theirs."""
    request.state.audit_params = {}
    if body.new_password == body.old_password:
        raise ApiError(422, "invalid", "the new password is the old one")
    try:
        await _check_password(db, user.name, body.old_password, client_address(request))
    except ApiError as exc:
        if exc.status != 401:
            raise
        # its own code: a 401 would read as "this login is not good" (log in again)
        raise ApiError(403, "wrong_password", "the current password is wrong") from exc
    await au.begin({})
    await run_in_threadpool(auth.set_password, db, user.name, body.new_password)
    await au.ok({}, "password changed; every login of the user ended", status=204)
    return _cookies_cleared(Response(status_code=204))


@router.get("/me", response_model=MeOut, responses=errors(401))
async def me(request: Request, user: CurrentUser) -> MeOut:
    claims = request.state.claims
    left = float(claims.get("exp", 0)) - time.time()
    sid = str(claims.get("sid") or "")
    return MeOut(
        user=user.name, role=user.role, expires_in=max(0, int(left)),
        login=auth.login_id(sid) if sid else "",
    )  # fmt: skip
