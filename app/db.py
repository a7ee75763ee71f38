"""SQLite storage under ``$MNS_DATA_DIR``: users, audit, saved vectors, recordings index.

WAL journal, ``synchronous=FULL``: a commit is on disk before :func:`Database.execute`
returns, so a row appended before an answer survives a SIGKILL right after it.  One
writing connection per process, guarded by a lock (FastAPI runs sync code in a thread
pool), and one reading connection with a lock of its own for :meth:`Database.read`: in
WAL a reader never waits for a writer, so the login check that every request (STOP
included) makes on the event loop never waits behind an audit row's fsync on a slow
disk.

Fault injection (``MNS_FAULT_INJECTION=1`` servers only, docs/reliability.md): with
``fail_audit_writes`` set, every write to the ``audit`` table raises
``sqlite3.OperationalError`` as a failing disk would; the other tables keep working so
the test isolates the audit path.
"""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterable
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
            self.path, check_same_thread=False, isolation_level=None, timeout=5.0
        )
        self._rconn.row_factory = sqlite3.Row
        self._rconn.execute("PRAGMA query_only=ON")

    def execute(self, sql: str, params: Iterable[Any] = ()) -> sqlite3.Cursor:
        """Run one statement in autocommit mode (durable when it returns)."""
        if self.fail_audit_writes and _writes_audit(sql):
            raise sqlite3.OperationalError("disk I/O error (injected audit write failure)")
        with self._lock:
            return self._conn.execute(sql, tuple(params))

    def query(self, sql: str, params: Iterable[Any] = ()) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._conn.execute(sql, tuple(params)).fetchall()
        return [dict(r) for r in rows]

    def read(self, sql: str, params: Iterable[Any] = ()) -> list[dict[str, Any]]:
        """A read on the reading connection: it does not wait for a write in progress."""
        with self._rlock:
            rows = self._rconn.execute(sql, tuple(params)).fetchall()
        return [dict(r) for r in rows]

    def close(self) -> None:
        with self._rlock:
            self._rconn.close()
        with self._lock:
            self._conn.close()
