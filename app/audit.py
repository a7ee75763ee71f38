"""The audit trail: every accepted and refused command, appended before the answer leaves.

A row holds who (user, role), when (UTC, and the simulated time when known), what (the
action and its parameters, passwords removed) and the result (HTTP status and words).
The web process appends with ``synchronous=FULL``; the worker appends its own events
(lease lost, faults) as user ``supervisor``.

Write-ahead for commands that change the machine: :func:`begin` appends the row
(status 0, result ``pending``) *before* the command is handed to the live loop and
:func:`finish` fills in the outcome.  A command whose row cannot be written is not
executed (the route answers 503 ``audit_unavailable``); a process killed between the
two leaves a ``pending`` row, which says truthfully that the command was submitted and
its outcome is unknown.  STOP is the exception (docs/reliability.md): it is executed
first and audited after; a row that cannot be written then is kept in memory
(:data:`_deferred`), raised as an alarm, and written, marked "recorded late", with the
next row that can be.
"""

from __future__ import annotations

import asyncio
import json
import logging
import sqlite3
import threading
import time
from collections.abc import Callable
from typing import Any

from fastapi import Request

from app.db import Database

SECRET_KEYS = {"password", "new_password", "access_token", "token", "csrf_token"}
#: parts of a key that mark its value as a secret, misspelt or abbreviated ones included
#: (``old_pasword``, ``passwd``, ``pwd``, ``refresh_token``, ``client_secret``)
SECRET_PARTS = ("pass", "pwd", "secret", "token")


def _secret(key: Any) -> bool:
    k = str(key).lower()
    return key in SECRET_KEYS or any(part in k for part in SECRET_PARTS)


MAX_PARAMS = 4000
#: the longest ``user`` a row keeps (a user name has at most 64 characters; a longer
#: one is cut, marked with "...")
MAX_USER = 64
PENDING = "pending: accepted for execution, outcome not yet known"
#: rows that could not be written (STOP, supervisor events), oldest first; bounded
_deferred: list[tuple[Any, ...]] = []
_deferred_lock = threading.Lock()
MAX_DEFERRED = 10000
log = logging.getLogger("mns.audit")

_INSERT = (
    "INSERT INTO audit (user, role, action, params, status, result, sim_time_s, time_utc) "
    "VALUES (?, ?, ?, ?, ?, ?, ?, ?)"
)


def now_utc() -> str:
    """The audit trail's wall time, as the table's default writes it (ms, UTC)."""
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"


class AuditFailed(Exception):
    """The audit trail could not be written (the database refused the row)."""


def _clean(params: Any) -> Any:
    if isinstance(params, dict):
        return {k: ("***" if _secret(k) else _clean(v)) for k, v in params.items()}
    if isinstance(params, list):
        return [_clean(v) for v in params]
    return params


def append(
    db: Database,
    *,
    user: str | None,
    role: str | None,
    action: str,
    params: Any,
    status: int,
    result: Any,
    sim_time_s: float | None = None,
    defer_on_failure: bool = False,
    time_utc: str | None = None,
) -> int:
    """Append one row; durable when this returns.  Returns the row id.

    ``time_utc`` is when the event happened (default: now); a row queued behind a slow
    disk, or kept and written late, keeps it.  Raises :class:`AuditFailed` if the
    database refuses it; with ``defer_on_failure`` the row is kept and written (marked
    "recorded late") with the next one that can be.
    """
    p = json.dumps(_clean(params), default=str)
    if len(p) > MAX_PARAMS:
        p = json.dumps({"truncated": p[:MAX_PARAMS]})
    r = result if isinstance(result, str) else json.dumps(result, default=str)
    if user is not None and len(user) > MAX_USER:
        user = user[: MAX_USER - 3] + "..."
    row = (user, role, action, p, int(status), r[:MAX_PARAMS], sim_time_s, time_utc or now_utc())
    try:
        flush_deferred(db)
        cur = db.execute(_INSERT, row)
    except sqlite3.Error as exc:
        log.error("audit row not written (%s): %s %s by %s -> %s", exc, action, p, user, r)
        if defer_on_failure:
            utc = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
            words = f"recorded late (at {utc} the trail failed: {exc}): {row[5]}"
            with _deferred_lock:
                _deferred.append((*row[:5], words, *row[6:]))
                dropped = len(_deferred) - MAX_DEFERRED
                if dropped > 0:
                    del _deferred[:dropped]
                    log.error("%d deferred audit rows dropped (%d kept)", dropped, MAX_DEFERRED)
        raise AuditFailed(str(exc)) from exc
    return int(cur.lastrowid or 0)


def flush_deferred(db: Database) -> int:
    """Write the rows kept while the trail failed; raises sqlite3.Error if it still does."""
    n = 0
    while True:
        with _deferred_lock:
            if not _deferred:
                return n
            row = _deferred[0]
        db.execute(_INSERT, row)
        with _deferred_lock:
            if _deferred and _deferred[0] is row:
                _deferred.pop(0)
        n += 1


def flush_deferred_quietly(db: Database) -> int:
    """:func:`flush_deferred` at a close: the rows kept while the trail failed are written
    if it works again (a STOP's row would be lost with the process otherwise); what
    still fails is logged, not raised."""
    try:
        return flush_deferred(db)
    except sqlite3.Error as exc:
        log.error("%d deferred audit rows not written at close: %s", deferred_count(), exc)
        return 0


def deferred_count() -> int:
    with _deferred_lock:
        return len(_deferred)


def begin(
    db: Database,
    *,
    user: str | None,
    role: str | None,
    action: str,
    params: Any,
    sim_time_s: float | None = None,
    time_utc: str | None = None,
) -> int:
    """Write-ahead row of a command about to be executed (status 0, ``pending``)."""
    return append(
        db,
        user=user,
        role=role,
        action=action,
        params=params,
        status=0,
        result=PENDING,
        sim_time_s=sim_time_s,
        time_utc=time_utc,
    )


def finish(db: Database, row_id: int, status: int, result: Any, params: Any = None) -> None:
    """The outcome of a :func:`begin` row (and its final parameters, if given); raises
    :class:`AuditFailed`."""
    r = result if isinstance(result, str) else json.dumps(result, default=str)
    sets, args = "status = ?, result = ?", [int(status), r[:MAX_PARAMS]]
    if params is not None:
        p = json.dumps(_clean(params), default=str)
        if len(p) > MAX_PARAMS:
            p = json.dumps({"truncated": p[:MAX_PARAMS]})
        sets += ", params = ?"
        args.append(p)
    try:
        db.execute(f"UPDATE audit SET {sets} WHERE id = ?", (*args, int(row_id)))
    except sqlite3.Error as exc:
        log.error("audit row %s not completed (%s): %s", row_id, exc, r)
        raise AuditFailed(str(exc)) from exc


#: the longest path an audit row keeps (the server takes request lines of about 16 kB)
MAX_ACTION = 200


def action_of(request: Request) -> str:
    path = request.url.path.removeprefix("/api/v1")
    if len(path) > MAX_ACTION:
        path = f"{path[:MAX_ACTION]}... ({len(path)} characters)"
    return f"{request.method} {path}"


#: database writes an answer stopped waiting for, kept referenced until they end
_LATE: set[asyncio.Future] = set()


async def within(
    fut: asyncio.Future,
    wait_s: float,
    late: Callable[[asyncio.Future], None] | None = None,
) -> tuple[bool, Any]:
    """``(True, result)`` if ``fut`` ends within ``wait_s`` (its exception raised here),
    else ``(False, None)``: it goes on, kept referenced; when it ends its exception is
    logged and ``late(fut)`` runs.  For an answer that must not wait on a hung disk."""

    def ended(f: asyncio.Future) -> None:
        _LATE.discard(f)
        if f.cancelled():
            return
        exc = f.exception()
        if exc is not None:
            log.error("a database write that was answered before it ended failed: %s", exc)
        if late is not None:
            late(f)

    try:
        return True, await asyncio.wait_for(asyncio.shield(fut), wait_s)
    except TimeoutError:
        _LATE.add(fut)
        fut.add_done_callback(ended)
        return False, None
    except BaseException:  # the waiting request was cancelled: the write still counts
        if not fut.done():
            _LATE.add(fut)
            fut.add_done_callback(ended)
        raise


def record_refusal(
    request: Request, params: Any, status: int, detail: Any, time_utc: str | None = None
) -> int | None:
    """The refusal's row: completes the request's write-ahead row if it has one.  A
    refusal that cannot be audited is still answered (nothing was executed); None then."""
    db: Database | None = getattr(request.app.state, "db", None)
    if db is None:
        return None
    user = getattr(request.state, "user", None)
    name = getattr(user, "name", None) or getattr(request.state, "audit_user", None)
    role = getattr(user, "role", None)
    text = detail if isinstance(detail, str) else json.dumps(detail, default=str)
    # a command the live loop had, then died or went silent on, was not refused
    unknown = isinstance(detail, dict) and bool(detail.get("outcome_unknown"))
    head = "outcome unknown" if unknown else "refused"
    begun = getattr(request.state, "audit_row", None)
    try:
        if begun is not None:
            finish(db, begun, status, f"{head}: {text}")
            return int(begun)
        return append(
            db,
            user=name,
            role=role,
            action=action_of(request),
            params=params,
            status=status,
            result=f"{head}: {text}",
            time_utc=time_utc,
        )
    except AuditFailed:
        return None


def page(db: Database, *, before: int | None, limit: int, user: str | None, action: str | None):
    """Newest first; ``before`` is the id to page back from."""
    where: list[str] = []
    args: list[Any] = []
    if before is not None:
        where.append("id < ?")
        args.append(before)
    if user:
        where.append("user = ?")
        args.append(user)
    if action:
        where.append("action LIKE ?")
        args.append(f"%{action}%")
    sql = "SELECT * FROM audit"
    if where:
        sql += " WHERE " + " AND ".join(where)
    sql += " ORDER BY id DESC LIMIT ?"
    args.append(limit)
    rows = db.query(sql, args)
    for r in rows:
        try:
            r["params"] = json.loads(r["params"])
        except ValueError:
            pass
    return rows
