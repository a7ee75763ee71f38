"""Logins through the REST API: bearer tokens, refresh, expiry, browser sessions + CSRF."""

from __future__ import annotations

import base64
import json
import os
import stat
import subprocess
import sys
import time

import jwt
import pytest
from conftest import KEY, REPO, USERS, Api, make_settings, password

from app.auth import User, login_state, make_token

#: the product's stored hashes: argon2id at pwdlib's recommended cost
PRODUCT_HASH = "$argon2id$v=19$m=65536,t=3,p=4$"


def test_token_answer_has_the_contract_keys(shared_api: Api) -> None:
    r = shared_api.c.post(
        "/api/v1/auth/token", data={"username": "cli", "password": password("cli")}
    )
    assert r.status_code == 200
    body = r.json()
    assert set(body) == {"access_token", "token_type", "expires_in"}
    assert body["token_type"] == "bearer"
    assert body["expires_in"] == 900  # default MNS_TOKEN_EXPIRE_S
    claims = jwt.decode(body["access_token"], KEY, algorithms=["HS256"])
    assert claims["sub"] == "cli" and claims["exp"] - claims["iat"] == 900


def test_wrong_password_is_401_and_audited_without_the_password(shared_api: Api) -> None:
    shared_api.headers("adm")
    r = shared_api.c.post("/api/v1/auth/token", data={"username": "cli", "password": "nope-nope"})
    assert r.status_code == 401
    assert r.json()["detail"]["code"] == "not_authenticated"
    row = shared_api.audit(action="/auth/token", who="cli")[0]
    assert row["status"] == 401 and row["params"] == {"username": "cli"}
    assert "nope-nope" not in str(shared_api.audit())


def test_a_refused_credential_body_is_audited_with_no_secret_even_misspelt(
    shared_api: Api,
) -> None:
    """A body refused before its route runs (a misspelt key is 422) is audited as sent,
    but not on the credential paths: there only the name and role keep their values."""
    h = shared_api.headers("cli")
    bodies = [
        ("/api/v1/auth/password", {"old_pasword": "leak-one-1", "new_password": "leak-two-22"}),
        ("/api/v1/auth/password", {"old_password": ["leak-three-3"], "new_password": 5}),
        ("/api/v1/users", {"name": "x", "role": "observer", "passwd": "leak-four-44"}),
        ("/api/v1/users/cli/password", {"pwd": "leak-five-55"}),
    ]
    for path, body in bodies:
        method = "PUT" if path.endswith("cli/password") else "POST"
        r = shared_api.c.request(method, path, json=body, headers=h)
        assert r.status_code in (403, 422), (path, r.text)
    trail = str(shared_api.audit())
    assert "leak-" not in trail
    row = shared_api.audit(action="POST /users", who="cli")[0]
    assert row["params"]["name"] == "x" and row["params"]["passwd"] == "***", row


def test_every_endpoint_but_health_and_token_needs_a_login(shared_api: Api) -> None:
    assert shared_api.c.get("/api/v1/health").status_code == 200
    for method, path in [
        ("GET", "/state"),
        ("POST", "/control/acquire"),
        ("POST", "/field/plan"),
        ("POST", "/stop"),
        ("POST", "/reset"),
        ("POST", "/ik"),
        ("GET", "/audit"),
        ("GET", "/recordings"),
        ("GET", "/users"),
        ("GET", "/jobs/abc"),
    ]:
        r = shared_api.c.request(method, "/api/v1" + path, json={})
        assert r.status_code == 401, (path, r.text)
        assert r.json()["detail"]["code"] == "not_authenticated"
        assert r.headers["www-authenticate"] == "Bearer"


def test_refresh_renews_and_expired_tokens_are_refused(shared_api: Api) -> None:
    h = shared_api.headers("obs")
    r = shared_api.c.post("/api/v1/auth/refresh", headers=h)
    assert r.status_code == 200 and r.json()["access_token"] != h["Authorization"][7:]
    row = shared_api.audit(action="/auth/refresh", who="obs")[0]  # a credential issued
    assert row["status"] == 200 and row["result"] == "token refreshed"
    assert r.headers["X-Audit-Id"] == str(row["id"])
    old, _ = make_token(KEY, User("obs", "observer"), "access", -60)
    r = shared_api.c.get("/api/v1/state", headers={"Authorization": f"Bearer {old}"})
    assert r.status_code == 401 and r.json()["detail"]["code"] == "token_expired"
    r = shared_api.c.post("/api/v1/auth/refresh", headers={"Authorization": f"Bearer {old}"})
    assert r.status_code == 401
    forged = jwt.encode({"sub": "adm", "typ": "access", "exp": time.time() + 60}, "y" * 40, "HS256")
    r = shared_api.c.get("/api/v1/users", headers={"Authorization": f"Bearer {forged}"})
    assert r.status_code == 401


def test_stop_accepts_a_token_expired_less_than_ten_minutes_ago(shared_api: Api) -> None:
    nine_min, _ = make_token(KEY, User("obs", "observer"), "access", -540)
    eleven_min, _ = make_token(KEY, User("obs", "observer"), "access", -660)
    r = shared_api.c.post("/api/v1/stop", headers={"Authorization": f"Bearer {nine_min}"})
    assert r.status_code == 200, r.text
    r = shared_api.c.post("/api/v1/stop", headers={"Authorization": f"Bearer {eleven_min}"})
    assert r.status_code == 401
    # the grace is for STOP only
    r = shared_api.c.post("/api/v1/reset", headers={"Authorization": f"Bearer {nine_min}"})
    assert r.status_code == 401


def test_me_says_when_the_credential_of_the_request_expires(shared_api: Api) -> None:
    """GET /auth/me answers the seconds left of the credential it was sent with, so a
    page can say its login's end before it comes (static/js/api.js loginClock)."""
    c = shared_api.c
    gen = login_state(shared_api.app.state.db, "cli", "x").gen
    for lifetime in (900, 120, 3):
        tok, _ = make_token(KEY, User("cli", "clinician"), "access", lifetime, gen=gen)
        r = c.get("/api/v1/auth/me", headers={"Authorization": f"Bearer {tok}"})
        assert r.status_code == 200, r.text
        assert lifetime - 2 <= r.json()["expires_in"] <= lifetime, (lifetime, r.json())
    tok, _ = make_token(KEY, User("cli", "clinician"), "access", -1, gen=gen)
    assert c.get("/api/v1/auth/me", headers={"Authorization": f"Bearer {tok}"}).status_code == 401


def test_me_names_the_login_so_a_page_tells_its_own_from_a_newer_one(api: Api) -> None:
    """GET /auth/me and POST /auth/login answer ``login``, an opaque name of the login:
    the same while the login goes on (a second password login in the same browser, a
    renewal), another after a logout and a new login; never the sid itself.  The console
    keeps its own and takes a newer login's longer end for no renewal of its own."""
    c = api.c
    creds = {"username": "cli", "password": password("cli")}
    first = c.post("/api/v1/auth/login", json=creds).json()
    me = c.get("/api/v1/auth/me").json()
    assert len(me["login"]) == 16 and me["login"] == first["login"], (me, first)
    again = c.post("/api/v1/auth/login", json={**creds, "continue_login": True}).json()
    assert again["continued"] and again["login"] == first["login"]
    payload = c.cookies.get("mns_session").split(".")[1]  # the token's claims, its sid
    sid = json.loads(base64.urlsafe_b64decode(payload + "=" * (-len(payload) % 4)))["sid"]
    assert sid not in first["login"] and first["login"] not in sid  # not the sid
    csrf = again["csrf_token"]
    assert c.post("/api/v1/auth/logout", headers={"X-CSRF-Token": csrf}).status_code == 204
    new = c.post("/api/v1/auth/login", json=creds).json()
    assert not new["continued"] and new["login"] != first["login"]
    assert c.get("/api/v1/auth/me").json()["login"] == new["login"]
    # a script's token is a login of its own
    tok = api.headers("cli")["Authorization"]
    bearer = c.get("/api/v1/auth/me", headers={"Authorization": tok}).json()["login"]
    assert bearer and bearer not in (first["login"], new["login"])


def test_browser_session_cookie_with_csrf(api: Api) -> None:
    c = api.c
    r = c.post("/api/v1/auth/login", json={"username": "cli", "password": password("cli")})
    assert r.status_code == 200, r.text
    csrf = r.json()["csrf_token"]
    cookie = r.headers.get_list("set-cookie")
    session = next(h for h in cookie if h.startswith("mns_session="))
    assert "HttpOnly" in session and "SameSite=strict" in session.replace("Strict", "strict")
    me = c.get("/api/v1/auth/me").json()
    assert {k: me[k] for k in ("user", "role")} == {"user": "cli", "role": "clinician"}
    assert 8 * 3600 - 5 <= me["expires_in"] <= 8 * 3600  # MNS_SESSION_EXPIRE_S
    # a state-changing request with the cookie but without the header: refused
    r = c.post("/api/v1/control/acquire", json={})
    assert r.status_code == 403 and r.json()["detail"]["code"] == "csrf"
    r = c.post("/api/v1/control/acquire", json={}, headers={"X-CSRF-Token": "wrong"})
    assert r.status_code == 403
    r = c.post("/api/v1/control/acquire", json={}, headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200, r.text
    # STOP is never refused for CSRF (SameSite=Strict keeps other sites out anyway)
    assert c.post("/api/v1/stop").status_code == 200
    c.post("/api/v1/auth/logout")
    c.cookies.clear()
    assert c.get("/api/v1/state").status_code == 401


def test_user_add_reads_the_password_from_stdin(tmp_path) -> None:
    env = {**os.environ, "MNS_DATA_DIR": str(tmp_path / "d")}
    cmd = [sys.executable, "-m", "app.cli", "user", "add", "nurse", "--role", "clinician", "--json"]
    p = subprocess.run(
        cmd, input="a-long-password\n", capture_output=True, text=True, env=env, cwd=REPO
    )
    assert p.returncode == 0, p.stderr
    assert '"role": "clinician"' in p.stdout
    s = make_settings(tmp_path / "d", secret_key=None)
    from app.auth import authenticate
    from app.db import Database

    (row,) = Database(s.db_path).query("SELECT password_hash FROM users WHERE name = 'nurse'")
    assert row["password_hash"].startswith(PRODUCT_HASH)  # the CLI's own process
    assert authenticate(Database(s.db_path), "nurse", "a-long-password") == User(
        "nurse", "clinician"
    )
    p = subprocess.run(cmd, input="short\n", capture_output=True, text=True, env=env, cwd=REPO)
    assert p.returncode == 2 and "at least 8" in p.stderr
    bad = [sys.executable, "-m", "app.cli", "user", "add", "x", "--role", "boss"]
    p = subprocess.run(
        bad, input="a-long-password\n", capture_output=True, text=True, env=env, cwd=REPO
    )
    assert p.returncode == 2 and "--role" in p.stderr


def test_passwords_are_stored_as_argon2id_at_the_recommended_cost(
    tmp_path, real_password_hashes
) -> None:
    """The product's hasher (the tests' in-process servers use a cheaper one: see
    tests/app/conftest.py): argon2id, 64 MiB, three passes, four lanes; a stored hash of
    another cost is replaced at the next login."""
    from argon2 import PasswordHasher

    from app import auth
    from app.db import Database

    db = Database(tmp_path / "u.db")
    auth.add_user(db, "nurse", "clinician", "a-long-password")
    (row,) = db.query("SELECT password_hash FROM users WHERE name = 'nurse'")
    assert row["password_hash"].startswith(PRODUCT_HASH)
    assert auth._DUMMY_HASH.startswith(PRODUCT_HASH)  # unknown names cost as much
    weak = "$argon2id$v=19$m=1024,t=1,p=1$"
    db.execute(
        "UPDATE users SET password_hash = ? WHERE name = 'nurse'",
        (PasswordHasher(time_cost=1, memory_cost=1024, parallelism=1).hash("a-long-password"),),
    )
    (row,) = db.query("SELECT password_hash FROM users WHERE name = 'nurse'")
    assert row["password_hash"].startswith(weak)
    assert auth.authenticate(db, "nurse", "a-long-password") == User("nurse", "clinician")
    (row,) = db.query("SELECT password_hash FROM users WHERE name = 'nurse'")
    assert row["password_hash"].startswith(PRODUCT_HASH)
    assert auth.authenticate(db, "nurse", "not-the-password") is None


def test_the_signing_key_is_generated_once_with_mode_0600(tmp_path) -> None:
    s = make_settings(tmp_path / "d", secret_key=None)
    k1 = s.signing_key()
    assert len(k1) == 64 and s.signing_key() == k1
    mode = stat.S_IMODE((tmp_path / "d" / "secret_key").stat().st_mode)
    assert mode == 0o600


def test_roles_of_the_seeded_users(shared_api: Api) -> None:
    r = shared_api.get("adm", "/users")
    assert {u["name"]: u["role"] for u in r.json()} == USERS


def test_a_burst_of_logins_gets_the_same_five_tries_as_a_sequence(monkeypatch) -> None:
    """Storage review: the failure count was read before the (slow) password check and
    written after it, so concurrent attempts all saw 0 and every one was checked."""
    import asyncio
    import time

    from app.errors import ApiError
    from app.routes import auth as routes

    checked = []

    def slow_wrong(db, name, password):  # type: ignore[no-untyped-def]
        checked.append(name)
        time.sleep(0.05)  # argon2's time
        return None

    monkeypatch.setattr(routes, "_failures", {})
    monkeypatch.setattr(routes.auth, "check_credentials", slow_wrong)

    async def burst() -> list[int]:
        tries = [routes._check_password(None, "victim", f"guess-{i}") for i in range(20)]
        out = await asyncio.gather(*tries, return_exceptions=True)
        return [e.status for e in out if isinstance(e, ApiError)]

    statuses = asyncio.run(burst())
    assert sorted(statuses) == [401] * routes.MAX_FAILURES + [429] * (20 - routes.MAX_FAILURES)
    assert len(checked) == routes.MAX_FAILURES


def test_anonymous_refusals_are_audited_at_a_bounded_rate(shared_api: Api, monkeypatch) -> None:
    """Anyone who can reach the port gets 401/404 answers; their rows are bounded (a
    burst, then a few a second), the rest counted in the next row, and a long path is
    cut: a loop of such requests cannot fill the disk with rows."""
    from app import errors

    monkeypatch.setattr(errors, "ANON_BURST", 5.0)
    monkeypatch.setattr(errors, "ANON_ROWS_PER_S", 0.001)
    monkeypatch.setattr(errors, "_anon", {"tokens": 5.0, "at": 0.0})
    before = len(shared_api.audit(action="/nope"))
    path = "/api/v1/nope" + "x" * 5000
    for _ in range(12):
        assert shared_api.c.post(path, json={}).status_code in (401, 404)
    rows = shared_api.audit(action="/nope")
    assert len(rows) - before == 5, len(rows) - before
    assert all(len(r["action"]) < 300 and "characters" in r["action"] for r in rows[:5])
    monkeypatch.setattr(errors, "_anon", {"tokens": 5.0, "at": 0.0})
    shared_api.c.post(path, json={})
    newest = shared_api.audit(action="/nope")[0]
    assert newest["params"]["refusals_not_audited_before"] >= 7, newest


def test_rows_kept_while_the_trail_failed_are_written_at_close(tmp_path) -> None:
    from app import audit
    from app.db import Database

    db = Database(tmp_path / "mns.sqlite3")
    db.fail_audit_writes = True
    with pytest.raises(audit.AuditFailed):  # said, and the row kept for later
        audit.append(db, user="obs", role="observer", action="POST /stop", params={},
                     status=200, result="stopped", defer_on_failure=True)  # fmt: skip
    assert audit.deferred_count() >= 1
    db.fail_audit_writes = False
    assert audit.flush_deferred_quietly(db) >= 1  # what a close now does first
    assert audit.deferred_count() == 0
    rows = audit.page(db, before=None, limit=10, user=None, action="/stop")
    assert any("stopped" in r["result"] for r in rows), rows
    db.close()


def test_concurrent_logins_of_one_user_all_get_in(monkeypatch) -> None:
    """Ten logins of the same user at once (a script's clients starting together) are
    all checked and all succeed: the per-name turn serializes them, it refuses none."""
    import asyncio
    import time

    from app.auth import User
    from app.routes import auth as routes

    def slow_right(db, name, password):  # type: ignore[no-untyped-def]
        time.sleep(0.02)
        return User(name, "clinician"), "gen"

    monkeypatch.setattr(routes, "_failures", {})
    monkeypatch.setattr(routes.auth, "check_credentials", slow_right)

    async def together() -> list:
        return await asyncio.gather(*[routes._check_password(None, "cli", "pw") for _ in range(10)])

    users = asyncio.run(together())
    assert [u.name for u, _ in users] == ["cli"] * 10
    assert routes._turns._locks == {}  # nothing kept for the name


def test_a_user_name_longer_than_any_is_refused_before_the_password_check(
    shared_api: Api, monkeypatch
) -> None:
    """Review: a 100 kB ``username`` was checked, counted, locked out (429 after five) and
    written in full into each audit row's ``user`` (which also skipped the rate bound of
    refusals with no login)."""
    from app import audit, auth
    from app.routes import auth as auth_routes

    checked: list[str] = []
    real = auth_routes._authenticate
    monkeypatch.setattr(
        auth_routes, "_authenticate", lambda db, n, p: checked.append(n) or real(db, n, p)
    )
    name = "x" * 100_000
    shared_api.headers("adm")
    for _ in range(auth_routes.MAX_FAILURES + 2):  # never the lockout's 429
        r = shared_api.c.post("/api/v1/auth/token", data={"username": name, "password": "pw-pw"})
        assert r.status_code == 422, r.text[:300]
        d = r.json()["detail"]
        assert d["code"] == "invalid" and "username" in d["message"], d
        assert f"at most {auth.MAX_NAME} characters" in d["message"], d
        assert name not in r.text
    assert checked == [] and name not in auth_routes._failures
    rows = shared_api.audit()
    assert all(len(row["user"] or "") <= audit.MAX_USER for row in rows)
    refused = [row for row in shared_api.audit(action="/auth/token") if row["status"] == 422]
    assert refused and refused[0]["params"] == {"username_chars": 100_000}
    # a name of the longest length is still checked (and refused as any wrong one)
    longest = "y" * auth.MAX_NAME
    r = shared_api.c.post("/api/v1/auth/token", data={"username": longest, "password": "pw-pw"})
    assert r.status_code == 401 and checked == [longest]


def test_an_audit_row_keeps_a_bounded_user(tmp_path) -> None:
    from app import audit
    from app.db import Database

    db = Database(tmp_path / "mns.db")
    try:
        row = audit.append(db, user="z" * 10_000, role=None, action="POST /x", params={},
                           status=401, result="refused")  # fmt: skip
        ok = audit.append(db, user="a" * audit.MAX_USER, role=None, action="POST /x",
                          params={}, status=401, result="refused")  # fmt: skip
        users = {r["id"]: r["user"] for r in db.query("SELECT id, user FROM audit")}
    finally:
        db.close()
    assert len(users[row]) == audit.MAX_USER and users[row].endswith("...")
    assert users[ok] == "a" * audit.MAX_USER  # a name within the bound as it is


def test_a_user_added_meanwhile_is_a_conflict_not_a_storage_error(
    shared_api: Api, monkeypatch
) -> None:
    """Review: two ``POST /users`` of one name at once both found it free, and the
    second insert's UNIQUE error answered 503 ``storage_unavailable``.  Here both checks
    are made to miss the user the insert then runs into, as the second request's do."""
    from app import auth

    r = shared_api.post("adm", "/users", {"name": "twin", "role": "observer",
                                          "password": "a-long-password"})  # fmt: skip
    assert r.status_code == 201, r.text
    real, missed = auth.get_user, []

    def stale(db, name):  # the two checks before the insert read the table before it
        if name == "twin" and len(missed) < 2:
            missed.append(name)
            return None
        return real(db, name)

    monkeypatch.setattr(auth, "get_user", stale)
    r = shared_api.post("adm", "/users", {"name": "twin", "role": "admin",
                                          "password": "another-long-password"})  # fmt: skip
    assert len(missed) == 2  # both checks were passed, as in the race
    assert r.status_code == 409, r.text
    assert r.json()["detail"]["code"] == "conflict" and "exists" in r.json()["detail"]["message"]
    monkeypatch.setattr(auth, "get_user", real)
    assert real(shared_api.app.state.db, "twin") == User("twin", "observer")  # unchanged
    row = shared_api.audit(action="/users")[0]
    assert row["status"] == 409 and row["result"].startswith("refused")  # not left pending
    # the sequential duplicate: the same answer
    r = shared_api.post("adm", "/users", {"name": "twin", "role": "admin",
                                          "password": "another-long-password"})  # fmt: skip
    assert r.status_code == 409 and r.json()["detail"]["code"] == "conflict"


def test_concurrent_adds_of_one_name_one_wins_the_other_conflicts(tmp_path, monkeypatch) -> None:
    """The same race at the storage level, with threads: exactly one insert wins, every
    other is :class:`app.auth.NameTaken` (a ValueError), none an sqlite3 error."""
    import threading

    from app import auth
    from app.db import Database

    db = Database(tmp_path / "mns.db")
    barrier = threading.Barrier(4)
    real = auth.get_user
    outcomes: list[str] = []

    def add(i: int) -> None:
        try:
            auth.add_user(db, "same", "observer", f"password-{i}-long")
            outcomes.append("added")
        except auth.NameTaken:
            outcomes.append("taken")
        except Exception as exc:  # noqa: BLE001 - what the test looks for
            outcomes.append(repr(exc))

    waited: set[int] = set()

    def slow_check(d, name):  # all four pass the first check before any inserts
        found = real(d, name)
        if threading.get_ident() not in waited:
            waited.add(threading.get_ident())
            barrier.wait(30)
        return found

    monkeypatch.setattr(auth, "get_user", slow_check)
    try:
        threads = [threading.Thread(target=add, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    finally:
        db.close()
    assert sorted(outcomes) == ["added", "taken", "taken", "taken"], outcomes


def test_a_lockout_is_the_names_at_one_address_not_everywhere(monkeypatch) -> None:
    """Five wrong passwords from one address lock the name out there; from another the
    right password still logs in (anyone could otherwise keep a clinician out)."""
    import asyncio

    from app.auth import User
    from app.errors import ApiError
    from app.routes import auth as routes

    def check(db, name, password):  # type: ignore[no-untyped-def]
        return (User(name, "clinician"), "gen") if password == "right" else None

    monkeypatch.setattr(routes, "_failures", {})
    monkeypatch.setattr(routes.auth, "check_credentials", check)

    async def tries() -> list:
        out = []
        for pw, addr in [("wrong", "10.0.0.9")] * (routes.MAX_FAILURES + 1) + [
            ("right", "10.0.0.9"),
            ("right", "10.0.0.8"),
        ]:
            try:
                out.append((await routes._check_password(None, "cli", pw, addr))[0].name)
            except ApiError as e:
                out.append(e.status)
        return out

    got = asyncio.run(tries())
    assert got == [401] * routes.MAX_FAILURES + [429, 429, "cli"], got


def test_failed_logins_write_no_more_audit_rows_than_anonymous_refusals(api, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A failed login names a user but is not one: its refusals' rows are bounded as any
    anonymous request's (a flood of wrong passwords held up real commands' rows)."""
    from app import errors
    from app.routes import auth as routes

    monkeypatch.setattr(routes, "_failures", {})  # its lockout is not the next test's

    n = 200
    before = len(api.audit(action="/auth/token"))  # the fixture's own logins
    t0 = time.monotonic()
    for _ in range(n):
        api.c.post("/api/v1/auth/token", data={"username": "cli", "password": "wrong"})
    elapsed = time.monotonic() - t0
    flood = len(api.audit(action="/auth/token")) - before
    # the bucket: a burst, then ANON_ROWS_PER_S refilled over the flood's own duration,
    # 5 rows of slack (a fixed allowance of 20 failed on a slow machine: 80 rows, about
    # 6 s); without the bucket all 200 would be written
    bound = errors.ANON_BURST + errors.ANON_ROWS_PER_S * elapsed + 5
    assert bound < n, f"the flood took {elapsed:.1f} s: too slow to tell a bound from none"
    assert flood <= bound, (flood, elapsed)
