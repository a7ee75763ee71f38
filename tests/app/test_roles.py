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
