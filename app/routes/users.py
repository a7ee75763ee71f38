"""``GET /users``, ``POST /users``, ``DELETE /users/{name}`` (admin)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from app import auth, deps
from app.deps import Admin, Audit, Db
from app.errors import ApiError
from app.routes.models import Strict, errors

router = APIRouter(prefix="/users", tags=["users"])

Role = auth.Role


class UserIn(Strict):
    name: str = Field(pattern=auth.NAME_RE.pattern, description="login name")
    role: Role
    password: str = Field(min_length=auth.MIN_PASSWORD, max_length=1024)


class PasswordIn(Strict):
    password: str = Field(min_length=auth.MIN_PASSWORD, max_length=1024)


class UserOut(BaseModel):
    name: str
    role: str
    created_utc: str | None = None


@router.get("", response_model=list[UserOut], responses=errors(401, 403))
async def list_users(user: Admin, db: Db) -> list[UserOut]:
    return [UserOut(**u) for u in await run_in_threadpool(auth.list_users, db)]


@router.post("", status_code=201, response_model=UserOut, responses=errors(401, 403, 409, 422))
async def add_user(body: UserIn, user: Admin, db: Db, au: Audit) -> UserOut:
    await au.begin({"name": body.name, "role": body.role})
    if await run_in_threadpool(auth.get_user, db, body.name) is not None:
        raise ApiError(409, "conflict", f"user {body.name!r} exists")
    try:
        await run_in_threadpool(auth.add_user, db, body.name, body.role, body.password)
    except auth.NameTaken as exc:  # added meanwhile (two admins at once)
        raise ApiError(409, "conflict", str(exc)) from exc
    except ValueError as exc:
        raise ApiError(422, "invalid", str(exc)) from exc
    await au.ok({"name": body.name, "role": body.role}, "user added", status=201)
    return UserOut(name=body.name, role=body.role)


@router.delete("/{name}", status_code=204, responses=errors(401, 403, 404, 409))
async def delete_user(
    name: Annotated[str, Path(max_length=64)], user: Admin, db: Db, au: Audit
) -> None:
    if name == user.name:
        raise ApiError(409, "conflict", "you cannot delete yourself")
    await au.begin({"name": name})
    if not await run_in_threadpool(auth.delete_user, db, name):
        raise ApiError(404, "not_found", f"no user {name!r}")
    deps.forget_user(name)
    await au.ok({"name": name}, "user deleted", status=204)


@router.put("/{name}/password", status_code=204, responses=errors(401, 403, 404, 422))
async def reset_password(
    name: Annotated[str, Path(max_length=64)],
    body: PasswordIn,
    user: Admin,
    db: Db,
    au: Audit,
) -> None:
    """Set a user's password (a reset, or an account thought compromised): every login
    the user had ends at once, a lease it holds lapses (a move comes to a controlled
    stop), and a STOP from it is still accepted until its token expires."""
    await au.begin({"name": name})
    try:
        found = await run_in_threadpool(auth.set_password, db, name, body.password)
    except ValueError as exc:
        raise ApiError(422, "invalid", str(exc)) from exc
    if not found:
        raise ApiError(404, "not_found", f"no user {name!r}")
    await au.ok({"name": name}, "password set; every login of the user ended", status=204)
