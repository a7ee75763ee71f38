"""A real server for the browser tests: uvicorn on a free loopback port, a temporary
``MNS_DATA_DIR`` with one user per role, Debian's chromium driven by Playwright.

Screenshots go to ``artifacts/browser/`` (kept as test artifacts).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "artifacts" / "browser"
CHROMIUM = os.environ.get("MNS_CHROMIUM", "/usr/bin/chromium")
ROLES = ("clinician", "service", "observer", "admin")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Server:
    base: str
    proc: subprocess.Popen
    passwords: dict[str, str]
    data_dir: Path

    #: bearer tokens by role with the time they expire (monotonic): a login verifies an
    #: argon2id hash, a deliberately costly CPU job; polling the state with a new login
    #: every 50 ms starved the server's event loop and the pages' heartbeats of the CPU
    #: (leases lost under load on a slow day), which no real client does
    _tokens: dict[str, tuple[str, float]] = field(default_factory=dict)
    _tokens_lock: threading.Lock = field(default_factory=threading.Lock)

    def token(self, role: str) -> str:
        # a cached one without the lock: another role's login (argon2, 0.4 s here) must
        # not hold a heartbeat thread's lookup past its lease
        cached = self._tokens.get(role)
        if cached is not None and time.monotonic() < cached[1]:
            return cached[0]
        with self._tokens_lock:  # heartbeat threads ask too: one login, not two
            return self._token(role)

    def _token(self, role: str) -> str:
        cached = self._tokens.get(role)
        if cached is not None and time.monotonic() < cached[1]:
            return cached[0]
        if cached is not None:  # refreshed, so it stays the same login (the lease is bound to it)
            r = httpx.post(
                self.base + "/api/v1/auth/refresh",
                headers={"Authorization": f"Bearer {cached[0]}"},
            )
        else:
            r = httpx.post(
                self.base + "/api/v1/auth/token",
                data={"username": role, "password": self.passwords[role]},
            )
        r.raise_for_status()
        body = r.json()
        # renewed at half its lifetime, well before it expires
        self._tokens[role] = (body["access_token"], time.monotonic() + 0.5 * body["expires_in"])
        return body["access_token"]

    def api(self, role: str) -> httpx.Client:
        return httpx.Client(
            base_url=self.base + "/api/v1",
            headers={"Authorization": f"Bearer {self.token(role)}"},
            timeout=30.0,
        )

    def state(self) -> dict:
        with self.api("observer") as c:
            return c.get("/state").json()

    def worker_pid(self) -> int:
        """The live-loop worker: the pid the live loop reports in its state (the one whose
        states reach the pages), else the server's spawned child."""
        with contextlib.suppress(httpx.HTTPError, KeyError, TypeError, ValueError):
            pid = self.state()["live_loop"].get("pid")
            if pid:
                return int(pid)
        out = subprocess.run(
            ["ps", "-o", "pid=,args=", "--ppid", str(self.proc.pid)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        for line in out.splitlines():
            pid, _, args = line.strip().partition(" ")
            if "multiprocessing" in args and "resource_tracker" not in args:
                return int(pid)
        raise RuntimeError(f"no worker process under {self.proc.pid}:\n{out}")


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    data = tmp_path_factory.mktemp("mns_data")
    env = dict(os.environ, MNS_DATA_DIR=str(data), MNS_VISER_PORT=str(_free_port()))
    env.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".numba_cache"))
    # Chromium renders WebGL in software (SwiftShader) on the same 2 cores as the live
    # loop: the loop may lag by more than the config's 100 ms fault bound while a frame
    # renders.  The lag fault itself is tested in tests/app; here it would only stop the
    # machine under test.
    env["MNS_LAG_FAULT_S"] = "5.0"
    env["MNS_JOG_MAX_AGE_S"] = "5.0"
    # the stale-telemetry test stops the worker (SIGSTOP) for seconds: the hang watchdog
    # would end it (that is tested in tests/app/test_fault_catalogue.py)
    env["MNS_WORKER_HANG_TIMEOUT_S"] = "120"
    # the socket-drop test closes the pages' telemetry sockets from the server's side
    env["MNS_FAULT_INJECTION"] = "1"
    passwords = {r: secrets.token_urlsafe(12) for r in ROLES}
    code = (
        "import sys\n"
        "from app.settings import Settings\nfrom app.db import Database\n"
        "from app.auth import add_user\n"
        "s = Settings(); s.ensure_data_dir(); db = Database(s.db_path)\n"
        "for line in sys.stdin:\n"
        "    n, p = line.split()\n"
        "    add_user(db, n, n, p)\n"
    )
    subprocess.run(
        [sys.executable, "-c", code],
        input="".join(f"{r} {p}\n" for r, p in passwords.items()),
        text=True,
        env=env,
        cwd=ROOT,
        check=True,
    )
    port = _free_port()
    log = open(data / "server.log", "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "tests.browser.server_app:make_app",
         "--host", "127.0.0.1", "--port", str(port)],
        env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 240  # the worker may compile numba kernels first
    while True:
        try:
            if httpx.get(base + "/api/v1/health", timeout=2).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            log.flush()
            pytest.fail(f"server did not start:\n{(data / 'server.log').read_text()[-3000:]}")
        time.sleep(0.5)
    srv = Server(base, proc, passwords, data)
    try:
        yield srv
    finally:
        with _suppress():
            os.kill(srv.worker_pid(), signal.SIGCONT)
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


class _suppress:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> bool:
        return True


@pytest.fixture(scope="session")
def browser() -> Iterator[object]:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"chromium not found at {CHROMIUM} (make chromium installs it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=CHROMIUM,
            args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
        )
        yield b
        b.close()


@pytest.fixture()
def login(server: Server, browser):  # type: ignore[no-untyped-def]
    """``login(role, path)``: a fresh page logged in as ``role`` on ``path``."""
    contexts = []

    def _login(role: str, path: str = "/"):  # type: ignore[no-untyped-def]
        ctx = browser.new_context(viewport={"width": 1400, "height": 900})
        contexts.append(ctx)
        page = ctx.new_page()
        page.goto(server.base + "/login?next=" + path)
        page.fill("#username", role)
        page.fill("#password", server.passwords[role])
        page.click("#login-submit")
        page.wait_for_url(server.base + path)
        return page

    yield _login
    for c in contexts:
        c.close()


def shot(page, name: str) -> Path:  # type: ignore[no-untyped-def]
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    p = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(p))
    return p
