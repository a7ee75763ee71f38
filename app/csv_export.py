"""``python -m app.csv_export DIR DECIMATE``: a recording's CSV on stdout.

The console's web process streams this child's output (``GET /recordings/{id}.csv``)
instead of formatting the CSV itself: ``numpy.savetxt`` is a Python loop, 0.2 s of it per
20 000 rows, and in the web process it held the GIL against the event loop, so that a
request of ten short steps (a STOP among them) took 54 ms instead of 2.5 ms while one
download ran, 95 ms while two did (measured, docs/reliability.md).  Here it holds only
its own.  Exit 0 also when the reader goes away (a download cancelled).
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

from app.recordings import iter_csv


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2 or not args[1].isdigit() or int(args[1]) < 1:
        print("usage: python -m app.csv_export DIR DECIMATE (an integer >= 1)", file=sys.stderr)
        return 2
    out = sys.stdout.buffer
    try:
        for chunk in iter_csv(Path(args[0]), int(args[1])):
            out.write(chunk)
        out.flush()
    except BrokenPipeError:
        # the download was cancelled: nothing more to say, and no flush at exit either
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
