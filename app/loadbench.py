"""The live-loop benchmark under load (issue #8, benchmark 3 and load test 4).

Starts a real console (``mns serve`` on a free loopback port, a fresh data directory),
then for ``seconds`` of wall time:

- ``clients`` WebSocket telemetry clients count their messages and the telemetry age
  (receive time minus the state's ``published_unix_s``; same machine, same clock);
- a REST load of ``rps`` requests per second (GET /state and POST /control/heartbeat from
  the lease holder, half each) measures latency;
- the lease holder sends field targets every few seconds and measures the time from
  the command to the first motion reported by telemetry;

and reads the live loop's own statistics at the end (lag histogram, lag warnings, the
largest lag).  Only loopback addresses are used; every loop is bounded in time.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parent.parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _add_user(env: dict, name: str, role: str, password: str) -> None:
    subprocess.run(
        [sys.executable, "-m", "app.cli", "user", "add", name, "--role", role],
        input=password + "\n", text=True, env=env, check=True, cwd=REPO,
        capture_output=True,
    )  # fmt: skip


def _pct(x: list[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(x), q)) if x else None


async def _telemetry_client(url: str, token: str, stop: float, out: dict) -> None:
    import websockets  # noqa: PLC0415

    ages: list[float] = []
    n = 0
    t_first = None
    async with websockets.connect(url, additional_headers={"Authorization": f"Bearer {token}"},
                                  max_size=2**22) as ws:  # fmt: skip
        while time.time() < stop:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.05, stop - time.time()))
            except TimeoutError:
                break
            now = time.time()
            s = json.loads(msg)
            if "published_unix_s" in s:
                ages.append(now - float(s["published_unix_s"]))
            n += 1
            t_first = t_first or now
            out.setdefault("motion_events", []).append((now, _moving(s)))
    span = time.time() - (t_first or time.time())
    out["messages"] = n
    out["rate_hz"] = n / span if span > 0 else 0.0
    out["ages"] = ages


def _moving(s: dict) -> bool:
    for m in s.get("joints", {}).values():
        for j in m.values():
            if abs(j.get("velocity", 0.0)) > 1e-3:
                return True
    return False


async def _run_load(base: str, ws_url: str, token: str, seconds: float, clients: int,
                    rps: float) -> dict:  # fmt: skip
    stop = time.time() + seconds
    outs: list[dict] = [{} for _ in range(clients)]
    tasks = [asyncio.create_task(_telemetry_client(ws_url, token, stop, o)) for o in outs]
    lat: list[float] = []
    errors = 0
    motion_latency: list[float] = []
    headers = {"Authorization": f"Bearer {token}"}
    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=10.0) as c:
        (await c.post("/control/acquire", json={})).raise_for_status()
        k = 0
        t_next = time.time()
        next_target = time.time() + 2.0
        directions = [[0, 1, 0], [1, 0, 1], [0, 1, 1], [-1, 1, 0], [0, 0, 1], [1, 1, 0]]
        pending: tuple[float, int] | None = None
        while time.time() < stop:
            # the lease holder's heartbeat never waits behind the load
            if k % 2 == 0:
                path, method = "/state", "GET"
            else:
                path, method = "/control/heartbeat", "POST"
            t0 = time.perf_counter()
            r = await (c.get(path) if method == "GET" else c.post(path, json={}))
            lat.append(time.perf_counter() - t0)
            errors += r.status_code >= 500
            k += 1
            if time.time() >= next_target and pending is None:
                d = directions[len(motion_latency) % len(directions)]
                t_cmd = time.time()
                r = await c.post("/field/target", json={"direction": d})
                if r.status_code == 200:
                    pending = (t_cmd, len(outs[0].get("motion_events", [])))
                next_target = time.time() + 4.0
            if pending is not None:
                ev = outs[0].get("motion_events", [])
                hit = next((t for t, mv in ev[pending[1] :] if mv and t >= pending[0]), None)
                if hit is not None:
                    motion_latency.append(hit - pending[0])
                    pending = None
            t_next += 1.0 / rps
            await asyncio.sleep(max(0.0, t_next - time.time()))
        loop_stats = (await c.get("/state")).json().get("loop", {})
        with contextlib.suppress(httpx.HTTPError):
            await c.post("/stop", json={})
    await asyncio.gather(*tasks, return_exceptions=True)
    ages = [a for o in outs for a in o.get("ages", [])]
    rates = [o.get("rate_hz", 0.0) for o in outs]
    return {
        "rest_requests": len(lat),
        "rest_server_errors": int(errors),
        "rest_latency_p50_ms": 1e3 * (_pct(lat, 50) or 0.0),
        "rest_latency_p99_ms": 1e3 * (_pct(lat, 99) or 0.0),
        "telemetry_clients": clients,
        "telemetry_rate_hz_min": float(min(rates)) if rates else None,
        "telemetry_age_p50_ms": 1e3 * (_pct(ages, 50) or 0.0),
        "telemetry_age_p99_ms": 1e3 * (_pct(ages, 99) or 0.0),
        "command_to_first_motion_ms": [1e3 * x for x in motion_latency],
        "loop": loop_stats,
    }


def live_bench(config: str | None = None, seconds: float = 60.0, clients: int = 20,
               rps: float = 50.0) -> dict:  # fmt: skip
    """Run the benchmark against a fresh server; returns its figures."""
    port = _free_port()
    with tempfile.TemporaryDirectory(prefix="mns-bench-") as data:
        env = dict(os.environ, MNS_DATA_DIR=data, MNS_VISER_PORT=str(_free_port()))
        pw = "bench-" + os.urandom(8).hex()
        _add_user(env, "bench", "clinician", pw)
        cmd = [sys.executable, "-m", "app.cli", "serve", "--port", str(port)]
        if config:
            cmd += ["--config", config]
        proc = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)  # fmt: skip
        base = f"http://127.0.0.1:{port}/api/v1"
        try:
            deadline = time.time() + 180.0
            while time.time() < deadline:
                with contextlib.suppress(httpx.HTTPError):
                    if httpx.get(base + "/health", timeout=2.0).status_code == 200:
                        break
                time.sleep(0.5)
            else:
                raise RuntimeError("the console did not come up within 180 s")
            tok = httpx.post(base + "/auth/token", data={"username": "bench", "password": pw})
            tok.raise_for_status()
            token = tok.json()["access_token"]
            ws_url = f"ws://127.0.0.1:{port}/api/v1/telemetry"
            return asyncio.run(_run_load(base, ws_url, token, seconds, clients, rps))
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
