"""Logins that end before their tokens expire: a logout, a password change (one's own, an
admin's reset, ``mns user passwd``), a name given to a new user; and a refresh that does
not carry a login past ``login_max_s`` (app/auth.py)."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import time

import jwt
import pytest
from conftest import KEY, ORIGIN, REPO, Api, make_settings, password, running_app
from starlette.websockets import WebSocketDisconnect

from app import auth
from app.db import Database


def login(api: Api, name: str) -> dict[str, str]:
    """A second, separate login of ``name`` (a bearer token of its own)."""
    r = api.c.post("/api/v1/auth/token", data={"username": name, "password": password(name)})
    assert r.status_code == 200, r.text
    return {"Authorization": f"Bearer {r.json()['access_token']}"}


def code_of(r) -> str:
    return r.json()["detail"]["code"]


def test_a_logout_ends_that_login_and_no_other(api: Api) -> None:
    mine, other = login(api, "cli"), login(api, "cli")
    r = api.c.post("/api/v1/auth/logout", headers=mine)
    assert r.status_code == 204
    r = api.c.get("/api/v1/state", headers=mine)
    assert r.status_code == 401 and code_of(r) == "login_ended", r.text
    assert code_of(api.c.post("/api/v1/auth/refresh", headers=mine)) == "login_ended"
    assert api.c.post("/api/v1/control/acquire", json={}, headers=mine).status_code == 401
    # a STOP from it is still accepted (as from a token expired minutes ago)
    assert api.c.post("/api/v1/stop", headers=mine).status_code == 200
    assert api.c.get("/api/v1/state", headers=other).status_code == 200
    rows = api.audit(action="/auth/logout", who="cli")
    assert rows and rows[0]["status"] == 204 and "login ended" in rows[0]["result"]


def test_a_copied_session_cookie_is_refused_after_its_logout(api: Api) -> None:
    c = api.c
    r = c.post("/api/v1/auth/login", json={"username": "svc", "password": password("svc")})
    assert r.status_code == 200, r.text
    stolen = c.cookies.get("mns_session")
    domain = next(k.domain for k in c.cookies.jar if k.name == "mns_session")
    assert stolen and c.get("/api/v1/auth/me").status_code == 200
    assert c.post("/api/v1/auth/logout").status_code == 204
    assert c.cookies.get("mns_session") is None
    c.cookies.set("mns_session", stolen, domain=domain)
    r = c.get("/api/v1/auth/me")
    assert r.status_code == 401 and code_of(r) == "login_ended"
    # logging in again in this browser starts a new login, it does not revive the old one
    r = c.post("/api/v1/auth/login", json={"username": "svc", "password": password("svc")})
    assert r.status_code == 200
    assert c.get("/api/v1/auth/me").status_code == 200
    fresh = jwt.decode(c.cookies.get("mns_session"), KEY, algorithms=["HS256"])
    assert fresh["sid"] != jwt.decode(stolen, KEY, algorithms=["HS256"])["sid"]
    c.cookies.clear()


def test_a_logout_releases_the_lease_its_login_holds(api: Api) -> None:
    mine = login(api, "cli")
    r = api.c.post("/api/v1/control/acquire", json={}, headers=mine)
    assert r.status_code == 200, r.text
    assert api.state()["lease"]["holder"] == "cli"
    assert api.c.post("/api/v1/auth/logout", headers=mine).status_code == 204
    assert api.state()["lease"] is None


def test_a_logout_does_not_release_another_logins_lease(api: Api) -> None:
    assert api.post("cli", "/control/acquire", json={}).status_code == 200
    other = login(api, "cli")
    assert api.c.post("/api/v1/auth/logout", headers=other).status_code == 204
    assert api.state()["lease"]["holder"] == "cli"
    assert api.post("cli", "/control/heartbeat").status_code == 200


def test_a_logout_without_a_login_clears_the_cookies_and_ends_nothing(api: Api) -> None:
    r = api.c.post("/api/v1/auth/logout")
    assert r.status_code == 204
    assert any(h.startswith("mns_session=") for h in r.headers.get_list("set-cookie"))


def test_a_password_change_ends_every_login_of_the_user(api: Api) -> None:
    a, b = login(api, "svc"), login(api, "svc")
    body = {"old_password": password("svc"), "new_password": "a-new-long-password"}
    # the old password is checked, as at a login
    r = api.c.post("/api/v1/auth/password", json={**body, "old_password": "wrong-one!"}, headers=a)
    assert r.status_code == 401
    r = api.c.post("/api/v1/auth/password", json={**body, "new_password": "short"}, headers=a)
    assert r.status_code == 422
    assert api.c.get("/api/v1/state", headers=a).status_code == 200
    r = api.c.post("/api/v1/auth/password", json=body, headers=a)
    assert r.status_code == 204, r.text
    for h in (a, b, api.headers("svc")):
        r = api.c.get("/api/v1/state", headers=h)
        assert r.status_code == 401 and code_of(r) == "login_ended", r.text
    assert api.c.post("/api/v1/stop", headers=b).status_code == 200  # STOP still stops
    old = {"username": "svc", "password": password("svc")}
    assert api.c.post("/api/v1/auth/token", data=old).status_code == 401
    new = {"username": "svc", "password": "a-new-long-password"}
    assert api.c.post("/api/v1/auth/token", data=new).status_code == 200
    trail = json.dumps(api.audit())
    assert "a-new-long-password" not in trail and password("svc") not in trail
    assert "wrong-one!" not in trail and '"short"' not in trail


def test_the_lease_holder_releases_before_changing_the_password(api: Api) -> None:
    assert api.post("cli", "/control/acquire", json={}).status_code == 200
    body = {"old_password": password("cli"), "new_password": "a-new-long-password"}
    r = api.post("cli", "/auth/password", json=body)
    assert r.status_code == 409 and code_of(r) == "lease_held"
    assert api.post("cli", "/control/heartbeat").status_code == 200


def test_an_admin_reset_ends_the_logins_and_the_lease_lapses(api: Api) -> None:
    assert api.post("cli", "/control/acquire", json={}).status_code == 200
    assert (
        api.c.put(
            "/api/v1/users/cli/password",
            json={"password": "reset-long-password"},
            headers=api.headers("svc"),
        ).status_code
        == 403
    )
    r = api.c.put(
        "/api/v1/users/nobody/password",
        json={"password": "reset-long-password"},
        headers=api.headers("adm"),
    )
    assert r.status_code == 404
    r = api.c.put(
        "/api/v1/users/cli/password",
        json={"password": "reset-long-password"},
        headers=api.headers("adm"),
    )
    assert r.status_code == 204, r.text
    r = api.post("cli", "/control/heartbeat")
    assert r.status_code == 401 and code_of(r) == "login_ended"
    api.wait(lambda s: s["lease"] is None, timeout_s=5.0)  # no heartbeat: the lease lapses
    assert "reset-long-password" not in str(api.audit())


def test_a_name_given_to_a_new_user_does_not_let_the_old_tokens_in(api: Api) -> None:
    old = api.headers("cli2")
    assert api.c.delete("/api/v1/users/cli2", headers=api.headers("adm")).status_code == 204
    r = api.c.post(
        "/api/v1/users",
        json={"name": "cli2", "role": "clinician", "password": "someone-else-entirely"},
        headers=api.headers("adm"),
    )
    assert r.status_code == 201
    r = api.c.get("/api/v1/state", headers=old)
    assert r.status_code == 401 and code_of(r) == "login_ended"


def test_a_refresh_does_not_carry_a_login_past_its_maximum_age(tmp_path) -> None:
    with running_app(make_settings(tmp_path / "d", login_max_s=3600.0)) as api:
        db: Database = api.app.state.db
        gen = auth.login_state(db, "obs", "x").gen
        user = auth.User("obs", "observer")
        young, _ = auth.make_token(
            KEY, user, "access", 900, gen=gen, auth_time=int(time.time()) - 3000
        )
        r = api.c.post("/api/v1/auth/refresh", headers={"Authorization": f"Bearer {young}"})
        assert r.status_code == 200, r.text
        out = r.json()
        assert 590 <= out["expires_in"] <= 600  # the login's remaining 600 s, not 900
        claims = jwt.decode(out["access_token"], KEY, algorithms=["HS256"])
        assert claims["auth_time"] == jwt.decode(young, KEY, algorithms=["HS256"])["auth_time"]
        old, _ = auth.make_token(
            KEY, user, "access", 900, gen=gen, auth_time=int(time.time()) - 3700
        )
        r = api.c.post("/api/v1/auth/refresh", headers={"Authorization": f"Bearer {old}"})
        assert r.status_code == 401 and code_of(r) == "token_expired"
        assert "older than 1 h" in r.json()["detail"]["message"]
        # the token itself still works until it expires
        assert api.c.get("/api/v1/state", headers={"Authorization": f"Bearer {old}"}).is_success


def test_an_open_telemetry_socket_closes_when_its_login_ends(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    from app.routes import state

    monkeypatch.setattr(state, "LOGIN_RECHECK_S", 0.2)
    mine = login(api, "obs")
    with api.c.websocket_connect("/api/v1/telemetry", headers={"Origin": ORIGIN, **mine}) as ws:
        assert "mode" in ws.receive_json()
        assert api.c.post("/api/v1/auth/logout", headers=mine).status_code == 204
        t_end = time.monotonic() + 5.0
        with pytest.raises(WebSocketDisconnect) as closed:
            while time.monotonic() < t_end:
                ws.receive_json()
        assert closed.value.code == 1008 and closed.value.reason == "login_ended"


def test_a_database_of_the_previous_schema_is_upgraded_and_its_logins_stand(tmp_path) -> None:
    path = tmp_path / "d" / "mns.db"
    path.parent.mkdir()
    con = sqlite3.connect(path)
    con.execute(
        "CREATE TABLE users (name TEXT PRIMARY KEY, role TEXT NOT NULL, "
        "password_hash TEXT NOT NULL, created_utc TEXT NOT NULL DEFAULT 'x')"
    )
    con.execute(
        "INSERT INTO users (name, role, password_hash) VALUES (?, ?, ?)",
        ("old", "observer", auth.hash_password("an-old-long-password")),
    )
    con.commit()
    con.close()
    db = Database(path)
    try:
        found = auth.check_credentials(db, "old", "an-old-long-password")
        assert found == (auth.User("old", "observer"), "")
        state = auth.login_state(db, "old", "some-login")
        assert state is not None and state.gen == "" and not state.ended
        Database(path).close()  # a second process opening it: no error
        assert auth.set_password(db, "old", "a-new-long-password")
        assert auth.login_state(db, "old", "some-login").gen != ""
    finally:
        db.close()


def test_mns_user_passwd(tmp_path) -> None:
    env = {**os.environ, "MNS_DATA_DIR": str(tmp_path / "d"), "MNS_SECRET_KEY": KEY}

    def mns(*args: str, stdin: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "app.cli", "user", *args]
        return subprocess.run(cmd, input=stdin, capture_output=True, text=True, env=env, cwd=REPO)

    p = mns("passwd", "nurse", stdin="a-long-password\n")
    assert p.returncode == 1 and "no users" in p.stderr
    assert mns("add", "nurse", "--role", "clinician", stdin="a-long-password\n").returncode == 0
    db = Database(tmp_path / "d" / "mns.db")
    gen = auth.login_state(db, "nurse", "x").gen
    db.close()
    p = mns("passwd", "nurse", "--json", stdin="another-long-password\n")
    assert p.returncode == 0, p.stderr
    assert '"logins_ended": true' in p.stdout
    db = Database(tmp_path / "d" / "mns.db")
    try:
        assert auth.login_state(db, "nurse", "x").gen != gen
        assert auth.check_credentials(db, "nurse", "another-long-password") is not None
        assert auth.check_credentials(db, "nurse", "a-long-password") is None
    finally:
        db.close()
    p = mns("passwd", "nobody", stdin="another-long-password\n")
    assert p.returncode == 1 and "no user 'nobody'" in p.stderr
    p = mns("passwd", "nurse", stdin="short\n")
    assert p.returncode == 2 and "at least 8" in p.stderr
