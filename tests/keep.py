"""Helpers shared by the test trees (tests/app, tests/browser)."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def keep_sending(send: Callable[[], object], period_s: float = 0.1) -> Iterator[None]:
    """``send()`` every ``period_s`` on a thread of its own while the block runs (a lease's
    heartbeats: the block may wait longer than the 0.5 s lease on a slow machine); what
    it raises (a request error) does not end it.  The first is sent before the block
    starts, not a period (or a thread's slow start on a loaded machine) into it."""
    done = threading.Event()

    def one() -> None:
        with contextlib.suppress(Exception):
            send()

    def run() -> None:
        while not done.wait(period_s):
            one()

    one()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        yield
    finally:
        done.set()
        t.join(5)
