"""The live-loop benchmark under load (issue #8, benchmark 3 and load test 4).

Starts a real console (``mns serve`` on a free loopback port, a fresh data directory),
then for ``seconds`` of wall time:

- ``clients`` WebSocket telemetry clients count their messages and the telemetry age
  (receive time minus the state's ``published_unix_s``; same machine, same clock);
- a REST load of ``rps`` requests per second (GET /state and POST /control/heartbeat from
  the lease holder, half each) measures latency;
- the lease holder sends a field target every 4 s, on its own task beside the REST load
  (a target's answer comes when its plan has started, 0.1-0.5 s), and measures the time
  from the command to the first motion reported by telemetry; every answer that is not a
  success (a refused target, a heartbeat refused because the lease was lost) is counted
  by request and status with its first reason, and an accepted target after which
  nothing moves within 10 s is counted too;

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

#: the field targets the lease holder sends, in turn (`mns bench --only plan` plans the
#: same ones alone: twin.bench.plan_speed)
TARGET_DIRECTIONS = ((0, 1, 0), (1, 0, 1), (0, 1, 1), (-1, 1, 0), (0, 0, 1), (1, 1, 0))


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


def _refusal(counts: dict[str, int], first: dict[str, str], what: str, r: httpx.Response) -> None:
    key = f"{what} {r.status_code}"
    counts[key] = counts.get(key, 0) + 1
    if key not in first:
        first[key] = r.text[:300]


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
    target_answer: list[float] = []
    # every answer that was not a success, by request and status, with the first reason:
    # a lost lease or a refused target must show in the figures, not only in fewer targets
    refused: dict[str, int] = {}
    first_refusal: dict[str, str] = {}
    targets_sent = 0
    no_motion = 0
    # the longest wall time between two heartbeats sent (the client's own starvation)
    hb_gap_max = 0.0
    headers = {"Authorization": f"Bearer {token}"}

    async def rest_load(c: httpx.AsyncClient) -> None:
        """GET /state and the lease holder's heartbeat, half each, at ``rps``."""
        nonlocal errors, hb_gap_max
        k = 0
        hb_last: float | None = None
        t_next = time.time()
        while time.time() < stop:
            path, method = ("/state", "GET") if k % 2 == 0 else ("/control/heartbeat", "POST")
            t0 = time.perf_counter()
            if method == "POST":
                if hb_last is not None:
                    hb_gap_max = max(hb_gap_max, t0 - hb_last)
                hb_last = t0
            r = await (c.get(path) if method == "GET" else c.post(path, json={}))
            lat.append(time.perf_counter() - t0)
            errors += r.status_code >= 500
            if r.status_code >= 400:
                _refusal(refused, first_refusal, f"{method} {path}", r)
            k += 1
            t_next += 1.0 / rps
            await asyncio.sleep(max(0.0, t_next - time.time()))

    async def targets(c: httpx.AsyncClient) -> None:
        """A field target every 4 s, beside the load (as the console's heartbeats come
        from a Web Worker, not from behind a target request): the time from the command
        to the first motion in telemetry."""
        nonlocal errors, targets_sent, no_motion
        await asyncio.sleep(2.0)
        while time.time() < stop - 1.0:
            d = list(TARGET_DIRECTIONS[targets_sent % len(TARGET_DIRECTIONS)])
            t_cmd = time.time()
            mark = len(outs[0].get("motion_events", []))
            r = await c.post("/field/target", json={"direction": d})
            target_answer.append(time.time() - t_cmd)
            targets_sent += 1
            errors += r.status_code >= 500
            if r.status_code == 200:
                while time.time() < min(stop, t_cmd + 10.0):
                    ev = outs[0].get("motion_events", [])
                    hit = next((t for t, mv in ev[mark:] if mv and t >= t_cmd), None)
                    if hit is not None:
                        motion_latency.append(hit - t_cmd)
                        break
                    await asyncio.sleep(0.01)
                else:
                    no_motion += time.time() < stop  # accepted, but nothing moved in 10 s
            else:
                _refusal(refused, first_refusal, "POST /field/target", r)
            await asyncio.sleep(max(0.0, t_cmd + 4.0 - time.time()))

    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=10.0) as c:
        (await c.post("/control/acquire", json={})).raise_for_status()
        await asyncio.gather(rest_load(c), targets(c))
        loop_stats = (await c.get("/state")).json().get("loop", {})
        with contextlib.suppress(httpx.HTTPError):
            await c.post("/stop", json={})
    await asyncio.gather(*tasks, return_exceptions=True)
    ages = [a for o in outs for a in o.get("ages", [])]
    rates = [o.get("rate_hz", 0.0) for o in outs]
    return {
        "rest_requests": len(lat),
        "rest_server_errors": int(errors),
        # seconds, as every machine interface (CONTRACT.md); they were ms until 2026-12-21
        "rest_latency_p50_s": _pct(lat, 50) or 0.0,
        "rest_latency_p99_s": _pct(lat, 99) or 0.0,
        "telemetry_clients": clients,
        "telemetry_rate_hz_min": float(min(rates)) if rates else None,
        "telemetry_age_p50_s": _pct(ages, 50) or 0.0,
        "telemetry_age_p99_s": _pct(ages, 99) or 0.0,
        "heartbeat_gap_max_s": hb_gap_max,
        "targets_sent": targets_sent,
        "targets_without_motion": no_motion,
        "target_answer_p50_s": _pct(target_answer, 50) or 0.0,
        "target_answer_max_s": max(target_answer, default=0.0),
        "refused": refused,
        "first_refusal": first_refusal,
        "command_to_first_motion_s": list(motion_latency),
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
