"""``mns user add NAME --role ROLE``: the password is read from stdin."""

from __future__ import annotations

import argparse
import getpass
import json
import sys

from servo.sources import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("user", help="manage console users", description="Manage console users.")
    s = p.add_subparsers(dest="user_command", required=True, parser_class=type(p))
    a = s.add_parser(
        "add",
        help="add a user; the password is read from stdin",
        description="Add a user to $MNS_DATA_DIR/mns.db; the password is read from stdin "
        "(first line; prompted without echo on a terminal).",
    )
    a.add_argument("name")
    a.add_argument("--role", required=True, choices=("observer", "clinician", "service", "admin"))
    a.add_argument("--json", action="store_true", help="print one JSON object")
    a.set_defaults(func=add)
    ls = s.add_parser("list", help="list the users")
    ls.add_argument("--json", action="store_true", help="print one JSON object")
    ls.set_defaults(func=list_)


def add(args: argparse.Namespace) -> int:
    from app import auth
    from app.db import Database
    from app.settings import Settings

    if sys.stdin.isatty():
        password = getpass.getpass(f"password for {args.name}: ")
    else:
        password = sys.stdin.readline().rstrip("\r\n")
    try:
        auth.check_name(args.name)
        auth.check_password(password)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    settings = Settings()
    settings.ensure_data_dir()
    db = Database(settings.db_path)
    try:
        auth.add_user(db, args.name, args.role, password)
    except ValueError as exc:
        print(f"mns user add: error: {exc}", file=sys.stderr)
        return 1
    finally:
        db.close()
    if args.json:
        print(
            json.dumps({"name": args.name, "role": args.role, "data_dir": str(settings.data_dir)})
        )
    else:
        print(f"added {args.name} ({args.role}) in {settings.db_path}", file=sys.stderr)
    return 0


def list_(args: argparse.Namespace) -> int:
    from app import auth
    from app.db import Database
    from app.settings import Settings

    settings = Settings()
    db = Database(settings.db_path)
    users = auth.list_users(db)
    db.close()
    if args.json:
        print(json.dumps({"users": users}))
    else:
        for u in users:
            print(f"{u['name']:20s} {u['role']}")
    return 0
