"""``GET /audit``: the audit trail, newest first, paged (service, admin)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from app import audit
from app.deps import Db, ServiceOrAdmin
from app.routes.models import errors

router = APIRouter(tags=["audit"])


class AuditRow(BaseModel):
    id: int
    time_utc: str
    user: str | None = Field(description="who; 'supervisor' for the worker's own events")
    role: str | None
    action: str = Field(description='"METHOD /path" or a supervisor event')
    params: Any = Field(description="what was asked (passwords removed)")
    status: int = Field(description="HTTP status of the answer")
    result: str
    sim_time_s: float | None = Field(description="simulated time, s")


class AuditPage(BaseModel):
    items: list[AuditRow]
    next_before: int | None = Field(description="pass as before= for the next (older) page")


@router.get("/audit", response_model=AuditPage, responses=errors(401, 403))
async def get_audit(
    user: ServiceOrAdmin,
    db: Db,
    before: Annotated[
        int | None, Query(ge=1, le=2**62, description="rows older than this id")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    who: Annotated[str | None, Query(max_length=64, description="only this user")] = None,
    action: Annotated[str | None, Query(max_length=64, description="action contains")] = None,
) -> AuditPage:
    rows = await run_in_threadpool(  # a long read: not on the login checks' threads
        audit.page, db, before=before, limit=limit, user=who, action=action
    )
    nxt = rows[-1]["id"] if len(rows) == limit else None
    return AuditPage(items=[AuditRow(**r) for r in rows], next_before=nxt)
