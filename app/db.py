"""SQLite storage under ``$MNS_DATA_DIR``: users, audit, saved vectors, recordings index.

WAL journal, ``synchronous=FULL``: a commit is on disk before :func:`Database.execute`
returns, so a row appended before an answer survives a SIGKILL right after it.  One
writing connection per process, guarded by a lock (FastAPI runs sync code in a thread
pool), and one reading connection with a lock of its own for :meth:`Database.query`: in
WAL a reader never waits for a writer, so the login check that every request (STOP
included) makes on the event loop never waits behind an audit row's fsync on a slow
disk.

Fault injection (``MNS_FAULT_INJECTION=1`` servers only, docs/reliability.md): with
``fail_audit_writes`` set, every write to the ``audit`` table raises
``sqlite3.OperationalError`` as a failing disk would; the other tables keep working so
the test isolates the audit path.  ``hold_writes(seconds)`` holds the writing
connection as a write stuck on a slow disk would.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS users (
    name TEXT PRIMARY KEY,
    role TEXT NOT NULL CHECK (role IN ('observer', 'clinician', 'service', 'admin')),
    password_hash TEXT NOT NULL,
    created_utc TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time_utc TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    user TEXT,
    role TEXT,
    action TEXT NOT NULL,
    params TEXT NOT NULL DEFAULT '{}',
    status INTEGER NOT NULL,
    result TEXT NOT NULL,
    sim_time_s REAL
);
CREATE TABLE IF NOT EXISTS vectors (
    name TEXT PRIMARY KEY,
    direction TEXT NOT NULL,
    magnitude_T REAL,
    created_by TEXT,
    created_utc TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE TABLE IF NOT EXISTS recordings (
    id TEXT PRIMARY KEY,
    user TEXT,
    started_utc TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    ended_utc TEXT,
    start_time_s REAL,
    columns TEXT NOT NULL,
    path TEXT NOT NULL
);
"""


def _writes_audit(sql: str) -> bool:
    head = sql.lstrip().upper()
    return head.startswith(("INSERT", "UPDATE", "DELETE")) and " AUDIT" in head


class Database:
    """A process's connection to ``mns.db``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        #: fault injection: writes to the audit table fail (see the module docstring)
        self.fail_audit_writes = False
        self._conn = sqlite3.connect(
            self.path, check_same_thread=False, isolation_level=None, timeout=30.0
        )
        self._conn.row_factory = sqlite3.Row
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute("PRAGMA synchronous=FULL")
        self._conn.execute("PRAGMA foreign_keys=ON")
        self._conn.execute("PRAGMA busy_timeout=30000")
        with self._lock:
            self._conn.executescript(SCHEMA)
        self._rlock = threading.Lock()
        self._rconn = sqlite3.connect(
            self.path, check_same_thread=False, isolation_level=None, timeout=0.5
        )
        self._rconn.row_factory = sqlite3.Row
        self._rconn.execute("PRAGMA query_only=ON")
        mode = self._rconn.execute("PRAGMA journal_mode").fetchone()[0]
        if str(mode).lower() != "wal":  # then a read can wait for a write
            logging.getLogger("mns.storage").warning(
                "%s: journal mode %s, not WAL: reads may wait behind writes", self.path, mode
            )
        #: the web process's database writes run here, not in the event loop's shared
        #: thread pool: a disk that hangs holds up these threads only (:meth:`run`)
        self.writes = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mns-db-write")

    def execute(self, sql: str, params: Iterable[Any] = ()) -> sqlite3.Cursor:
        """Run one statement in autocommit mode (durable when it returns)."""
        if self.fail_audit_writes and _writes_audit(sql):
            raise sqlite3.OperationalError("disk I/O error (injected audit write failure)")
        with self._lock:
            return self._conn.execute(sql, tuple(params))

    def hold_writes(self, seconds: float) -> None:
        """Fault injection: the writing connection is held for ``seconds``, as a write
        stuck in fsync on a slow disk holds it; returns once it is held."""
        held = threading.Event()

        def hold() -> None:
            with self._lock:
                held.set()
                time.sleep(seconds)

        threading.Thread(target=hold, name="mns-slow-disk", daemon=True).start()
        held.wait(5.0)

    def query(self, sql: str, params: Iterable[Any] = ()) -> list[dict[str, Any]]:
        """A read, on the reading connection: it does not wait for a write in progress
        (and cannot write: ``query_only``)."""
        with self._rlock:
            rows = self._rconn.execute(sql, tuple(params)).fetchall()
        return [dict(r) for r in rows]

    async def run(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        """``fn(*args, **kw)`` on the database's writing threads, awaited."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.writes, functools.partial(fn, *args, **kw))

    def close(self) -> None:
        self.writes.shutdown(wait=True)  # what was queued is written
        with self._rlock:
            self._rconn.close()
        with self._lock:
            self._conn.close()
