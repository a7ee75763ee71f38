"""The audit trail: every accepted and refused command, appended before the answer leaves.

A row holds who (user, role), when (UTC, and the simulated time when known), what (the
action and its parameters, passwords removed) and the result (HTTP status and words).
The web process appends with ``synchronous=FULL``; the worker appends its own events
(lease lost, faults) as user ``supervisor``.
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import Request

from app.db import Database

SECRET_KEYS = {"password", "new_password", "access_token", "token", "csrf_token"}
MAX_PARAMS = 4000


def _clean(params: Any) -> Any:
    if isinstance(params, dict):
        return {k: ("***" if k in SECRET_KEYS else _clean(v)) for k, v in params.items()}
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
) -> int:
    """Append one row; durable when this returns.  Returns the row id."""
    p = json.dumps(_clean(params), default=str)
    if len(p) > MAX_PARAMS:
        p = json.dumps({"truncated": p[:MAX_PARAMS]})
    r = result if isinstance(result, str) else json.dumps(result, default=str)
    cur = db.execute(
        "INSERT INTO audit (user, role, action, params, status, result, sim_time_s) "
        "VALUES (?, ?, ?, ?, ?, ?, ?)",
        (user, role, action, p, int(status), r[:MAX_PARAMS], sim_time_s),
    )
    return int(cur.lastrowid or 0)


def action_of(request: Request) -> str:
    path = request.url.path
    return f"{request.method} {path.removeprefix('/api/v1')}"


def record_refusal(request: Request, params: Any, status: int, detail: Any) -> int | None:
    db: Database | None = getattr(request.app.state, "db", None)
    if db is None:
        return None
    user = getattr(request.state, "user", None)
    name = getattr(user, "name", None) or getattr(request.state, "audit_user", None)
    role = getattr(user, "role", None)
    text = detail if isinstance(detail, str) else json.dumps(detail, default=str)
    return append(
        db,
        user=name,
        role=role,
        action=action_of(request),
        params=params,
        status=status,
        result=f"refused: {text}",
    )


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
