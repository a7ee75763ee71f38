"""Bad inputs answer 422 with a reason; nothing reaches the live loop."""

from __future__ import annotations

import json

import pytest
from conftest import Api, make_settings, running_app


def _raw(api: Api, user: str, path: str, text: str):
    h = {**api.headers(user), "Content-Type": "application/json"}
    return api.c.post("/api/v1" + path, headers=h, content=text)


@pytest.mark.parametrize(
    "body,words",
    [
        ('{"direction": [NaN, 0, 1]}', "finite"),
        ('{"direction": [Infinity, 0, 1]}', "finite"),
        ('{"direction": [0, 0, 0]}', "zero vector"),
        ('{"direction": [1, 0]}', "direction"),
        ('{"direction": [1, 0, 0, 0]}', "direction"),
        ('{"direction": [1, 0, 0], "magnitude_T": -0.1}', "magnitude_T"),
        ('{"direction": [1, 0, 0], "magnitude_T": 5}', "magnitude_T"),
        ('{"direction": [1, 0, 0], "colour": "red"}', "colour"),
        ('{"direction": "up"}', "direction"),
        ("not json", "JSON"),
    ],
)
def test_field_rejects(shared_api: Api, body: str, words: str) -> None:
    r = _raw(shared_api, "cli", "/field/plan", body)
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["code"] == "invalid" and words.lower() in d["message"].lower(), d


def test_point_outside_the_navigation_sphere_is_a_limit(shared_api: Api) -> None:
    r = shared_api.post("cli", "/field/plan", {"direction": [1, 0, 0], "point_m": [0.3, 0, 0]})
    assert r.status_code == 422 and r.json()["detail"]["code"] == "limit"
    assert "navigation sphere" in r.json()["detail"]["message"]


def test_unreachable_direction_names_the_nearest(shared_api: Api) -> None:
    r = shared_api.post("cli", "/field/plan", {"direction": [0, -1, 0]})
    assert r.status_code == 422
    d = r.json()["detail"]
    assert d["code"] == "unreachable" and d["nearest_feasible_direction"] == [0.0, -0.8, 0.6]


def test_plan_moves_nothing(shared_api: Api) -> None:
    before = shared_api.state()["joints"]
    r = shared_api.post("cli", "/field/plan", {"direction": [0, 1, 1], "magnitude_T": 0.1})
    assert r.status_code == 200 and "goal" in r.json()
    assert shared_api.state()["joints"] == before


@pytest.mark.parametrize(
    "body,code",
    [
        ({"manipulator": "left", "joint": "phi"}, "invalid"),
        ({"manipulator": "left", "joint": "phi", "velocity": 0.1, "delta": 0.1}, "invalid"),
        ({"manipulator": "middle", "joint": "phi", "delta": 0.1}, "invalid"),
        ({"manipulator": "left", "joint": "alpha", "delta": 0.1}, "invalid"),
        ({"manipulator": "left", "joint": "phi", "velocity": 1.0}, "limit"),  # jog max 0.15
        ({"manipulator": "left", "joint": "phi", "delta": 1.5}, "limit"),  # soft +-1.08 rad
    ],
)
def test_jog_rejects(api: Api, body, code) -> None:
    # the lease lapses after 0.5 s without a heartbeat, as it must; on a starved machine
    # (CI once: 36 % steal, the acquire's audit row waiting on the disk) that passed
    # between these two requests. This test is about the jog's checks: take it again
    for _ in range(3):
        assert api.post("svc", "/control/acquire", {}).status_code == 200
        r = api.post("svc", "/jog", body)
        if r.status_code != 409 or r.json()["detail"]["code"] != "lease_required":
            break
    assert r.status_code == 422, r.text
    assert r.json()["detail"]["code"] == code


def test_experiment_options_are_checked(shared_api: Api) -> None:
    bad = [
        {"kind": "step", "joint": "zeta", "amplitude_deg": 3},
        {"kind": "step", "joint": "phi", "amplitude_deg": 3, "amplitude_mm": 2},
        {"kind": "sine", "joint": "phi", "amplitude_deg": 3},
        {
            "kind": "step",
            "joint": "phi",
            "amplitude_deg": 3,
            "config": "fixture",
            "manipulator": "right",
        },
        {"kind": "step", "joint": "phi", "amplitude_deg": 1000},
        {"kind": "step", "joint": "phi", "amplitude": 0.05, "amplitude_deg": 3},
        {"kind": "step", "joint": "phi", "amplitude": 4.0},  # rad: past pi
        {"kind": "step", "joint": "zeta", "amplitude": 0.5},  # m: past 0.3
        # what the run itself refuses is refused before a job is queued, not a failed job
        {"kind": "step", "joint": "phi", "amplitude_deg": 0},
        {"kind": "sine", "joint": "phi", "amplitude_deg": 10, "frequency_hz": 0.001},
        {"kind": "step", "joint": "phi", "amplitude_deg": 3, "duration_s": 1, "move_time_s": 2},
        {"kind": "step", "joint": "phi", "amplitude_deg": 170},  # past the soft limits
        {"kind": "sine", "joint": "phi", "amplitude_deg": 60, "frequency_hz": 5},  # too fast
        # a live run is the suite's, at the servo rate
        {"kind": "step", "joint": "phi", "amplitude_deg": 3, "target": "live", "config": "fixture"},
        {
            "kind": "step",
            "joint": "phi",
            "amplitude_deg": 3,
            "target": "live",
            "sample_rate_hz": 100,
        },
    ]
    before = shared_api.audit(action="/experiments")
    for body in bad:
        r = shared_api.post("svc", "/experiments", body)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["detail"]["code"] == "invalid", (body, r.text)
    rows = shared_api.audit(action="/experiments")
    assert len(rows) >= len(before) + len(bad)
    assert all(row["status"] == 422 for row in rows[: len(bad)]), rows[: len(bad)]


def test_an_experiments_amplitude_may_be_given_in_si() -> None:
    """Review: every machine interface is SI (CONTRACT.md), but the body took only the
    CLI's amplitude_deg and amplitude_mm.  ``amplitude`` (m or rad) runs the same run."""
    import math

    from app.routes.experiments import ExperimentIn

    for joint, si, opt, cli in (("phi", math.radians(3), "--amplitude-deg", 3.0),
                                ("zeta", 0.005, "--amplitude-mm", 5.0)):  # fmt: skip
        body = ExperimentIn(kind="step", joint=joint, amplitude=si)
        argv = body.argv("suite.toml")
        assert math.isclose(float(argv[argv.index(opt) + 1]), cli, rel_tol=1e-12), argv
        same = ExperimentIn(kind="step", joint=joint, **{opt[2:].replace("-", "_"): cli})
        assert math.isclose(same.amplitude_si, si, rel_tol=1e-12)
        assert same.argv("suite.toml")[:5] == argv[:5]


def test_identify_options_are_checked(shared_api: Api) -> None:
    bad = [
        {"experiment": "friction", "joint": "zeta"},  # Sec. III: Theta and Phi only
        {"experiment": "gain", "manipulator": "right"},  # the fixture is the left one
        # the command line's exit 2; it was a 202 and a job that failed (contract review)
        {"experiment": "compliance", "joint": "theta"},
    ]
    for body in bad:
        r = shared_api.post("svc", "/identify", body)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["detail"]["code"] == "invalid", (body, r.text)


def test_a_body_over_the_bound_is_refused_unread(shared_api: Api) -> None:
    """1 MiB at most: a larger body (declared or chunked) is 413 before it is parsed,
    also without a login; the bound is 25 times the largest body a client sends."""
    from app.limits import MAX_BODY_BYTES

    big = b'{"direction": [1, 0, 0], "pad": "' + b"x" * MAX_BODY_BYTES + b'"}'
    h = {"Content-Type": "application/json"}
    for headers in ({}, shared_api.headers("obs")):
        r = shared_api.c.post("/api/v1/ik", headers={**headers, **h}, content=big)
        assert r.status_code == 413, r.text
        d = r.json()["detail"]
        assert d["code"] == "invalid" and str(MAX_BODY_BYTES) in d["message"], d

    def chunks():
        for _ in range(40):
            yield b" " * 32768  # no Content-Length: the bytes are counted as they come

    r = shared_api.c.post("/api/v1/field/plan", headers={**shared_api.headers("cli"), **h},
                          content=chunks())  # fmt: skip
    assert r.status_code == 413, r.text
    row = shared_api.audit(action="/field/plan")[0]
    assert row["status"] == 413  # audited (before the login check: by no name)
    # a body within the bound is read as before
    r = shared_api.post("cli", "/field/plan", {"direction": [0, 1, 0]})
    assert r.status_code == 200, r.text


def test_an_ik_solver_that_does_not_answer_is_a_503(shared_api: Api, monkeypatch) -> None:
    """Review: a solver process that timed out or crashed answered 500 ``failed``, a code
    the route does not declare; it is the server's trouble: 503 with what happened."""
    from app.routes import ik
    from app.routes.jobs import ToolResult

    for res in (ToolResult(-1, None, "timed out after 120 s"), ToolResult(-9, None, "exit -9")):
        monkeypatch.setattr(ik, "run_tool", lambda argv, timeout_s, res=res: res)
        r = shared_api.post("obs", "/ik", {"direction": [0, 1, 0]})
        assert r.status_code == 503, r.text
        assert r.json()["detail"]["code"] == "unavailable", r.text
        assert res.error in r.json()["detail"]["message"], r.text


def test_ik_solves_at_once_are_bounded(shared_api: Api, monkeypatch) -> None:
    from app.routes import ik

    monkeypatch.setitem(ik._running, "ik", ik.MAX_IK_RUNS)  # as if two were running
    r = shared_api.post("obs", "/ik", {"direction": [0, 1, 0]})
    assert r.status_code == 429 and r.json()["detail"]["code"] == "busy", r.text
    monkeypatch.setitem(ik._running, "ik", 0)
    r = shared_api.post("obs", "/ik", {"direction": [0, 1, 0]})
    assert r.status_code == 200, r.text
    assert ik._running["ik"] == 0  # released after the solve


def test_failed_logins_of_made_up_names_are_bounded(monkeypatch) -> None:
    from app.routes import auth

    monkeypatch.setattr(auth, "_failures", {})
    monkeypatch.setattr(auth, "MAX_TRACKED_NAMES", 50)
    for i in range(200):
        auth._count_failure(f"nobody-{i}", 1)
    assert len(auth._failures) == 50
    assert "nobody-199" in auth._failures and "nobody-0" not in auth._failures


def test_validation_errors_do_not_echo_passwords(shared_api: Api) -> None:
    r = shared_api.post("adm", "/users", {"name": "n", "role": "observer", "password": "sekrit1"})
    assert r.status_code == 422
    assert "sekrit1" not in r.text
    assert "sekrit1" not in json.dumps(shared_api.audit())


@pytest.mark.parametrize(
    "body",
    [
        {},
        {"direction": [1, 0, 0], "directions": [[1, 0, 0]]},
        {"direction": [0, 0, 0]},
        {"directions": []},
        {"direction": [1, 0, 0], "current": {"middle": {"zeta": 0.0}}},
        {"direction": [1, 0, 0], "magnitude_T": 0},
    ],
)
def test_ik_rejects_before_running_the_solver(shared_api: Api, body) -> None:
    r = shared_api.post("obs", "/ik", body)
    assert r.status_code == 422, r.text


def test_ik_solves_on_the_servers_own_suite(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Contract review: ``POST /ik`` ran ``mns ik`` on its default configs/suite.toml,
    whatever suite the server was started on (``mns serve --config``, ``MNS_CONFIG``), so
    a script checking a target with /ik before /field/target got another suite's joints
    and field.  A suite whose default strength is 100 mT answers 100 mT."""
    from pathlib import Path

    text = Path("configs/suite.toml").read_text()
    old = "field_magnitude_T = { value = 0.08,"
    assert old in text
    cfg = tmp_path / "suite100.toml"
    cfg.write_text(text.replace(old, "field_magnitude_T = { value = 0.10,"))
    with running_app(make_settings(tmp_path / "data", config=cfg)) as a:
        r = a.post("obs", "/ik", {"direction": [1, 0, 0]})
    assert r.status_code == 200, r.text
    res = r.json()
    assert res["success"] is True, res
    assert abs(sum(b * b for b in res["field_T"]) ** 0.5 - 0.10) < 1e-3, res["field_T"]


def test_ik_an_unreachable_target_is_answered_with_its_reason(shared_api: Api) -> None:
    """``mns ik`` exits 1 for a target it cannot reach and still prints its answer: the
    REST answer is that answer (CONTRACT.md: "report, don't raise"), not a 500."""
    r = shared_api.post("obs", "/ik", {"direction": [1, 0, 0], "magnitude_T": 0.2})
    assert r.status_code == 200, r.text
    res = r.json()
    assert res["success"] is False and res["reason"], res
    assert res["nearest_feasible_direction"] is None or len(res["nearest_feasible_direction"]) == 3
    r = shared_api.post("obs", "/ik", {"directions": [[0, 1, 0], [1, 0, 0]], "magnitude_T": 0.2})
    assert r.status_code == 200, r.text
    assert len(r.json()["results"]) == 2


def test_the_web_side_caps_the_field_as_the_solver_does() -> None:
    from app.routes import field
    from twin import ik

    assert field.MAX_FIELD_T == ik.MAX_FIELD_T


def test_an_unexpected_error_is_json_500_and_completes_its_audit_row(
    shared_api: Api, monkeypatch, caplog
) -> None:
    """Review: an exception no handler knew was Starlette's plain-text 500 and left the
    command's write-ahead row ``pending``; now 500 ``internal`` in the usual shape, the
    traceback in the log, and the row completed with the outcome not known."""
    import logging

    from conftest import ORIGIN
    from fastapi.testclient import TestClient

    from app import auth

    def broken(*a, **kw):
        raise RuntimeError("a bug in the route")

    c = TestClient(shared_api.app, base_url=ORIGIN, raise_server_exceptions=False)
    h = shared_api.headers("adm")
    monkeypatch.setattr(auth, "add_user", broken)
    body = {"name": "newcomer", "role": "observer", "password": "a-long-password"}
    with caplog.at_level(logging.ERROR, logger="mns.server"):
        r = c.post("/api/v1/users", headers=h, json=body)
    assert r.status_code == 500, r.text
    assert r.headers["content-type"].startswith("application/json")
    d = r.json()["detail"]
    assert d["code"] == "internal" and "RuntimeError" in d["message"], d
    assert d["outcome_unknown"] is True  # the row was begun: it may have been executed
    assert "a bug in the route" not in r.text  # the details are the log's
    logged = [rec for rec in caplog.records if rec.name == "mns.server"]
    assert logged and logged[0].exc_info and "POST /api/v1/users" in logged[0].getMessage()
    row = shared_api.audit(action="/users")[0]
    assert row["status"] == 500 and row["result"].startswith("outcome unknown"), row  # not 0
    assert str(row["id"]) == r.headers.get("X-Audit-Id")
    # a read that fails: the same answer, no row (reads are not audited)
    monkeypatch.setattr(auth, "list_users", broken)
    r = c.get("/api/v1/users", headers=h)
    assert r.status_code == 500 and r.json()["detail"]["code"] == "internal", r.text
    assert "outcome_unknown" not in r.json()["detail"]


def test_identify_load_degree_zero_is_refused_as_the_command_line_does(
    shared_api: Api, capsys
) -> None:
    """Review: the route took ``load_degree: 0`` (its bounds were -1..8), answered 202,
    and the job then failed on the command line's rule (-1, or 1..8)."""
    from app.cli import main

    r = shared_api.post("svc", "/identify", {"experiment": "friction", "load_degree": 0})
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["code"] == "invalid" and "load_degree" in d["message"], d
    assert "-1" in d["message"] and "1..8" in d["message"], d
    assert main(["identify", "friction", "--load-degree", "0"]) == 2  # the same rule
    assert "--load-degree must be -1 or 1..8" in capsys.readouterr().err
    from app.routes.experiments import IdentifyIn

    for ok in (-1, 1, 8, None):  # what the command line takes is still taken
        assert IdentifyIn(experiment="friction", load_degree=ok).load_degree == ok


def test_finished_jobs_are_forgotten_after_a_while_and_past_a_count() -> None:
    """Review: finished jobs (their results tens of MB for a long sine at the servo rate)
    were kept for the life of the web process."""
    import time as _time

    from app.routes.jobs import KEEP_MAX, KEEP_S, JobManager

    jm = JobManager(timeout_s=1.0)
    try:
        running = jm.track("experiment", "svc")
        done = [jm.track("experiment", "svc") for _ in range(KEEP_MAX + 5)]
        for j in done:
            j.status = "done"
        now = _time.monotonic()
        jm.purge(now)
        assert running.id in jm.jobs
        assert sum(j.id in jm.jobs for j in done) == KEEP_MAX  # the oldest past the count
        assert all(j.id in jm.jobs for j in done[-KEEP_MAX:])
        jm.purge(now + KEEP_S + 1.0)
        assert not any(j.id in jm.jobs for j in done)  # and every one after KEEP_S
        assert jm.get(running.id) is running  # a running job is never forgotten
    finally:
        jm.close()


def test_a_host_that_is_not_the_servers_is_refused_but_a_stop_is_not(api: Api) -> None:
    """DNS rebinding: a page's own name pointed at 127.0.0.1 names itself in Host; the
    server answers only to its own names (app/hosts.py), a STOP whatever the Host (its
    own server: the STOP latches)."""
    shared_api = api
    c = shared_api.c
    r = c.post(
        "/api/v1/auth/token",
        data={"username": "cli", "password": "x"},
        headers={"Host": "evil.example:8000"},
    )
    assert r.status_code == 400 and r.json()["detail"]["code"] == "invalid", r.text
    assert "evil.example" in r.json()["detail"]["message"]
    for host in ("127.0.0.1:8000", "localhost", "[::1]:8000", "testserver"):
        ok = c.get("/api/v1/health", headers={"Host": host})
        assert ok.status_code == 200, (host, ok.text)
    stop = c.post("/api/v1/stop", headers={**shared_api.headers("obs"), "Host": "evil.example"})
    assert stop.status_code == 200, stop.text
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect):
        with c.websocket_connect("/api/v1/telemetry", headers={"Host": "evil.example"}) as ws:
            ws.receive_text()


def test_the_hosts_answered_follow_the_bind_and_the_settings(tmp_path) -> None:
    from app.hosts import _name, allowed_hosts
    from app.settings import Settings

    def hosts(**kw):  # type: ignore[no-untyped-def]
        # every field given: an MNS_ALLOWED_HOSTS of the environment is not the test's
        kw = {"allowed_hosts": [], "allowed_origins": [], **kw}
        return allowed_hosts(Settings(secret_key="k", data_dir=tmp_path, **kw))

    assert hosts() == {"127.0.0.1", "localhost", "::1"}
    assert hosts(host="10.0.0.5") == {"127.0.0.1", "localhost", "::1", "10.0.0.5"}
    # another loopback address bound is answered to (it was refused, logins included)
    assert "127.0.0.2" in hosts(host="127.0.0.2")
    assert "::ffff:127.0.0.1" in hosts(host="::ffff:127.0.0.1")
    # an entry with a port, or a final dot, names the host
    assert {"console.ward", "mns.local"} <= hosts(allowed_hosts=["Console.Ward:8443", "mns.local."])
    assert hosts(host="0.0.0.0") is None  # cannot know its names: said at mns serve
    assert "console.ward" in hosts(host="0.0.0.0", allowed_hosts=["Console.Ward"])
    assert hosts(allowed_hosts=["*"]) is None
    assert "scene.local" in hosts(allowed_origins=["https://scene.local:8443"])
    assert _name("[::1]:8000") == "::1" and _name("LocalHost:80") == "localhost"
    assert _name("::1") == "::1"


def test_identify_loaded_applies_to_stiction_from_a_recording_only(shared_api: Api) -> None:
    """As the command line's --loaded: a twin run knows whether its piston was vented."""
    for body in (
        {"experiment": "stiction", "loaded": True},
        {"experiment": "friction", "from_recording": "x", "loaded": False},
    ):
        r = shared_api.post("svc", "/identify", body)
        assert r.status_code == 422, r.text
        assert "loaded applies to stiction from_recording only" in r.text
