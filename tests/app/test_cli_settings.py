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
        ([], {"MNS_PLANT": "drives"}, "MNS_PLANT='drives'"),
        (
            [],
            {"MNS_PLANT": "no_such_mod:connect"},
            "MNS_PLANT: plant 'no_such_mod:connect' cannot be loaded",
        ),
        (
            [],
            {"MNS_PLANT": "servo.plant:EMBEDDED"},
            "MNS_PLANT: plant 'servo.plant:EMBEDDED': not a factory",
        ),
        (
            [],
            {"MNS_PLANT": "boundary", "MNS_TWIN": "fake_twin:FakeTwin"},
            "MNS_PLANT boundary: the live twin's (MNS_TWIN twin.live:LiveTwin) only",
        ),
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


def _mns(monkeypatch, capsys, data_dir: Path, *argv: str, stdin: str = "") -> tuple[int, str, str]:
    """``mns ARGV`` in this process with ``MNS_DATA_DIR=data_dir``: (exit, stdout, stderr)."""
    import io

    from app.cli import main

    monkeypatch.setenv("MNS_DATA_DIR", str(data_dir))
    monkeypatch.setattr(sys, "stdin", io.StringIO(stdin))
    capsys.readouterr()
    try:
        rc = main(list(argv))
    except SystemExit as exc:  # argparse
        rc = int(exc.code or 0)
    out = capsys.readouterr()
    return rc, out.out, out.err


USER_COMMANDS = [
    ("user", "list"),
    ("user", "list", "--json"),
    ("user", "passwd", "nurse"),
    ("user", "add", "nurse", "--role", "observer"),
]


@pytest.mark.parametrize("argv", USER_COMMANDS, ids=lambda a: " ".join(a[1:]))
def test_user_commands_under_a_file_exit_2_naming_the_data_dir(
    tmp_path, monkeypatch, capsys, argv
) -> None:
    """Review: ``MNS_DATA_DIR=/etc/passwd/x mns user list`` was a NotADirectoryError
    traceback (exit 1)."""
    (tmp_path / "a-file").write_text("not a directory\n")
    data = tmp_path / "a-file" / "x"
    rc, out, err = _mns(monkeypatch, capsys, data, *argv, stdin="a-long-password\n")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and out == "", (rc, out, err)
    assert f"MNS_DATA_DIR {str(data)!r}" in lines[0], lines
    assert "not a directory" in lines[0].lower(), lines
    assert "Traceback" not in err


@pytest.mark.parametrize("argv", USER_COMMANDS, ids=lambda a: " ".join(a[1:]))
def test_user_commands_on_a_file_that_is_no_database_exit_2_naming_it(
    tmp_path, monkeypatch, capsys, argv
) -> None:
    """Review: an ``mns.db`` that is not a database was a sqlite3.DatabaseError traceback."""
    data = tmp_path / "data"
    data.mkdir()
    (data / "mns.db").write_bytes(b"this is not an SQLite database, just some text\n" * 50)
    rc, out, err = _mns(monkeypatch, capsys, data, *argv, stdin="a-long-password\n")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and out == "", (rc, out, err)
    assert str(data / "mns.db") in lines[0] and "not a database" in lines[0], lines


def test_serve_on_a_file_that_is_no_database_exits_2_naming_it(tmp_path) -> None:
    import socket

    data = tmp_path / "data"
    data.mkdir()
    (data / "mns.db").write_bytes(b"this is not an SQLite database, just some text\n" * 50)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    p = _serve(tmp_path, "--port", port, env={"MNS_SCENE": "0"})
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert str(data / "mns.db") in lines[0] and "not a database" in lines[0], lines


@pytest.mark.parametrize(
    "argv", [("user", "list"), ("user", "passwd", "nurse")], ids=["list", "passwd"]
)
def test_user_list_and_passwd_make_no_data_dir(tmp_path, monkeypatch, capsys, argv) -> None:
    """Only ``user add`` and ``serve`` make the data directory: ``user list`` made it
    (and an empty mns.db in it) for a mistyped MNS_DATA_DIR and said nothing."""
    data = tmp_path / "typo" / "data"
    rc, out, err = _mns(monkeypatch, capsys, data, *argv, stdin="a-long-password\n")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and out == "", (rc, out, err)
    assert f"MNS_DATA_DIR {str(data)!r}: does not exist" in lines[0], lines
    assert not (tmp_path / "typo").exists()
    # a data dir with no database yet: no users, and none made
    data.mkdir(parents=True)
    rc, out, err = _mns(monkeypatch, capsys, data, *argv, stdin="a-long-password\n")
    if argv[1] == "list":
        assert rc == 0 and out == "" and err == "", (rc, out, err)
    else:
        assert rc == 2 and f"no users in {data}" in err, (rc, err)
    assert not (data / "mns.db").exists()


def test_user_add_of_a_taken_name_and_passwd_of_an_unknown_one_exit_2(
    tmp_path, monkeypatch, capsys
) -> None:
    """CONTRACT.md: a bad argument exits 2 (one line), a failed run 1; a name that is
    taken (add) or unknown (passwd) is a wrong argument."""
    data = tmp_path / "data"
    pw = "a-long-password\n"
    assert _mns(monkeypatch, capsys, data, "user", "add", "nurse", "--role", "observer",
                stdin=pw)[0] == 0  # fmt: skip
    rc, out, err = _mns(monkeypatch, capsys, data, "user", "add", "nurse", "--role", "admin",
                        stdin=pw)  # fmt: skip
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "'nurse' exists" in err, (rc, err)
    rc, out, err = _mns(monkeypatch, capsys, data, "user", "passwd", "nobody", stdin=pw)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "no user 'nobody'" in err, (rc, err)
    rc, out, err = _mns(monkeypatch, capsys, data, "user", "list", "--json")
    assert rc == 0 and '"name": "nurse", "role": "observer"' in out, (rc, out, err)


def test_serve_on_the_network_with_no_users_makes_none_and_says_so(tmp_path) -> None:
    """Demo users with their passwords on stderr (a journal, under systemd) are for a start
    on this machine: on a LAN bind with no users the server does not start."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = str(s.getsockname()[1])
    p = _serve(tmp_path, "--host", "0.0.0.0", "--port", free, env={"MNS_SCENE": "0"})
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2, p.stderr
    assert "no users yet, and serving on 0.0.0.0: create them first" in lines[-1], p.stderr
    assert "password" not in p.stderr.replace("passwords", "")


def test_an_existing_data_dir_open_to_others_is_made_private(tmp_path) -> None:
    from app.settings import Settings

    d = tmp_path / "data"
    d.mkdir(mode=0o755)
    d.chmod(0o755)
    Settings(secret_key="k", data_dir=d).ensure_data_dir()
    assert d.stat().st_mode & 0o777 == 0o700
