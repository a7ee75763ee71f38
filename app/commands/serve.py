"""``mns serve``: the console and REST API on the live twin (uvicorn)."""

from __future__ import annotations

import argparse
import secrets
import socket
import sqlite3
import sys
from pathlib import Path

from servo.sources import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the console and REST API on the simulated twin",
        description="Run the console and REST API. Data (users, audit, recordings) lives "
        "under $MNS_DATA_DIR (default ~/.local/share/mns).",
    )
    p.add_argument("--config", type=Path, help="suite TOML (default configs/suite.toml)")
    p.add_argument(
        "--host",
        default=None,
        help="address to bind (default 127.0.0.1; anything else serves the LAN without TLS)",
    )
    p.add_argument("--port", type=int, default=None, help="TCP port (default 8000)")
    p.set_defaults(func=run)


def _demo_users(db) -> list[tuple[str, str, str]]:
    from app import auth

    made = []
    for role in auth.ROLES:
        pw = secrets.token_urlsafe(12)
        auth.add_user(db, role, role, pw)
        made.append((role, role, pw))
    return made


def _can_listen(host: str, port: int) -> None:
    """Bind and close a socket as uvicorn will, so a name that does not resolve or a port in
    use is one line naming it (exit 2) before the worker and the scene start, not a log."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise ConfigError(f"--host {host}: the name does not resolve ({exc.strerror})") from exc
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            raise ConfigError(f"cannot listen on {host} port {port}: {exc.strerror}") from exc


def _check_plant(spec: str, twin: str) -> None:
    """A ``module:factory`` plant (MNS_PLANT) whose factory cannot be found: one line,
    exit 2, before the worker starts (the factory itself runs in the worker only: it may
    open a connection to the drives)."""
    from app.settings import Settings
    from servo.plant import BOUNDARY, EMBEDDED, load_factory

    if spec == EMBEDDED:
        return
    if twin != Settings.model_fields["twin"].default:
        raise ConfigError(f"MNS_PLANT {spec}: the live twin's (MNS_TWIN twin.live:LiveTwin) only")
    if spec == BOUNDARY:
        return
    try:
        load_factory(spec)
    except ValueError as exc:
        raise ConfigError(f"MNS_PLANT: {exc}") from exc


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from app.limits import MAX_BODY_BYTES
    from app.main import create_app
    from app.settings import Settings, check_host
    from twin.config import load_suite

    overrides: dict = {}
    if args.config is not None:
        overrides["config"] = args.config
    if args.host is not None:
        try:
            overrides["host"] = check_host(args.host)
        except ValueError as exc:
            raise ConfigError(f"--host: {exc}") from exc
    if args.port is not None:
        if not 0 < args.port < 65536:
            raise ConfigError(f"--port must be in 1..65535; got {args.port}")
        overrides["port"] = args.port
    settings = Settings(**overrides)
    if not settings.config_path().is_file():
        raise ConfigError(f"--config {settings.config_path()}: no such file")
    load_suite(settings.config_path())  # exit 2 with the reason before anything starts
    _check_plant(settings.plant, settings.twin)
    _can_listen(settings.host, settings.port)  # before demo users are made and shown
    if settings.scene and settings.scene_isolated and settings.scene_port:
        for other, name in ((settings.port, "the console's own port"),
                            (settings.viser_port, "MNS_VISER_PORT, viser's own")):  # fmt: skip
            if settings.scene_port == other:
                raise ConfigError(
                    f"MNS_SCENE_PORT {settings.scene_port} is {name}; the 3D scene's origin "
                    "needs another (or 0 for any free one)"
                )
        _can_listen(settings.host, settings.scene_port)
    # (viser's loopback port is not checked: viser takes the next free one if it is busy)
    settings.ensure_data_dir()

    from app import auth
    from app.commands import open_database

    db = open_database(settings.db_path)  # a file that is not a database: exit 2, named
    try:
        empty = auth.count_users(db) == 0
        if empty and not settings.loopback_only:
            # demo users with their passwords on stderr (a journal, under systemd) are for
            # a start on this machine only (security review 2026-12-21)
            db.close()
            raise ConfigError(
                f"no users yet, and serving on {settings.host}: create them first (mns user "
                "add NAME --role admin); demo users are made on a loopback start only"
            )
        made = _demo_users(db) if empty else None
    except sqlite3.Error as exc:
        db.close()
        raise ConfigError(f"{str(settings.db_path)!r}: the user database failed ({exc})") from exc
    if made:
        print(
            "No users yet: created demo users (shown once; change with mns user add):",
            file=sys.stderr,
        )
        for name, role, pw in made:
            print(f"  {name:10s} role {role:10s} password {pw}", file=sys.stderr)
    db.close()
    if not settings.loopback_only:
        print(
            f"WARNING: serving on {settings.host}, reachable from the network, over plain "
            "HTTP: passwords and tokens travel unencrypted. Put a TLS proxy in front and set "
            "MNS_COOKIE_SECURE=1. The 3D scene is served on a second port (MNS_SCENE_PORT, "
            "default any free one: fix it to open it in a firewall or a proxy, or set "
            "MNS_SCENE_ISOLATED=0 to serve it on the console's port).",
            file=sys.stderr,
        )
    from app.hosts import allowed_hosts  # noqa: PLC0415

    answered = allowed_hosts(settings)
    if answered is None:
        print(
            "WARNING: any Host header is answered (every address bound, or "
            'MNS_ALLOWED_HOSTS=["*"]): set MNS_ALLOWED_HOSTS to the names and addresses '
            "the console is reached by, so a web page cannot reach it through a name of "
            "its own (DNS rebinding).",
            file=sys.stderr,
        )
    elif not settings.loopback_only:
        # reached by a name, the console answers 400 unless the name is listed
        print(
            f"mns: answering to the hosts {', '.join(sorted(answered))} (a name the "
            "console is reached by goes in MNS_ALLOWED_HOSTS)",
            file=sys.stderr,
        )
    shown = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    url = f"http://{shown}:{settings.port}"
    print(
        f"mns: console at {url}/  (API docs {url}/docs; data in {settings.data_dir})",
        file=sys.stderr,
    )
    print(
        "mns: log in with a user above or one made by `mns user add NAME --role ROLE`; "
        f"scripts: POST {url}/api/v1/auth/token",
        file=sys.stderr,
    )
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level="info",
        ws_max_size=MAX_BODY_BYTES,  # a client's frames are heartbeats and commands
        # the client is the socket's peer unless a proxy is named: uvicorn believes the
        # X-Forwarded-For of 127.0.0.1 by default, and a local process could then name a
        # new address every five wrong passwords (review 2026-12-21: the lockout bypassed)
        proxy_headers=bool(settings.forwarded_allow_ips),
        forwarded_allow_ips=settings.forwarded_allow_ips or None,
    )
    return 0
