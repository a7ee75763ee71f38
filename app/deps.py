"""FastAPI dependencies: who is asking, may they, and the handles routes hand over to.

Aliases for route signatures: ``CurrentUser`` (any role), ``Clinician``, ``Service``,
``Admin``, ``Operator`` (clinician or service; admin may hold the lease after a
takeover), ``ServiceOrAdmin``, ``StopUser`` (any role; a token expired less than
``stop_grace_s`` ago still counts), ``LeaseHolder`` (the user in control), ``Live``
(the worker), ``Db``, ``Cfg``, ``Audit``.

A bearer token wins over the cookie.  A cookie-authenticated request that changes state
must carry ``X-CSRF-Token`` equal to the token issued at login (double submit, the hash
of which is bound into the session JWT).
"""

from __future__ import annotations

import hmac
import time
from typing import Annotated, Any

from fastapi import Depends, Request, Response
from fastapi.security import OAuth2PasswordBearer
from starlette.concurrency import run_in_threadpool

from app import audit
from app.auth import AuthError, User, csrf_hash, decode_token, get_user
from app.db import Database
from app.errors import ApiError
from app.settings import Settings
from app.worker import WorkerClient, WorkerRefused, WorkerUnavailable

SESSION_COOKIE = "mns_session"
CSRF_COOKIE = "mns_csrf"
CSRF_HEADER = "X-CSRF-Token"
SAFE_METHODS = ("GET", "HEAD", "OPTIONS")

oauth2 = OAuth2PasswordBearer(tokenUrl="/api/v1/auth/token", auto_error=False)


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_db(request: Request) -> Database:
    return request.app.state.db


def get_worker(request: Request) -> WorkerClient:
    return request.app.state.worker


def get_cfg(request: Request) -> Any:
    return request.app.state.cfg


Db = Annotated[Database, Depends(get_db)]
Live = Annotated[WorkerClient, Depends(get_worker)]
Cfg = Annotated[Any, Depends(get_cfg)]
AppSettings = Annotated[Settings, Depends(get_settings)]


def resolve_user(
    settings: Settings,
    db: Database,
    bearer: str | None,
    cookie: str | None,
    *,
    leeway_s: float = 0.0,
) -> tuple[User, dict[str, Any], str]:
    """(user, claims, "bearer"|"cookie") or raises ApiError 401."""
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
    user = get_user(db, str(claims["sub"]))
    if user is None:
        raise ApiError(401, "not_authenticated", "this user no longer exists")
    return user, claims, via


def _authenticate(request: Request, bearer: str | None, leeway_s: float, csrf: bool) -> User:
    settings: Settings = request.app.state.settings
    user, claims, via = resolve_user(
        settings,
        request.app.state.db,
        bearer,
        request.cookies.get(SESSION_COOKIE),
        leeway_s=leeway_s,
    )
    request.state.user = user
    if via == "cookie" and csrf and request.method not in SAFE_METHODS:
        sent = request.headers.get(CSRF_HEADER, "")
        if not sent or not hmac.compare_digest(csrf_hash(sent), str(claims.get("csrf", ""))):
            raise ApiError(403, "csrf", f"the {CSRF_HEADER} header is missing or wrong")
    return user


async def current_user(request: Request, bearer: Annotated[str | None, Depends(oauth2)]) -> User:
    return _authenticate(request, bearer, 0.0, csrf=True)


async def stop_user(request: Request, bearer: Annotated[str | None, Depends(oauth2)]) -> User:
    """STOP must never be refused for a login that lapsed minutes ago, nor for CSRF: a
    forged stop is a nuisance (audited), a refused one a hazard.  SameSite=Strict on the
    cookie keeps other sites from sending it anyway."""
    grace = request.app.state.settings.stop_grace_s
    return _authenticate(request, bearer, grace, csrf=False)


CurrentUser = Annotated[User, Depends(current_user)]
StopUser = Annotated[User, Depends(stop_user)]


def require(*roles: str):
    async def check(user: CurrentUser) -> User:
        if user.role not in roles:
            raise ApiError(
                403, "forbidden", f"this needs the role {' or '.join(roles)}; you are {user.role}"
            )
        return user

    return check


Clinician = Annotated[User, Depends(require("clinician"))]
Service = Annotated[User, Depends(require("service"))]
Admin = Annotated[User, Depends(require("admin"))]
Operator = Annotated[User, Depends(require("clinician", "service", "admin"))]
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


async def call_worker(worker: WorkerClient, kind: str, payload: dict[str, Any]) -> Any:
    """Hand a command to the live loop; its refusals become ApiErrors."""
    try:
        return await worker.call(kind, payload)
    except WorkerRefused as exc:
        raise ApiError(exc.status, exc.code, exc.message, **exc.extra) from exc
    except WorkerUnavailable as exc:
        raise ApiError(503, "unavailable", str(exc)) from exc


class Auditor:
    """Writes the accepted command's row before the route returns its answer."""

    def __init__(self, request: Request, response: Response) -> None:
        self.request = request
        self.response = response

    async def ok(self, params: Any, result: Any, status: int = 200) -> int:
        user = getattr(self.request.state, "user", None)
        state = self.request.app.state.worker.state if self.request.app.state.worker else None
        sim = state.get("time_s") if state else None
        row = await run_in_threadpool(
            audit.append,
            self.request.app.state.db,
            user=getattr(user, "name", None),
            role=getattr(user, "role", None),
            action=audit.action_of(self.request),
            params=params,
            status=status,
            result=result,
            sim_time_s=sim,
        )
        self.response.headers["X-Audit-Id"] = str(row)
        return row


Audit = Annotated[Auditor, Depends(Auditor)]


def now_s() -> float:
    return time.time()
