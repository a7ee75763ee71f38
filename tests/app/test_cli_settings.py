"""``mns`` with a bad ``MNS_*`` setting or data directory: exit 2 with one line naming
the variable and what was wrong, never a traceback (CONTRACT.md, the command line)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "env,needle",
    [
        ({"MNS_PORT": "abc"}, "MNS_PORT='abc'"),
        ({"MNS_TOKEN_EXPIRE_S": "-1"}, "MNS_TOKEN_EXPIRE_S='-1'"),
        ({"MNS_STATE_RATE_HZ": "5"}, "MNS_STATE_RATE_HZ='5'"),
        ({"MNS_DATA_DIR": ""}, "MNS_DATA_DIR='': Value error, must not be empty"),
        ({"MNS_DATA_DIR": "/proc/mns-nowhere"}, "MNS_DATA_DIR '/proc/mns-nowhere': cannot make it"),
    ],
)
def test_a_bad_setting_exits_2_with_one_line(tmp_path, env, needle) -> None:
    full = {**os.environ, "MNS_DATA_DIR": str(tmp_path / "data"), **env}
    p = subprocess.run(
        [sys.executable, "-m", "app.cli", "user", "add", "zed", "--role", "observer"],
        input="a-long-enough-Passw0rd\n", capture_output=True, text=True, cwd=REPO, env=full,
        timeout=120,
    )  # fmt: skip
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and needle in lines[0], p.stderr
    assert not (REPO / "mns.db").exists()


def _serve(tmp_path: Path, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    full = {**os.environ, "MNS_DATA_DIR": str(tmp_path / "data"), **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "serve", *args],
        capture_output=True, text=True, cwd=REPO, env=full, timeout=120,
    )  # fmt: skip


@pytest.mark.parametrize(
    "args,env,needle",
    [
        (["--host", "256.1.1.1"], None, "--host: not an IP address: '256.1.1.1'"),
        (["--host", "bad host"], None, "--host: not an IP address nor a host name: 'bad host'"),
        (["--host", "1:2:3"], None, "--host: not an IP address: '1:2:3'"),
        (["--port", "0"], None, "--port must be in 1..65535; got 0"),
        ([], {"MNS_HOST": "999.0.0.1"}, "MNS_HOST='999.0.0.1'"),
        ([], {"MNS_PORT": "70000"}, "MNS_PORT='70000'"),
    ],
)
def test_serve_with_a_bad_address_exits_2_with_one_line(tmp_path, args, env, needle) -> None:
    p = _serve(tmp_path, *args, env=env)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and needle in lines[0], p.stderr
    assert not (tmp_path / "data").exists()  # refused before anything is made


def test_serve_on_a_port_in_use_says_so_before_it_starts(tmp_path) -> None:
    import socket

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        p = _serve(tmp_path, "--port", str(port), env={"MNS_SCENE": "0"})
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert lines[0] == f"mns: error: cannot listen on 127.0.0.1 port {port}: Address already in use"
    assert not (tmp_path / "data").exists()  # no demo users made whose passwords were shown


def test_serve_names_a_scene_port_it_cannot_have(tmp_path) -> None:
    """The scene's own origin (MNS_SCENE_PORT) is checked like the console's port."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = str(s.getsockname()[1])
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        busy = held.getsockname()[1]
        p = _serve(tmp_path, "--port", free, env={"MNS_SCENE_PORT": str(busy)})
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert lines[0] == f"mns: error: cannot listen on 127.0.0.1 port {busy}: Address already in use"
    p = _serve(tmp_path, "--port", free, env={"MNS_SCENE_PORT": free})
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert f"MNS_SCENE_PORT {free} is the console's own port" in lines[0]
    assert not (tmp_path / "data").exists()


@pytest.mark.parametrize(
    "host,bound,loopback",
    [
        ("127.0.0.1", "127.0.0.1", True),
        ("127.0.0.2", "127.0.0.2", True),
        ("localhost", "localhost", True),
        ("LOCALHOST.", "LOCALHOST.", True),
        ("[::1]", "::1", True),
        ("::ffff:127.0.0.1", "::ffff:127.0.0.1", True),
        ("0.0.0.0", "0.0.0.0", False),
        ("::", "::", False),
        ("my_host", "my_host", False),
        ("Console.Example.ORG.", "Console.Example.ORG.", False),
    ],
)
def test_hosts_that_are_addresses_bind_as_given(host, bound, loopback) -> None:
    from app.settings import check_host, is_loopback

    assert check_host(host) == bound
    assert is_loopback(bound) is loopback


@pytest.mark.parametrize("host", ["[1.2.3.4]", "[::1", "256.1.1.1", "1.2.3", "a..b", "-a", ""])
def test_hosts_that_are_not_addresses_are_refused(host) -> None:
    from app.settings import check_host

    with pytest.raises(ValueError, match="not an IP address"):
        check_host(host)
