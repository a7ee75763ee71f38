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
    h = {"X-CSRF-Token": r.json()["csrf_token"]}
    assert c.post("/api/v1/auth/logout", headers=h).status_code == 204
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
    assert r.status_code == 403 and code_of(r) == "wrong_password"  # not "log in again"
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


def test_the_lease_holders_password_change_ends_its_lease_too(api: Api) -> None:
    """Also how a user shuts out a login that is not theirs (a stolen one holding the
    lease): its heartbeats are refused and the lease lapses."""
    assert api.post("cli", "/control/acquire", json={}).status_code == 200
    body = {"old_password": password("cli"), "new_password": "a-new-long-password"}
    assert api.post("cli", "/auth/password", json=body).status_code == 204
    r = api.post("cli", "/control/heartbeat")
    assert r.status_code == 401 and code_of(r) == "login_ended"
    api.wait(lambda s: s["lease"] is None, timeout_s=5.0)


def test_a_cookie_logout_ends_the_login_only_with_its_csrf_token(api: Api) -> None:
    """Another page of the site (the scene's origin is the same site) can send the
    cookie with a bodiless POST: without the CSRF token the cookies are cleared and
    the login and its lease are left alone."""
    c = api.c
    r = c.post("/api/v1/auth/login", json={"username": "cli", "password": password("cli")})
    csrf = r.json()["csrf_token"]
    cookie = c.cookies.get("mns_session")
    domain = next(k.domain for k in c.cookies.jar if k.name == "mns_session")
    h = {"X-CSRF-Token": csrf}
    assert c.post("/api/v1/control/acquire", json={}, headers=h).status_code == 200
    r = c.post("/api/v1/auth/logout")  # no CSRF token
    assert r.status_code == 204 and c.cookies.get("mns_session") is None
    c.cookies.set("mns_session", cookie, domain=domain)
    assert c.post("/api/v1/control/heartbeat", headers=h).status_code == 200
    assert api.state()["lease"]["holder"] == "cli"
    assert c.post("/api/v1/auth/logout", headers=h).status_code == 204
    assert api.state()["lease"] is None
    c.cookies.set("mns_session", cookie, domain=domain)
    assert code_of(c.get("/api/v1/auth/me")) == "login_ended"
    c.cookies.clear()


def test_an_ended_login_stays_ended_for_all_its_tokens(api: Api, monkeypatch) -> None:
    """Review: the row was kept only until the expiry of the token that logged out, so
    a newer token of the same login (a refresh) came back once the row was purged."""
    older = login(api, "obs")
    r = api.c.post("/api/v1/auth/refresh", headers=older)
    newer = {"Authorization": f"Bearer {r.json()['access_token']}"}
    assert api.c.post("/api/v1/auth/logout", headers=older).status_code == 204
    db: Database = api.app.state.db
    until = db.query("SELECT until_unix FROM ended_logins")[0]["until_unix"]
    settings = api.app.state.settings
    assert until >= time.time() + settings.session_expire_s + settings.stop_grace_s - 5
    # a purge at the newer token's last useful moment keeps the row
    later = float(jwt.decode(newer["Authorization"][7:], KEY, algorithms=["HS256"])["exp"])
    monkeypatch.setattr(auth.time, "time", lambda: later + settings.stop_grace_s)
    auth.end_login(db, "someone", "another-login", later + 10_000)
    monkeypatch.undo()
    r = api.c.get("/api/v1/state", headers=newer)
    assert r.status_code == 401 and code_of(r) == "login_ended"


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
    from app import deps

    monkeypatch.setattr(deps, "LOGIN_RECHECK_S", 0.2)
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

    p = mns("passwd", "nurse", stdin="a-long-password\n")  # no data dir: a bad setting
    assert p.returncode == 2 and "does not exist" in p.stderr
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
    assert p.returncode == 2 and "no user 'nobody'" in p.stderr  # a wrong argument
    p = mns("passwd", "nurse", stdin="short\n")
    assert p.returncode == 2 and "at least 8" in p.stderr


def test_the_login_check_of_an_open_socket_never_holds_up_its_states(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Review: the check ran in the sender, so with reads hung (a slow disk) every
    stream went silent 0.5 s each period, past the pages' 250 ms stale limit."""
    from app import deps

    monkeypatch.setattr(deps, "LOGIN_RECHECK_S", 0.2)
    with api.c.websocket_connect(
        "/api/v1/telemetry", headers={"Origin": ORIGIN, **api.headers("obs")}
    ) as ws:
        ws.receive_json()
        api.app.state.db.hold_reads(3.2)
        arrivals = []
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            ws.receive_json()
            arrivals.append(time.monotonic())
    gaps = [b - a for a, b in zip(arrivals, arrivals[1:], strict=False)]
    assert len(arrivals) > 30 and max(gaps) < 0.2, max(gaps)
