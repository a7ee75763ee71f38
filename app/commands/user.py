"""``mns user add NAME --role ROLE``, ``mns user passwd NAME``, ``mns user list``: a
password is read from stdin."""

from __future__ import annotations

import argparse
import getpass
import json
import sqlite3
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
    pw = s.add_parser(
        "passwd",
        help="set a user's password (ends every login of the user); read from stdin",
        description="Set a user's password in $MNS_DATA_DIR/mns.db; the password is read from "
        "stdin (first line; prompted without echo on a terminal). Every login the user has "
        "ends, on a running server too: a lease it holds lapses.",
    )
    pw.add_argument("name")
    pw.add_argument("--json", action="store_true", help="print one JSON object")
    pw.set_defaults(func=passwd)
    ls = s.add_parser("list", help="list the users")
    ls.add_argument("--json", action="store_true", help="print one JSON object")
    ls.set_defaults(func=list_)


def _read_password(name: str) -> str:
    """The password from stdin (exit 2 for a bad name or password)."""
    from app import auth

    if sys.stdin.isatty():
        password = getpass.getpass(f"password for {name}: ")
    else:
        password = sys.stdin.readline().rstrip("\r\n")
    try:
        auth.check_name(name)
        auth.check_password(password)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    return password


def _data_dir(settings, create: bool):
    """The data directory: made by ``user add`` (as by ``serve``), only read by ``passwd``
    and ``list`` (a missing or wrong one is named: exit 2)."""
    from app.commands import data_dir_problem

    if create:
        return settings.ensure_data_dir()
    problem = data_dir_problem(settings.data_dir)
    if problem is not None:
        raise ConfigError(f"MNS_DATA_DIR {str(settings.data_dir)!r}: {problem}")
    return settings.data_dir


def _db_error(settings, exc: Exception) -> ConfigError:
    return ConfigError(f"{str(settings.db_path)!r}: the user database failed ({exc})")


def add(args: argparse.Namespace) -> int:
    from app import auth
    from app.commands import open_database
    from app.settings import Settings

    password = _read_password(args.name)
    settings = Settings()
    _data_dir(settings, create=True)
    db = open_database(settings.db_path)
    try:
        auth.add_user(db, args.name, args.role, password)
    except ValueError as exc:  # the name is taken: a wrong argument (exit 2)
        print(f"mns user add: error: {exc}", file=sys.stderr)
        return 2
    except sqlite3.Error as exc:
        raise _db_error(settings, exc) from exc
    finally:
        db.close()
    if args.json:
        print(
            json.dumps({"name": args.name, "role": args.role, "data_dir": str(settings.data_dir)})
        )
    else:
        print(f"added {args.name} ({args.role}) in {settings.db_path}", file=sys.stderr)
    return 0


def passwd(args: argparse.Namespace) -> int:
    from app import auth
    from app.commands import open_database
    from app.settings import Settings

    password = _read_password(args.name)
    settings = Settings()
    _data_dir(settings, create=False)
    if not settings.db_path.exists():
        print(f"mns user passwd: error: no users in {settings.data_dir}", file=sys.stderr)
        return 2
    db = open_database(settings.db_path)
    try:
        found = auth.set_password(db, args.name, password)
    except sqlite3.Error as exc:
        raise _db_error(settings, exc) from exc
    finally:
        db.close()
    if not found:  # a wrong argument (exit 2)
        print(f"mns user passwd: error: no user {args.name!r}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"name": args.name, "logins_ended": True}))
    else:
        print(f"password of {args.name} set; every login of theirs ended", file=sys.stderr)
    return 0


def list_(args: argparse.Namespace) -> int:
    from app import auth
    from app.commands import open_database
    from app.settings import Settings

    settings = Settings()
    _data_dir(settings, create=False)
    users: list = []
    if settings.db_path.exists():  # (a data dir without one has no users; none is made)
        db = open_database(settings.db_path)
        try:
            users = auth.list_users(db)
        except sqlite3.Error as exc:
            raise _db_error(settings, exc) from exc
        finally:
            db.close()
    if args.json:
        print(json.dumps({"users": users}))
    else:
        for u in users:
            print(f"{u['name']:20s} {u['role']}")
    return 0
