#!/usr/bin/env python3
"""A scripted navigation session through the REST API: copy it and change the targets.

Logs in, takes the operator lease, runs a sequence of field targets, dwelling at each
while a background thread sends the lease heartbeats, stops, hands the lease back and
downloads the session's recording as CSV.

Field targets need the clinician role; recordings are read by a service (or admin)
user, so the script logs in twice.  Passwords come from the environment
(``MNS_PASSWORD``, ``MNS_SERVICE_PASSWORD``) or are asked for.

    python examples/scripted_session.py --url http://127.0.0.1:8000 \\
        --user clinician --service-user service --out session.csv
"""

from __future__ import annotations

import argparse
import getpass
import json
import os
import sys
import threading
import time

import httpx

TARGETS = [  # (direction in the world frame, magnitude T or None, dwell s)
    ([1.0, 0.0, 0.0], None, 1.0),
    ([0.0, 1.0, 0.0], None, 1.0),
    ([0.0, 0.0, 1.0], 0.08, 1.0),
]
HEARTBEAT_PERIOD_S = 0.15  # well inside the supervisor's 0.5 s timeout


def login(client: httpx.Client, user: str, password: str) -> dict[str, str]:
    r = client.post("/api/v1/auth/token", data={"username": user, "password": password})
    r.raise_for_status()
    return {"Authorization": f"Bearer {r.json()['access_token']}"}


def check(r: httpx.Response) -> dict:
    if r.status_code >= 400:
        d = r.json().get("detail", {})
        msg = d.get("message", r.text) if isinstance(d, dict) else d
        raise SystemExit(f"{r.request.method} {r.request.url.path}: {r.status_code} {msg}")
    return r.json() if r.content else {}


class Heartbeat(threading.Thread):
    """Keeps the lease while the main thread dwells."""

    def __init__(self, client: httpx.Client, headers: dict[str, str]) -> None:
        super().__init__(daemon=True)
        self.client, self.headers = client, headers
        self.done = threading.Event()
        self.error: str | None = None

    def run(self) -> None:
        while not self.done.wait(HEARTBEAT_PERIOD_S):
            r = self.client.post("/api/v1/control/heartbeat", headers=self.headers)
            if r.status_code != 200:
                self.error = r.text
                return


def wait_until_settled(
    client: httpx.Client, headers: dict[str, str], timeout_s: float = 60
) -> dict:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        s = check(client.get("/api/v1/state", headers=headers))
        if s["mode"] not in ("moving", "stopping"):
            return s
        time.sleep(0.05)
    raise SystemExit("the move did not finish in time")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--user", default="clinician", help="a clinician: runs the targets")
    p.add_argument("--service-user", default="service", help="reads the recording")
    p.add_argument(
        "--targets", help='JSON file: [{"direction": [x,y,z], "magnitude_T": B, "dwell_s": s}]'
    )
    p.add_argument("--out", default="session.csv", help="where to write the recording CSV")
    p.add_argument("--decimate", type=int, default=1, help="keep every N-th sample")
    args = p.parse_args(argv)
    targets = TARGETS
    if args.targets:
        with open(args.targets) as f:
            targets = [
                (t["direction"], t.get("magnitude_T"), t.get("dwell_s", 1.0)) for t in json.load(f)
            ]
    pw = os.environ.get("MNS_PASSWORD") or getpass.getpass(f"password for {args.user}: ")
    spw = os.environ.get("MNS_SERVICE_PASSWORD") or getpass.getpass(
        f"password for {args.service_user}: "
    )

    with httpx.Client(base_url=args.url, timeout=30) as client:
        op = login(client, args.user, pw)
        check(client.post("/api/v1/control/acquire", headers=op, json={}))
        hb = Heartbeat(client, op)
        hb.start()
        try:
            if check(client.get("/api/v1/state", headers=op))["stop_latched"]:
                check(client.post("/api/v1/reset", headers=op))
            for direction, magnitude, dwell in targets:
                body = {"direction": direction}
                if magnitude is not None:
                    body["magnitude_T"] = magnitude
                plan = check(client.post("/api/v1/field/target", headers=op, json=body))
                print(
                    f"target {direction}: planned {plan.get('duration_s', 0):.2f} s",
                    file=sys.stderr,
                )
                s = wait_until_settled(client, op)
                print(f"  reached: mode {s['mode']}, field {s['field_T']} T", file=sys.stderr)
                time.sleep(dwell)
                if hb.error:
                    raise SystemExit(f"lost the lease: {hb.error}")
            stop = check(client.post("/api/v1/stop", headers=op))
            print(f"STOP: planned {stop['planned_stopping_time_s']:.3f} s", file=sys.stderr)
            wait_until_settled(client, op)
            check(client.post("/api/v1/reset", headers=op))
        finally:
            hb.done.set()
            hb.join()
            client.post("/api/v1/control/release", headers=op)

        svc = login(client, args.service_user, spw)
        deadline = time.monotonic() + 10
        while True:  # the session's recording closes once the lease is gone
            recs = check(client.get("/api/v1/recordings", headers=svc))["items"]
            mine = [r for r in recs if r["user"] == args.user]
            if mine and mine[0]["ended_utc"] or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        if not mine:
            raise SystemExit("no recording of this session")
        url = f"/api/v1/recordings/{mine[0]['id']}.csv"
        with client.stream("GET", url, headers=svc, params={"decimate": args.decimate}) as r:
            r.raise_for_status()
            with open(args.out, "wb") as f:
                for block in r.iter_bytes():
                    f.write(block)
    print(json.dumps({"recording": mine[0]["id"], "csv": args.out, "rows": mine[0]["rows"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
