"""Errors as JSON ``{"detail": {"code", "message"}}`` with stable codes (CONTRACT.md).

Codes: ``not_authenticated``, ``token_expired``, ``forbidden``, ``csrf``, ``lease_required``,
``lease_held``, ``stop_latched``, ``stopping``, ``unreachable``, ``limit``, ``invalid``,
``not_found``, ``conflict``, ``busy``, ``unavailable``; for the fault catalogue
(docs/reliability.md): ``audit_unavailable`` (503: the command could not be audited and
was not executed), ``storage_unavailable`` (503: the database refused a write),
``stale_command`` (409: overtaken by a newer command of the lease), ``idempotency_mismatch``
(422: an ``Idempotency-Key`` reused for another command), ``internal`` (500: an
unexpected error in the server, logged with its traceback; a command whose write-ahead
row was written is on record with its outcome unknown).  Every refused state-changing
request is written to the audit trail by the handlers here before the answer goes out
(if the trail itself has failed, the refusal is still answered and logged).
"""

from __future__ import annotations

import asyncio
import json
import logging
import sqlite3
import time
from collections.abc import Callable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.lease import Refused

_STATUS_CODES = {
    400: "invalid",
    401: "not_authenticated",
    403: "forbidden",
    404: "not_found",
    405: "invalid",
    409: "conflict",
    413: "invalid",
    415: "invalid",
    422: "invalid",
    423: "stop_latched",
    429: "busy",
}


class ApiError(Refused):
    """An answer other than success, with a stable code and words for a person (the
    HTTP side of :class:`app.lease.Refused`: the same status, code, message, extra)."""

    def detail(self) -> dict[str, Any]:
        return {"code": self.code, "message": self.message, **self.extra}


#: the largest refused body whose JSON the audit row keeps (its params are cut at 4000
#: characters anyway), bytes
MAX_PARSED_BODY = 64 * 1024


#: the paths whose bodies carry passwords, and the keys of theirs a refusal's audit row
#: keeps the values of: any other key's value (a misspelt ``old_pasword`` too) is masked
CREDENTIAL_PATHS = ("/api/v1/auth/", "/api/v1/users")
CREDENTIAL_SAFE_KEYS = frozenset({"username", "name", "role"})


def _raw_params(request: Request) -> dict[str, Any]:
    given = getattr(request.state, "audit_params", None)
    if given is not None:
        return given
    body = getattr(request, "_body", None)
    if not body:
        return dict(request.query_params)
    if len(body) > MAX_PARSED_BODY:  # not parsed again on the loop for an audit row
        return {"body_bytes": len(body)}
    try:
        data = json.loads(body)
    except (ValueError, UnicodeDecodeError):
        return {"body_bytes": len(body)}
    if not isinstance(data, dict):
        data = {"body": data}
    if request.url.path.startswith(CREDENTIAL_PATHS):
        data = {
            k: (v if k in CREDENTIAL_SAFE_KEYS and isinstance(v, str) else "***")
            for k, v in data.items()
        }
    return data


#: how long a refusal's answer waits for its audit row, s (it is written all the same)
REFUSAL_AUDIT_WAIT_S = 0.5
#: refusals of requests with no login (wrong paths, no token) audited at most this many a
#: second, in bursts of at most ANON_BURST: past it they are counted and the count named in
#: the next row written, so anyone who can reach the port cannot fill the disk with rows
ANON_ROWS_PER_S, ANON_BURST = 5.0, 50.0
_anon = {"tokens": ANON_BURST, "at": 0.0}


def _anonymous_row_allowed(request: Request) -> bool:
    # a failed login names its user (audit_user) but is not one: its rows are bounded as
    # any anonymous refusal's (security review 2026-12-21: 300 wrong passwords wrote 300
    # fsync'd rows in 1.5 s, holding up the write-ahead rows of real commands)
    if getattr(request.state, "user", None) is not None:
        return True
    now = time.monotonic()
    _anon["tokens"] = min(ANON_BURST, _anon["tokens"] + (now - _anon["at"]) * ANON_ROWS_PER_S)
    _anon["at"] = now
    if _anon["tokens"] < 1.0:
        return False
    _anon["tokens"] -= 1.0
    return True


#: the most refusals' rows waiting for a hung disk; past it a refusal (which executed
#: nothing) is logged, counted and named in the next row written, not queued
MAX_QUEUED_REFUSALS = 1000
_refusals = {"queued": 0, "skipped": 0}


async def _audit_refusal(request: Request, status: int, detail: Any) -> int | None:
    """The refusal's audit row, written on the database's own threads: a disk that hangs
    holds up neither the event loop (and STOP with it) nor this answer past
    ``REFUSAL_AUDIT_WAIT_S`` (then no ``X-Audit-Id``; the row is written when it can)."""
    if request.method in ("GET", "HEAD", "OPTIONS"):
        return None
    db = getattr(request.app.state, "db", None)
    if db is None:
        return None
    from app.audit import now_utc, record_refusal

    if not _anonymous_row_allowed(request):
        _refusals["skipped"] += 1
        return None

    params, when = _raw_params(request), now_utc()

    def write(skipped: dict[str, int]) -> int | None:
        return record_refusal(request, {**params, **skipped}, status, detail, time_utc=when)

    what = f"{request.method} {request.url.path} {status}"
    return await queue_refusal_row(db, write, what, detail)


async def queue_refusal_row(
    db: Any,
    write: Callable[[dict[str, int]], int | None],
    what: str,
    detail: Any,
    count: int = 1,
) -> int | None:
    """Queue a refusal's row (``write(extra_params)`` on the database's writing thread)
    and wait ``REFUSAL_AUDIT_WAIT_S`` at most for its id.  Shared by the HTTP refusals and
    the telemetry socket's (its refused heartbeats): past ``MAX_QUEUED_REFUSALS`` waiting
    rows a refusal is logged and counted instead (``count``: the refusals the row stood
    for), the count named in the next row."""
    from app.audit import within

    if _refusals["queued"] >= MAX_QUEUED_REFUSALS:
        _refusals["skipped"] += count
        logging.getLogger("mns.audit").error(
            "refusal not audited (the disk is not keeping up): %s -> %s", what, detail
        )
        return None
    skipped: dict[str, int] = {}
    if _refusals["skipped"]:
        skipped = {"refusals_not_audited_before": _refusals["skipped"]}
        _refusals["skipped"] = 0
    _refusals["queued"] += 1
    fut = asyncio.ensure_future(db.run(write, skipped))
    fut.add_done_callback(lambda _: _refusals.__setitem__("queued", _refusals["queued"] - 1))
    done, row = await within(fut, REFUSAL_AUDIT_WAIT_S)
    return row if done else None


async def _response(request: Request, status: int, detail: Any, headers: dict | None = None):
    audit_id = await _audit_refusal(request, status, detail)
    headers = dict(headers or {})
    if audit_id is not None:
        headers["X-Audit-Id"] = str(audit_id)
    return JSONResponse({"detail": jsonable_encoder(detail)}, status, headers=headers)


def install(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError):
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        return await _response(request, exc.status, exc.detail(), headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        if isinstance(exc.detail, dict) and "code" in exc.detail:
            detail = exc.detail
        else:
            code = _STATUS_CODES.get(exc.status_code, "error")
            detail = {"code": code, "message": str(exc.detail)}
        return await _response(request, exc.status_code, detail, getattr(exc, "headers", None))

    @app.exception_handler(sqlite3.Error)
    async def _storage_error(request: Request, exc: sqlite3.Error):
        logging.getLogger("mns.storage").error(
            "%s %s: database error: %s", request.method, request.url.path, exc
        )
        detail = {"code": "storage_unavailable", "message": f"the database refused it: {exc}"}
        return await _response(request, 503, detail)

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, exc: Exception):
        # Starlette's outermost middleware calls this (then re-raises for the server's
        # log): the answer is JSON as every other, and the write-ahead row is completed
        logging.getLogger("mns.server").error(
            "%s %s: unexpected error", request.method, request.url.path, exc_info=exc
        )
        detail: dict[str, Any] = {
            "code": "internal",
            "message": f"internal error ({type(exc).__name__}); it is in the server log",
        }
        if getattr(request.state, "audit_row", None) is not None:
            detail["message"] += "; the command's outcome is not known (see /state)"
            detail["outcome_unknown"] = True
        try:
            return await _response(request, 500, detail)
        except Exception:  # noqa: BLE001 - the answer goes out whatever the trail does
            logging.getLogger("mns.audit").exception("the internal error's row not written")
            return JSONResponse({"detail": detail}, 500)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        # the input is not echoed: it may be a password
        raw = [
            {k: v for k, v in e.items() if k not in ("input", "ctx", "url")} for e in exc.errors()
        ]
        errors = jsonable_encoder(raw, custom_encoder={Exception: str})
        parts = []
        for e in errors[:5]:
            loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body")
            parts.append(f"{loc}: {e.get('msg', 'invalid')}" if loc else e.get("msg", "invalid"))
        detail = {
            "code": "invalid",
            "message": "; ".join(parts) or "invalid input",
            "errors": errors,
        }
        return await _response(request, 422, detail)
