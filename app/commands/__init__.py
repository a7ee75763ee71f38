"""The subcommands of ``mns`` (one module each) and what their parsers share."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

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
