"""Users, passwords (argon2id via pwdlib) and tokens (JWT via PyJWT).

Two kinds of token, both short JWTs signed with the server key (HS256):

- ``access``: the bearer token of ``POST /auth/token`` (``expires_in`` s, default 900);
- ``session``: the browser's HttpOnly cookie, which also carries the hash of the CSRF
  token the page must echo in ``X-CSRF-Token`` (double submit, bound to the session).

The role is read from the database on every request, so a role change or a deleted
user takes effect at once; the token only says who, and which login it belongs to.

A login can end before its tokens expire (:func:`login_state`):

- ``sid``: one per password login, kept by a refresh; a logout ends it
  (:func:`end_login`);
- ``gen``: the user's login generation when the login was made; a password change
  draws a new one and so ends every earlier login of that user, and a name deleted and
  given to a new user does not let the old user's tokens in;
- ``auth_time``: when the password was given; a refresh does not carry a login past
  ``Settings.login_max_s`` (a stolen token cannot be renewed for ever).
"""

from __future__ import annotations

import hashlib
import re
import secrets
import sqlite3
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import jwt
from pwdlib import PasswordHash

from app.db import Database

Role = Literal["observer", "clinician", "service", "admin"]
ROLES: tuple[str, ...] = ("observer", "clinician", "service", "admin")
#: the longest user name (NAME_RE's); a login with a longer one is refused before any
#: password check (app/routes/auth.py)
MAX_NAME = 64
NAME_RE = re.compile(rf"^[A-Za-z0-9_.-]{{1,{MAX_NAME}}}$")
MIN_PASSWORD = 8
ALGORITHM = "HS256"

_hasher = PasswordHash.recommended()
_DUMMY_HASH = _hasher.hash(secrets.token_hex(16))


@dataclass(frozen=True)
class User:
    name: str
    role: str
    #: the login a request came with (its token's ``sid``: one per password login, kept
    #: by a refresh); the operator lease is bound to it.  Empty outside a request.
    login: str = field(default="", compare=False)


class AuthError(Exception):
    """A token that cannot be used: ``code`` is ``not_authenticated`` or ``token_expired``."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def hash_password(password: str) -> str:
    return _hasher.hash(password)


def check_name(name: str) -> str:
    if not NAME_RE.match(name):
        raise ValueError(f"user name must match {NAME_RE.pattern}; got {name!r}")
    return name


def check_password(password: str) -> str:
    if len(password) < MIN_PASSWORD:
        raise ValueError(f"password must have at least {MIN_PASSWORD} characters")
    return password


class NameTaken(ValueError):
    """The user name is taken (:func:`add_user`)."""


def add_user(db: Database, name: str, role: str, password: str) -> User:
    """Create a user; raises ValueError (bad name, role or password), :class:`NameTaken`
    (a ValueError) if the name is taken, also by a user added meanwhile by another
    request or process."""
    check_name(name)
    check_password(password)
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}; got {role!r}")
    if get_user(db, name) is not None:
        raise NameTaken(f"user {name!r} exists")
    try:
        db.execute(
            "INSERT INTO users (name, role, password_hash, login_gen) VALUES (?, ?, ?, ?)",
            (name, role, hash_password(password), new_gen()),
        )
    except sqlite3.IntegrityError as exc:
        # added between the check and the insert (the name is the table's key)
        if get_user(db, name) is not None:
            raise NameTaken(f"user {name!r} exists") from exc
        raise
    return User(name, role)


def new_gen() -> str:
    return secrets.token_hex(8)


def set_password(db: Database, name: str, password: str) -> bool:
    """A new password, which ends every login the user had (a new generation); False if
    there is no such user."""
    check_password(password)
    cur = db.execute(
        "UPDATE users SET password_hash = ?, login_gen = ? WHERE name = ?",
        (hash_password(password), new_gen(), name),
    )
    return cur.rowcount > 0


def end_login(db: Database, name: str, sid: str, until_unix: float) -> None:
    """End the login ``sid`` of ``name`` (a logout); kept until ``until_unix``, when its
    tokens are of no use any more.  Rows of the past are dropped on the way."""
    db.execute("DELETE FROM ended_logins WHERE until_unix < ?", (time.time(),))
    db.execute(
        "INSERT OR REPLACE INTO ended_logins (sid, name, until_unix) VALUES (?, ?, ?)",
        (sid, name, float(until_unix)),
    )


@dataclass(frozen=True)
class LoginState:
    user: User
    #: the user's current login generation
    gen: str
    #: the login was ended (a logout)
    ended: bool


def login_state(db: Database, name: str, sid: str) -> LoginState | None:
    """The user and whether the login ``sid`` still stands, in one read (the login check
    of every request); None if there is no such user."""
    rows = db.query(
        "SELECT name, role, login_gen, "
        "EXISTS (SELECT 1 FROM ended_logins WHERE sid = ? AND name = ?) AS ended "
        "FROM users WHERE name = ?",
        (sid, name, name),
    )
    if not rows:
        return None
    r = rows[0]
    return LoginState(User(r["name"], r["role"]), str(r["login_gen"]), bool(r["ended"]))


def get_user(db: Database, name: str) -> User | None:
    rows = db.query("SELECT name, role FROM users WHERE name = ?", (name,))
    return User(rows[0]["name"], rows[0]["role"]) if rows else None


def list_users(db: Database) -> list[dict[str, Any]]:
    return db.query("SELECT name, role, created_utc FROM users ORDER BY name")


def delete_user(db: Database, name: str) -> bool:
    return db.execute("DELETE FROM users WHERE name = ?", (name,)).rowcount > 0


def count_users(db: Database) -> int:
    return int(db.query("SELECT COUNT(*) AS n FROM users")[0]["n"])


def authenticate(db: Database, name: str, password: str) -> User | None:
    """The user if the password matches; constant work whether or not the name exists."""
    found = check_credentials(db, name, password)
    return found[0] if found else None


def check_credentials(db: Database, name: str, password: str) -> tuple[User, str] | None:
    """(user, login generation) if the password matches; constant work whether or not
    the name exists."""
    rows = db.query(
        "SELECT name, role, password_hash, login_gen FROM users WHERE name = ?", (name,)
    )
    if not rows:
        _hasher.verify(password, _DUMMY_HASH)
        return None
    ok, new_hash = _hasher.verify_and_update(password, rows[0]["password_hash"])
    if not ok:
        return None
    if new_hash:  # the same password, rehashed: the generation stays
        db.execute("UPDATE users SET password_hash = ? WHERE name = ?", (new_hash, name))
    return User(rows[0]["name"], rows[0]["role"]), str(rows[0]["login_gen"])


def csrf_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def login_id(sid: str) -> str:
    """The login ``sid`` as the pages may know it (GET /auth/me ``login``): the same for
    every token of one login (a refresh, a renewal) and for no other; not the sid itself,
    which logout and the lease take from the signed token only."""
    return hashlib.sha256(b"mns-login:" + sid.encode()).hexdigest()[:16]


def make_token(
    key: str,
    user: User,
    kind: Literal["access", "session"],
    lifetime_s: float,
    csrf: str = "",
    sid: str | None = None,
    *,
    gen: str = "",
    auth_time: int | None = None,
) -> tuple[str, int]:
    """A signed token; ``sid`` names the login it belongs to (a new one unless given: a
    refresh keeps its login's), ``gen`` the user's login generation, ``auth_time`` when
    its password was given (now unless given: a refresh keeps its login's)."""
    now = int(time.time())
    exp = now + int(lifetime_s)
    claims: dict[str, Any] = {
        "sub": user.name,
        "typ": kind,
        "iat": now,
        "exp": exp,
        "jti": secrets.token_hex(8),
        "sid": sid or secrets.token_hex(8),
        "gen": gen,
        "auth_time": now if auth_time is None else int(auth_time),
    }
    if csrf:
        claims["csrf"] = csrf_hash(csrf)
    return jwt.encode(claims, key, algorithm=ALGORITHM), exp - now


def decode_token(key: str, token: str, kind: str, leeway_s: float = 0.0) -> dict[str, Any]:
    """Verify signature, type and expiry (``leeway_s`` past expiry still accepted)."""
    try:
        claims = jwt.decode(
            token,
            key,
            algorithms=[ALGORITHM],
            leeway=leeway_s,
            options={"require": ["sub", "exp", "typ"]},
        )
    except jwt.ExpiredSignatureError as exc:
        raise AuthError("token_expired", "the login has expired; log in again") from exc
    except jwt.InvalidTokenError as exc:
        raise AuthError("not_authenticated", f"invalid token: {exc}") from exc
    if claims.get("typ") != kind:
        raise AuthError("not_authenticated", f"a {kind} token is needed here")
    return claims
