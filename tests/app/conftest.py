"""Fixtures for the web layer: a server on a fresh data dir, users of every role.

Most tests drive the live loop with :class:`fake_twin.FakeTwin` (kinematics only) so
they test the web layer, the supervisor and the channel, not the physics; tests that
need the real :class:`twin.live.LiveTwin` say so in their names and module docstrings.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
if str(HERE) not in sys.path:  # the spawned worker inherits sys.path and imports fake_twin
    sys.path.insert(0, str(HERE))

from app import auth  # noqa: E402
from app.db import Database  # noqa: E402
from app.main import create_app  # noqa: E402
from app.settings import Settings  # noqa: E402
from tests.keep import keep_sending  # noqa: E402, F401 - for the tests here

FAKE = "fake_twin:FakeTwin"
REAL = "twin.live:LiveTwin"
KEY = "test-signing-key-0123456789abcdef0123456789abcdef"
USERS = {
    "obs": "observer",
    "cli": "clinician",
    "cli2": "clinician",
    "svc": "service",
    "svc2": "service",
    "adm": "admin",
}
ORIGIN = "http://testserver"


@pytest.fixture(autouse=True, scope="session")
def cheap_password_hashes() -> Iterator[tuple[object, str]]:
    """Passwords hashed at a test's cost in this process: argon2id still, at 1 MiB and
    one pass (2 ms) instead of the product's 64 MiB, three passes (0.2 s here).  This
    directory's in-process servers seed six users and log them in up front, 2.4 s of
    argon2 a test at the product's cost, and a login's hash held the harness's heartbeat
    threads up on a loaded day.  Servers in a child process verify with the product's hasher (a
    cheap stored hash is rehashed there at its first login, as in production after a
    cost change).  ``real_password_hashes`` restores the product's for a test.
    Yields the product's (hasher, dummy hash)."""
    from pwdlib import PasswordHash  # noqa: PLC0415
    from pwdlib.hashers.argon2 import Argon2Hasher  # noqa: PLC0415

    product = (auth._hasher, auth._DUMMY_HASH)
    cheap = PasswordHash((Argon2Hasher(time_cost=1, memory_cost=1024, parallelism=1),))
    auth._hasher, auth._DUMMY_HASH = cheap, cheap.hash("a dummy for unknown names")
    yield product
    auth._hasher, auth._DUMMY_HASH = product


@pytest.fixture
def real_password_hashes(
    cheap_password_hashes: tuple[object, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The product's password hasher (argon2id at pwdlib's recommended cost) for a test."""
    monkeypatch.setattr(auth, "_hasher", cheap_password_hashes[0])
    monkeypatch.setattr(auth, "_DUMMY_HASH", cheap_password_hashes[1])


def password(name: str) -> str:
    return f"pw-{name}-0123456789"


def make_settings(data_dir: Path, **kw) -> Settings:
    base = {
        "data_dir": data_dir,
        "secret_key": KEY,
        "twin": FAKE,
        "persist_period_s": 0.1,
        "allowed_hosts": ["testserver"],  # TestClient's Host (app/hosts.py)
        "worker_start_timeout_s": 120.0,
        # this machine is shared (load ~8 on 2 cores): a 100 ms scheduling gap would fault
        # the loop; the lag fault itself is tested at unit level (test_supervisor.py)
        "lag_fault_s": 5.0,
        # the same: the login check and the audit row of a jog may take a second here
        "jog_max_age_s": 5.0,
        # the same: a worker starved for 2 s is not hung here (tested with 1 s where asked)
        "worker_hang_timeout_s": 20.0,
    }
    return Settings(**{**base, **kw})


def seed_users(settings: Settings) -> None:
    settings.ensure_data_dir()
    db = Database(settings.db_path)
    for name, role in USERS.items():
        if auth.get_user(db, name) is None:
            auth.add_user(db, name, role, password(name))
    db.close()


class Api:
    """A TestClient with a bearer token per user: ``api.post("cli", "/stop")``."""

    def __init__(self, client: TestClient, app) -> None:
        self.c = client
        self.app = app
        self.tokens: dict[str, str] = {}

    def headers(self, user: str | None) -> dict[str, str]:
        if user is None:
            return {}
        if user not in self.tokens:
            r = self.c.post(
                "/api/v1/auth/token", data={"username": user, "password": password(user)}
            )
            assert r.status_code == 200, r.text
            self.tokens[user] = r.json()["access_token"]
        return {"Authorization": f"Bearer {self.tokens[user]}"}

    def get(self, user: str | None, path: str, **kw) -> httpx.Response:
        return self.c.get("/api/v1" + path, headers=self.headers(user), **kw)

    def post(self, user: str | None, path: str, json=None, **kw) -> httpx.Response:
        return self.c.post("/api/v1" + path, headers=self.headers(user), json=json, **kw)

    def delete(self, user: str | None, path: str, **kw) -> httpx.Response:
        return self.c.delete("/api/v1" + path, headers=self.headers(user), **kw)

    def state(self, user: str = "obs") -> dict:
        r = self.get(user, "/state")
        assert r.status_code == 200, r.text
        return r.json()

    def wait(
        self, pred, timeout_s: float = 10.0, user: str = "obs", heartbeat: str | None = None
    ) -> dict:
        """Poll /state until ``pred(state)`` (sending ``heartbeat``'s heartbeats)."""
        t_end = time.monotonic() + timeout_s
        while True:
            if heartbeat:
                self.post(heartbeat, "/control/heartbeat")
            s = self.state(user)
            if pred(s):
                return s
            if time.monotonic() > t_end:
                raise AssertionError(f"timed out; last state mode={s['mode']} alarms={s['alarms']}")
            time.sleep(0.02)

    def audit(self, user: str = "adm", **params) -> list[dict]:
        r = self.get(user, "/audit", params={"limit": 1000, **params})
        assert r.status_code == 200, r.text
        return r.json()["items"]


@contextlib.contextmanager
def running_app(settings: Settings) -> Iterator[Api]:
    seed_users(settings)
    app = create_app(settings)
    with TestClient(app, base_url=ORIGIN) as client:
        a = Api(client, app)
        for name in USERS:  # log in up front: argon2 takes a while, heartbeats don't wait
            a.headers(name)
        yield a


@pytest.fixture
def api(tmp_path: Path) -> Iterator[Api]:
    """A fresh server (fake twin) on its own data dir."""
    with running_app(make_settings(tmp_path / "data")) as a:
        yield a


@pytest.fixture(scope="module")
def shared_api(tmp_path_factory) -> Iterator[Api]:
    """One server for a module of tests that do not depend on each other's state."""
    with running_app(make_settings(tmp_path_factory.mktemp("shared") / "data")) as a:
        yield a


# ---- a real uvicorn server in a child process ------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(
        self,
        data_dir: Path,
        twin: str = FAKE,
        port: int | None = None,
        extra_env: dict[str, str] | None = None,
    ) -> None:
        self.data_dir = data_dir
        self.twin = twin
        self.extra_env = dict(extra_env or {})
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None
        self.log = data_dir.parent / f"server-{self.port}.log"
        self._tokens: dict[str, str] = {}
        self._tokens_lock = threading.Lock()

    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.update(
            MNS_DATA_DIR=str(self.data_dir),
            MNS_SECRET_KEY=KEY,
            MNS_TWIN=self.twin,
            MNS_PERSIST_PERIOD_S="0.1",
            MNS_LAG_FAULT_S="5.0",
            MNS_JOG_MAX_AGE_S="5.0",
            PYTHONPATH=os.pathsep.join([str(HERE), str(REPO), env.get("PYTHONPATH", "")]),
        )
        env.setdefault("NUMBA_CACHE_DIR", str(REPO / ".numba_cache"))
        env.pop("MNS_FAULT_INJECTION", None)  # only where a test asks for it
        env.update(self.extra_env)
        return env

    def start(self, timeout_s: float = 120.0) -> Server:
        cmd = [sys.executable, "-m", "app.cli", "serve", "--port", str(self.port)]
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                cmd, env=self.env(), cwd=REPO, stdout=log, stderr=log, start_new_session=True
            )
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited {self.proc.returncode}: {self.log.read_text()}")
            try:
                if httpx.get(self.url + "/api/v1/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server did not come up: {self.log.read_text()}")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Signal the server's process group (the server and its worker)."""
        assert self.proc is not None
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, sig)
        self.proc.wait(30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()

    def token(self, user: str) -> str:
        """``user``'s bearer token: one login per user and server, as a script keeps its
        token (the lease is bound to the login: a second one is a second client).  A
        cached one is returned without the lock: a login of another user (argon2, 0.4 s
        here) held a heartbeat thread's lookup past its lease."""
        token = self._tokens.get(user)
        if token is not None:
            return token
        with self._tokens_lock:  # heartbeat threads ask too: one login, not two
            if user not in self._tokens:
                r = httpx.post(
                    self.url + "/api/v1/auth/token",
                    data={"username": user, "password": password(user)},
                    timeout=10,
                )
                assert r.status_code == 200, r.text
                self._tokens[user] = r.json()["access_token"]
            return self._tokens[user]


@pytest.fixture
def server_factory(tmp_path: Path) -> Iterator:
    made: list[Server] = []

    def make(data_dir: Path | None = None, twin: str = FAKE) -> Server:
        d = data_dir or tmp_path / "data"
        seed_users(make_settings(d))
        s = Server(d, twin)
        made.append(s)
        return s.start()

    yield make
    for s in made:
        s.stop()


def disk_hangs(db) -> tuple[threading.Event, threading.Thread]:  # type: ignore[no-untyped-def]
    """Hold the writing connection, as a write stuck in fsync holds it, until the event
    is set (10 s at most); returns once it is held."""
    held, release = threading.Event(), threading.Event()

    def hang() -> None:
        with db._lock:
            held.set()
            release.wait(10.0)

    disk = threading.Thread(target=hang)
    disk.start()
    held.wait(5.0)
    return release, disk
