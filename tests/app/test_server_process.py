"""Against a real server process (``mns serve`` under uvicorn, fake twin): the
scripted-session example, and SIGKILL after N acknowledged commands losing none of
them from the audit trail."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time

import httpx
from conftest import REPO, password


def test_sigkill_loses_no_acknowledged_command(server_factory, tmp_path) -> None:
    srv = server_factory()
    h = {"Authorization": f"Bearer {srv.token('cli')}"}
    hs = {"Authorization": f"Bearer {srv.token('svc')}"}
    acked: list[int] = []
    with httpx.Client(base_url=srv.url + "/api/v1", timeout=10) as c:
        script = [
            (h, "/control/acquire", {}),
            (hs, "/control/acquire", {}),  # refused 409: audited all the same
            (h, "/field/plan", {"direction": [0, 0, 1]}),
            (h, "/field/target", {"direction": [1, 0, 1]}),
            (hs, "/jog", {"manipulator": "left", "joint": "phi", "delta": 0.1}),  # 403
            (h, "/stop", None),
            (h, "/field/target", {"direction": [1, 0, 0]}),  # 423
            (h, "/stop", None),
        ] * 3
        for headers, path, body in script:
            r = c.post(path, headers=headers, json=body)
            if "x-audit-id" in r.headers:
                acked.append(int(r.headers["x-audit-id"]))
            c.post("/control/heartbeat", headers=h)
        n = len(acked)
        assert n >= 20  # every command but the plan is audited (a plan changes nothing)
    srv.kill()  # SIGKILL, server and worker, right after the last answer
    srv2 = server_factory(srv.data_dir)
    ha = {"Authorization": f"Bearer {srv2.token('adm')}"}
    items = httpx.get(srv2.url + "/api/v1/audit", params={"limit": 1000}, headers=ha).json()[
        "items"
    ]
    ids = {row["id"] for row in items}
    assert set(acked) <= ids, sorted(set(acked) - ids)


def test_scripted_session_example(server_factory, tmp_path) -> None:
    srv = server_factory()
    out = tmp_path / "session.csv"
    env = {**os.environ, "MNS_PASSWORD": password("cli"), "MNS_SERVICE_PASSWORD": password("svc")}
    targets = tmp_path / "targets.json"
    targets.write_text(
        json.dumps(
            [
                {"direction": [1, 0, 1], "dwell_s": 0.3},
                {"direction": [0, 1, 0], "magnitude_T": 0.1, "dwell_s": 0.3},
            ]
        )
    )
    cmd = [
        sys.executable,
        str(REPO / "examples" / "scripted_session.py"),
        "--url",
        srv.url,
        "--user",
        "cli",
        "--service-user",
        "svc",
        "--targets",
        str(targets),
        "--out",
        str(out),
        "--decimate",
        "20",
    ]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    rows = list(csv.reader(out.open()))
    assert rows[0][0] == "t_s" and rows[0][-1] == "field_z_T" and len(rows[0]) == 34
    assert len(rows) - 1 == -(-summary["rows"] // 20)


def test_real_twin_server_jog_and_stop(server_factory) -> None:
    """Needs the real twin (twin.live.LiveTwin): a full server on the physics."""
    from conftest import REAL

    srv = server_factory(twin=REAL)
    h = {"Authorization": f"Bearer {srv.token('svc')}"}
    with httpx.Client(base_url=srv.url + "/api/v1", timeout=30) as c:
        assert c.post("/control/acquire", headers=h, json={}).status_code == 200
        for _ in range(8):  # 0.8 s of velocity jog at the jog speed (0.2 rad/s)
            r = c.post(
                "/jog", headers=h, json={"manipulator": "left", "joint": "theta", "velocity": 0.2}
            )
            assert r.status_code == 200, r.text
            assert c.post("/control/heartbeat", headers=h).status_code == 200
            time.sleep(0.1)
        stop = c.post("/stop", headers=h).json()
        assert stop["latched"]
        for _ in range(100):
            c.post("/control/heartbeat", headers=h)
            s = c.get("/state", headers=h).json()
            if s["last_stop"]["standstill_time_s"] is not None:
                break
            time.sleep(0.05)
        ls = s["last_stop"]
        # v / a_max at the jog speed: 0.2 / 20 = 0.01 s, plus 2 ms detection, plus the
        # 20 ms velocity window the twin reports standstill through
        assert ls["stopping_time_s"] <= ls["planned_stopping_time_s"] + 0.002 + 0.02, ls
        assert s["joints"]["left"]["theta"]["position"] > 0.1
        assert c.post("/reset", headers=h).status_code == 200
        assert c.get("/state", headers=h).json()["mode"] == "ready"


def test_a_forwarded_for_header_does_not_make_a_new_client_of_a_local_one(
    server_factory,
) -> None:
    """The lockout is the name's at one client address, the socket's peer: a local
    process naming a new X-Forwarded-For every five wrong passwords is still locked out
    (uvicorn believes 127.0.0.1's header by default; mns serve names no proxy unless
    MNS_FORWARDED_ALLOW_IPS does)."""
    srv = server_factory()
    codes = []
    with httpx.Client(base_url=srv.url + "/api/v1", timeout=30) as c:
        for i in range(7):
            r = c.post(
                "/auth/token",
                data={"username": "cli", "password": "wrong"},
                headers={"X-Forwarded-For": f"10.9.8.{i}"},
            )
            codes.append(r.status_code)
        right = c.post(
            "/auth/token",
            data={"username": "cli", "password": password("cli")},
            headers={"X-Forwarded-For": "10.9.8.200"},
        )
    assert codes == [401] * 5 + [429, 429], codes
    assert right.status_code == 429, right.text  # the same client, whatever it says
