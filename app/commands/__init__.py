"""The subcommands of ``mns`` (one module each) and what their parsers share."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

#: what ``--plot`` may write (matplotlib's raster and vector formats that need nothing more)
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def plot_path(text: str) -> Path:
    """``--plot FILE``: checked before the run, so a run is not lost to its file name."""
    p = Path(text)
    if p.suffix.lower() not in PLOT_SUFFIXES:
        raise argparse.ArgumentTypeError(
            f"{text!r}: the plot is written as {', '.join(PLOT_SUFFIXES)} (from its name)"
        )
    return output_path(text)


def output_path(text: str) -> Path:
    """A file the command writes after its run (``--plot``, ``--fragment``,
    ``--save-csv``): its directory must exist and be writable before the run starts."""
    p = Path(text)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, not a file")
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: the directory {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{text!r}: the directory {str(parent)!r} is not writable")
    return p


def data_dir_problem(data_dir: Path) -> str | None:
    """Why ``data_dir`` cannot be read as the data directory (does not exist, is not a
    directory), or None: for the commands that read it and must not make it."""
    if data_dir.is_dir():
        return None
    if data_dir.exists():
        return "not a directory"
    for up in data_dir.parents:
        if up.exists():
            if not up.is_dir():
                return f"does not exist ({str(up)!r} is not a directory)"
            break
    return "does not exist (mns user add or mns serve makes it)"


def open_database(path: Path) -> Any:
    """The data directory's ``mns.db`` (an :class:`app.db.Database`); a file that is not
    one, or that cannot be opened, raises ConfigError naming it (exit 2, one line)."""
    import sqlite3

    from app.db import Database
    from servo.sources import ConfigError

    try:
        return Database(path)
    except (sqlite3.Error, OSError) as exc:
        raise ConfigError(f"{str(path)!r}: cannot be used as the user database ({exc})") from exc
