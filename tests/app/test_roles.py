"""The role x endpoint matrix of CONTRACT.md, through the REST API.

For each endpoint and role: a role the table does not name gets 403 ``forbidden``;
a named role gets past the role check (its answer may still be 409, 422 or 423 for
reasons of state, never 401 or 403).
"""

from __future__ import annotations

import pytest
from conftest import USERS, Api

ROLES = {name: role for name, role in USERS.items() if name in ("obs", "cli", "svc", "adm")}
ANY = {"observer", "clinician", "service", "admin"}
FIELD = {"direction": [1.0, 0.0, 0.0]}
EXPERIMENT = {"kind": "step", "joint": "phi", "amplitude_deg": 3.0}

MATRIX = [
    ("GET", "/state", None, ANY),
    ("POST", "/control/acquire", {}, {"clinician", "service"}),  # admin: by takeover
    ("POST", "/control/heartbeat", None, {"clinician", "service", "admin"}),
    ("POST", "/control/release", None, {"clinician", "service", "admin"}),
    ("POST", "/field/plan", FIELD, {"clinician"}),
    ("POST", "/field/target", FIELD, {"clinician"}),
    ("POST", "/jog", {"manipulator": "left", "joint": "phi", "delta": 0.01}, {"service"}),
    ("POST", "/stop", None, ANY),
    ("POST", "/reset", None, ANY),  # any role, but only the lease holder (409 otherwise)
    ("POST", "/ik", {"direction": [1, 0, 0]}, ANY),
    ("POST", "/experiments", {**EXPERIMENT, "target": "live"}, {"service"}),
    ("POST", "/identify", {"experiment": "compliance", "target": "live"}, {"service"}),
    ("GET", "/jobs/nope", None, {"service", "admin"}),
    ("GET", "/audit", None, {"service", "admin"}),
    ("GET", "/recordings", None, {"service", "admin"}),
    ("GET", "/recordings/nope.csv", None, {"service", "admin"}),
    ("DELETE", "/recordings/nope", None, {"admin"}),
    ("GET", "/users", None, {"admin"}),
    ("POST", "/users", {"name": "x", "role": "observer", "password": "short"}, {"admin"}),
    ("GET", "/vectors", None, ANY),
]


@pytest.mark.parametrize(
    "method,path,body,allowed", MATRIX, ids=[f"{m} {p}" for m, p, *_ in MATRIX]
)
@pytest.mark.parametrize("user", list(ROLES))
def test_role_matrix(shared_api: Api, method, path, body, allowed, user) -> None:
    r = shared_api.c.request(method, "/api/v1" + path, headers=shared_api.headers(user), json=body)
    role = ROLES[user]
    if role in allowed:
        assert r.status_code not in (401, 403), r.text
        assert r.status_code < 500 or r.json()["detail"]["code"] == "unavailable", r.text
    else:
        assert r.status_code == 403, r.text
        assert r.json()["detail"]["code"] == "forbidden"
        assert role in r.json()["detail"]["message"]


def test_refusals_are_in_the_audit(shared_api: Api) -> None:
    shared_api.post("obs", "/field/target", FIELD)
    row = shared_api.audit(who="obs", action="/field/target")[0]
    assert row["status"] == 403 and row["role"] == "observer"
    assert row["params"] == FIELD and row["result"].startswith("refused")


#: the pages and their files hold no data (app/routes/pages.py); the rest needs a login
PUBLIC_PAGES = {"/", "/console", "/jog", "/docs", "/login", "/password", "/static/{path:path}"}
# /auth/login is the browser's /auth/token (it sets the session cookie)
# and /auth/logout clears a session cookie that may have ended already (no data)
NO_LOGIN = {"/api/v1/health", "/api/v1/auth/token", "/api/v1/auth/login", "/api/v1/auth/logout"}


def test_every_endpoint_but_health_and_token_needs_a_login(shared_api: Api) -> None:
    """Walks the app's own routes (the OpenAPI document included, and routes left out of
    it): a request without a login is 401, whatever the method."""
    from fastapi.routing import APIRoute, iter_route_contexts  # noqa: PLC0415

    checked = []
    for ctx in iter_route_contexts(shared_api.app.routes):  # included routers' effective paths
        if not isinstance(ctx.route, APIRoute) or ctx.path in PUBLIC_PAGES | NO_LOGIN:
            continue
        if ctx.path.startswith("/viser"):
            continue  # the scene proxy: its own cookie check (test_scene.py)
        path = ctx.path.replace(":path", "").replace("{", "").replace("}", "")
        for method in set(ctx.methods or ()) - {"HEAD", "OPTIONS"}:
            r = shared_api.c.request(method, path, json={} if method != "GET" else None)
            assert r.status_code == 401, (method, ctx.path, r.status_code, r.text[:200])
            checked.append(f"{method} {ctx.path}")
    assert "GET /openapi.json" in checked and len(checked) > 25, checked
    # the pages themselves are served without one (they send a visitor to /login)
    assert shared_api.c.get("/docs").status_code == 200
