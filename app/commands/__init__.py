"""The subcommands of ``mns`` (one module each) and what their parsers share."""

from __future__ import annotations

import argparse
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
    return p
