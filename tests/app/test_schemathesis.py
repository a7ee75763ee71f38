"""Property-based fuzzing of the REST API from its own ``/openapi.json`` (schemathesis),
against a real server process, once per role: no answer may be a server error.

``MNS_FUZZ_EXAMPLES`` sets the examples per operation and role (default 8, so the suite
stays fast; ``make fuzz`` runs 1000).  ``POST /ik`` runs on its own with
``MNS_FUZZ_IK_EXAMPLES`` (default 3; ``make fuzz`` 50): each valid call runs the IK
solver in a child process (seconds).  Every answer is checked twice: no server error,
and no schema-violating request accepted (schemathesis' negative cases and its
``negative_data_rejection`` check).

The operations that end a login do not end the logins the other operations are fuzzed
with (which would leave them only the 401 path): ``/auth/logout`` is sent with a login
of its own each time, ``/auth/password`` as users of their own (its wrong old passwords
lock out only them), and a password reset is never aimed at a seeded user.
"""

from __future__ import annotations

import os

import httpx
import pytest
import schemathesis
from conftest import FAKE, USERS, Server, make_settings, password, seed_users
from hypothesis import HealthCheck, Phase, settings
from schemathesis.specs.openapi.checks import negative_data_rejection

from app import auth
from app.db import Database
from app.main import create_app
from app.settings import Settings

EXAMPLES = int(os.environ.get("MNS_FUZZ_EXAMPLES", "8"))
ROLES = ["obs", "cli", "svc", "adm"]


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz") / "data"
    seed_users(make_settings(d))
    # the logins fuzzed with outlive the run (`make fuzz` takes longer than the 15 min
    # of a token: its later operations saw only 401, caught by the last test)
    srv = Server(d, extra_env={"MNS_TOKEN_EXPIRE_S": "14400"}).start()
    yield srv
    srv.stop()


def login_of(server: Server, user: str) -> dict[str, str]:
    r = httpx.post(
        server.url + "/api/v1/auth/token", data={"username": user, "password": password(user)}
    )
    r.raise_for_status()
    return {"Authorization": f"Bearer {r.json()['access_token']}"}


#: users of their own for ``/auth/password`` (name: role's seeded user)
OWN = {f"pw-{u}": u for u in ("obs", "cli", "svc", "adm")}


@pytest.fixture(scope="module")
def tokens(fuzz_server) -> dict[str, dict[str, str]]:
    db = Database(fuzz_server.data_dir / "mns.db")
    try:
        for own, u in OWN.items():
            auth.add_user(db, own, USERS[u], password(own))
    finally:
        db.close()
    return {u: login_of(fuzz_server, u) for u in [*USERS, *OWN]}


# the same document the server serves at /openapi.json (built without starting it:
# schemathesis' lazy fixture loader does not work with this pytest)
OPENAPI = create_app(Settings(secret_key="unused", twin=FAKE)).openapi()
schema = schemathesis.openapi.from_dict(OPENAPI).exclude(path="/api/v1/ik")
#: POST /ik on its own, with fewer examples (each valid call solves in a child process)
IK_EXAMPLES = int(os.environ.get("MNS_FUZZ_IK_EXAMPLES", "3"))
ik_schema = schemathesis.openapi.from_dict(OPENAPI).include(path="/api/v1/ik")


def test_the_served_document_is_the_fuzzed_one(fuzz_server, tokens) -> None:
    # a login is needed for the document too (every endpoint but /health and /auth/token)
    assert httpx.get(fuzz_server.url + "/openapi.json").status_code == 401
    r = httpx.get(fuzz_server.url + "/openapi.json", headers=tokens["obs"])
    assert r.status_code == 200 and r.json() == OPENAPI


def _fuzzed(examples: int):  # type: ignore[no-untyped-def]
    """hypothesis' settings of a fuzzed operation: ``examples`` per operation, seeded."""
    return settings(
        max_examples=examples,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        phases=[Phase.explicit, Phase.generate],
        derandomize=True,
    )


@schema.parametrize()
@_fuzzed(EXAMPLES)
def test_no_server_error(case, tokens, fuzz_server) -> None:
    """Each generated request is sent as every role (and with no login at all)."""
    _send_as_every_role(case, tokens, fuzz_server)


@ik_schema.parametrize()
@_fuzzed(IK_EXAMPLES)
def test_ik_no_server_error(case, tokens, fuzz_server) -> None:
    """POST /ik, which the main run leaves out for its solves' time."""
    _send_as_every_role(case, tokens, fuzz_server)


def _send_as_every_role(case, tokens, fuzz_server) -> None:  # type: ignore[no-untyped-def]
    logout = case.path == "/api/v1/auth/logout"
    own = case.path == "/api/v1/auth/password"
    if case.path == "/api/v1/users/{name}/password" and case.path_parameters:
        if case.path_parameters.get("name") in USERS:
            case.path_parameters["name"] += "-not-seeded"
    for user in [*ROLES, None]:
        if user is None:
            headers = {}
        elif logout:
            headers = login_of(fuzz_server, user)
        else:
            headers = tokens[f"pw-{user}" if own else user]
        r = case.call(base_url=fuzz_server.url, headers=headers, timeout=30)
        assert r.status_code < 500, (
            f"as {user}: {case.method} {case.formatted_path} -> {r.status_code} {r.text}"
        )
        # no invalid input accepted (issue 8): a request that breaks the schema is refused
        try:
            case.validate_response(r, checks=[negative_data_rejection], headers=headers)
        except AssertionError as exc:
            raise AssertionError(f"as {user}: {exc}") from None


def test_the_fuzzed_logins_stand_at_the_end(tokens, fuzz_server) -> None:
    """Runs after the fuzzing (pytest keeps the file's order): had an operation ended
    the shared logins, most of the fuzzing would have seen only 401."""
    for user in ROLES:
        r = httpx.get(fuzz_server.url + "/api/v1/state", headers=tokens[user])
        assert r.status_code == 200, (user, r.text)
