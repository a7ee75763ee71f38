"""The ``mns`` command line (CONTRACT.md).

Each subcommand lives in :mod:`app.commands` as a module with ``register(subparsers)``;
this module only assembles them.  Exit codes: 0 success, 1 a failed run, 2 bad arguments
or a bad configuration (one line on stderr naming what was wrong).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Any, NoReturn

from servo.sources import ConfigError

COMMANDS = ("serve", "user", "experiment", "identify", "ik", "bench")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mns", description="Magnetic navigation suite: console and digital twin")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"app.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"app.commands.{name}":
                raise
            continue
        mod.register(sub)
    return parser


def _settings_error(exc: Any) -> str:
    """A settings ValidationError in one line: the variables and what was wrong."""
    parts = []
    for e in exc.errors():
        name = "MNS_" + "_".join(str(x) for x in e.get("loc", ())).upper()
        parts.append(f"{name}={e.get('input')!r}: {e.get('msg')}")
    return "; ".join(parts) or str(exc).splitlines()[0]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from pydantic import ValidationError  # noqa: PLC0415

    try:
        rc = args.func(args)
    except ConfigError as exc:
        print(f"mns: error: {exc}", file=sys.stderr)
        return 2
    except ValidationError as exc:  # the settings: an MNS_* variable (app.settings)
        print(f"mns: error: {_settings_error(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
