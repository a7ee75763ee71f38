"""Tools of the app-level fault catalogue (tests/app/test_fault_catalogue.py): a client
per user on a real server, a heartbeat thread, a delaying TCP proxy, and the deviation
of a recorded stop from its planned stop.

The planned stop is recomputed here from the recording, independently of the twin: at
the stop instant t0 the reference r0 and its velocity v0 (a backward difference over one
servo period), every joint decelerating along the path tangent so that all reach zero
speed together after T = max_j |v0_j| / a_max_j (twin.live.Stop, IEC 60204-1 category 2,
the same path for category 1 before the brakes):
    r(t) = r0 + v0 tau - v0 tau^2 / (2 T),  tau = min(t - t0, T).
The deviation is max over t >= t0 of |position_load(t) - r(t)| per joint.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import io
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np

JOINTS = ("zeta", "theta", "phi")
MANIPULATORS = ("left", "right")


class Client:
    """Bearer-token clients on one server: ``c.post("cli", "/stop")``."""

    def __init__(self, srv: Any, base_url: str | None = None) -> None:
        self.srv = srv
        self.base = (base_url or srv.url) + "/api/v1"
        self.http = httpx.Client(timeout=30)
        #: the heartbeat threads' own client, made once: making one costs 50-100 ms (its
        #: TLS context), several hundred on a loaded machine, which a heartbeat thread
        #: that made its own spent before its first heartbeat, the lease lapsing meanwhile
        self.hb_http = httpx.Client(timeout=10)

    def h(self, user: str) -> dict[str, str]:
        """``user``'s bearer header: the server's one login of that user (Server.token)."""
        return {"Authorization": f"Bearer {self.srv.token(user)}"}

    def get(self, user: str, path: str, **kw) -> httpx.Response:
        return self.http.get(self.base + path, headers=self.h(user), **kw)

    def post(self, user: str, path: str, json=None, headers=None, **kw) -> httpx.Response:
        hh = {**self.h(user), **(headers or {})}
        return self.http.post(self.base + path, headers=hh, json=json, **kw)

    def state(self) -> dict:
        r = self.get("obs", "/state")
        assert r.status_code == 200, r.text
        return r.json()

    def wait(self, pred, timeout_s: float = 20.0, poll_s: float = 0.02) -> dict:
        t_end = time.monotonic() + timeout_s
        while True:
            r = self.get("obs", "/state")
            if r.status_code == 200 and pred(r.json()):
                return r.json()
            if time.monotonic() > t_end:
                s = r.json() if r.status_code == 200 else r.text
                if isinstance(s, dict):  # what explains a wait first, then the rest
                    keys = ("time_s", "mode", "alarms", "last_stop", "live_loop", "loop")
                    s = {**{k: s.get(k) for k in keys}, "rest": str(s)[:800]}
                raise AssertionError(f"timed out waiting; last state: {str(s)[:3000]}")
            time.sleep(poll_s)

    def audit(self, **params) -> list[dict]:
        r = self.get("adm", "/audit", params={"limit": 1000, **params})
        assert r.status_code == 200, r.text
        return r.json()["items"]

    def inject(self, **body) -> dict:
        r = self.post("svc", "/control/fault-injection", body)
        assert r.status_code == 200, r.text
        return r.json()

    def close(self) -> None:
        self.http.close()
        self.hb_http.close()


def top_speed(s: dict) -> float:
    return max(abs(v["velocity"]) for m in s["joints"].values() for v in m.values())


@dataclass
class Heartbeats:
    """Sends ``user``'s heartbeats one at a time every ``period_s`` (as the console's Web
    Worker does: the next one leaves ``period_s`` after the previous answer).  The first
    leaves from :meth:`start` itself, before it returns: what the caller does next (a
    move, a reset) comes after a heartbeat, however late the thread gets going."""

    client: Client
    user: str
    period_s: float = 0.1
    base_url: str | None = None
    sent: list[tuple[float, int, float]] = field(default_factory=list)  # (t, status, rtt)
    last_ok: dict | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> Heartbeats:
        self._stop.clear()
        self._beat()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _beat(self) -> None:
        url = (self.base_url or self.client.srv.url) + "/api/v1/control/heartbeat"
        t = time.monotonic()
        try:
            r = self.client.hb_http.post(url, headers=self.client.h(self.user))
            code = r.status_code
            if code == 200:
                self.last_ok = r.json()
        except (httpx.HTTPError, RuntimeError):  # RuntimeError: the client closed meanwhile
            code = 0
        self.sent.append((t, code, time.monotonic() - t))

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self._beat()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(15)


class DelayProxy:
    """A loopback TCP proxy that delays every byte sent toward the server by
    ``delay_s`` (order kept); answers come back undelayed.  It runs in its own thread and
    event loop and closes itself after ``lifetime_s`` at the latest."""

    def __init__(self, upstream_port: int, delay_s: float, lifetime_s: float = 60.0) -> None:
        self.upstream_port = upstream_port
        self.delay_s = delay_s
        self.lifetime_s = lifetime_s
        self.port = 0
        self.url = ""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._done: asyncio.Event | None = None

    async def _pipe_delayed(self, reader, writer) -> None:
        loop = asyncio.get_running_loop()
        q: asyncio.Queue = asyncio.Queue()

        async def deliver() -> None:
            while True:
                due, data = await q.get()
                await asyncio.sleep(max(0.0, due - loop.time()))
                if not data:
                    return
                writer.write(data)
                await writer.drain()

        task = asyncio.create_task(deliver())
        try:
            while data := await reader.read(65536):
                q.put_nowait((loop.time() + self.delay_s, data))
        finally:
            q.put_nowait((loop.time() + self.delay_s, b""))
            await task
            writer.close()

    async def _pipe(self, reader, writer) -> None:
        try:
            while data := await reader.read(65536):
                writer.write(data)
                await writer.drain()
        finally:
            writer.close()

    async def _handle(self, reader, writer) -> None:
        try:
            up_r, up_w = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError:
            writer.close()
            return
        with contextlib.suppress(Exception):
            await asyncio.gather(self._pipe_delayed(reader, up_w), self._pipe(up_r, writer))

    async def _main(self) -> None:
        self._done = asyncio.Event()
        server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        self.port = server.sockets[0].getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self._ready.set()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._done.wait(), self.lifetime_s)
        server.close()
        for t in asyncio.all_tasks():
            if t is not asyncio.current_task():
                t.cancel()

    def __enter__(self) -> DelayProxy:
        def run() -> None:
            self._loop = asyncio.new_event_loop()
            with contextlib.suppress(Exception):
                self._loop.run_until_complete(self._main())
            self._loop.close()

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()
        assert self._ready.wait(10), "the proxy did not start"
        return self

    def __exit__(self, *exc) -> None:
        loop, done = self._loop, self._done
        if loop is not None and done is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(done.set)
        if self._thread is not None:
            self._thread.join(10)


# ---- the recorded stop against the planned one -----------------------------------------
def recording(client: Client, rec_id: str) -> dict[str, np.ndarray]:
    r = client.get("adm", f"/recordings/{rec_id}.csv")
    assert r.status_code == 200, r.text
    rows = list(csv.reader(io.StringIO(r.text)))
    cols = rows[0]
    data = np.array([[float(x) for x in row] for row in rows[1:]])
    return {c: data[:, i] for i, c in enumerate(cols)}


@dataclass(frozen=True)
class StopDeviation:
    rad: float  # worst theta/phi deviation from the planned stop, rad
    m: float  # worst zeta deviation, m
    planned_T_s: float  # planned stopping time from the recorded reference, s
    speed_at_stop: float  # the fastest rotary joint's reference speed at the stop, rad/s
    samples: int


def stop_deviation(rec: dict[str, np.ndarray], t0: float, a_max: dict[str, float]):
    t = rec["t_s"]
    k0 = int(np.searchsorted(t, t0 + 1e-9)) - 1
    assert 1 <= k0 < t.size - 10, (t0, t[0], t[-1])
    dt = t[k0] - t[k0 - 1]
    names = [(m, j) for m in MANIPULATORS for j in JOINTS]
    r0 = np.array([rec[f"{m}.{j}.reference"][k0] for m, j in names])
    v0 = np.array(
        [(rec[f"{m}.{j}.reference"][k0] - rec[f"{m}.{j}.reference"][k0 - 1]) / dt for m, j in names]
    )
    a = np.array([a_max[j] for _, j in names])
    T = float(np.max(np.abs(v0) / a))
    after = t[k0:]
    tau = np.clip(after - t[k0], 0.0, T)[:, None]
    planned = r0 + v0 * tau - (v0 / T if T > 0 else 0.0) * tau**2 / 2
    load = np.stack([rec[f"{m}.{j}.position_load"][k0:] for m, j in names], axis=1)
    dev = np.max(np.abs(load - planned), axis=0)
    zeta = [i for i, (_, j) in enumerate(names) if j == "zeta"]
    rot = [i for i, (_, j) in enumerate(names) if j != "zeta"]
    return StopDeviation(
        rad=float(dev[rot].max()),
        m=float(dev[zeta].max()),
        planned_T_s=T,
        speed_at_stop=float(np.abs(v0[rot]).max()),
        samples=int(after.size),
    )


def worker_pid(server_pid: int) -> int:
    """The live-loop worker: the server's child started by multiprocessing's spawn."""
    from pathlib import Path

    kids: list[int] = []
    for task in Path(f"/proc/{server_pid}/task").iterdir():
        text = (task / "children").read_text().split()
        kids += [int(x) for x in text]
    for pid in kids:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
        if b"spawn_main" in cmd and b"resource_tracker" not in cmd:
            return pid
    raise AssertionError(f"no worker among {kids}")
