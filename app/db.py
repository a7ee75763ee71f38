"""SQLite storage under ``$MNS_DATA_DIR``: users, audit, saved vectors, recordings index.

WAL journal, ``synchronous=FULL``: a commit is on disk before :func:`Database.execute`
returns, so a row appended before an answer survives a SIGKILL right after it.  One
writing connection per process, guarded by a lock (FastAPI runs sync code in a thread
pool), and one reading connection per thread for :meth:`Database.query`: in
WAL a reader never waits for a writer, so the login check that every request (STOP
included) makes never waits behind an audit row's fsync on a slow disk.  The web
process's login checks read on two threads of their own (:meth:`Database.read`, with a
bounded wait), never on the event loop nor behind the long reads (audit searches,
recording lists: Starlette's thread pool): a read stuck on a disk holds up requests,
never the event loop, and a STOP never more than 0.05 s.

Fault injection (``MNS_FAULT_INJECTION=1`` servers only, docs/reliability.md): with
``fail_audit_writes`` set, every write to the ``audit`` table raises
``sqlite3.OperationalError`` as a failing disk would; the other tables keep working so
the test isolates the audit path.  ``hold_writes(seconds)`` holds the writing
connection as a write stuck on a slow disk would; ``hold_reads(seconds)`` makes every
read wait as on a disk whose reads hang.
"""

from __future__ import annotations

import asyncio
import contextlib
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
    created_utc TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    -- a random value each token carries: a new one (a password change, the name given
    -- to a new user) ends every login made before it (app/auth.py)
    login_gen TEXT NOT NULL DEFAULT ''
);
-- logins ended before their tokens expire (a logout), kept until those tokens could
-- no longer be used even for a STOP (their expiry plus the STOP grace)
CREATE TABLE IF NOT EXISTS ended_logins (
    sid TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    until_unix REAL NOT NULL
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
CREATE INDEX IF NOT EXISTS audit_user ON audit (user);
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
            self._migrate()
        # reads: one query-only connection per thread (created on first use), so a long
        # read in a thread pool (an audit search) never holds up a login check
        self._local = threading.local()
        self._readers: dict[threading.Thread, sqlite3.Connection] = {}
        self._readers_lock = threading.Lock()
        mode = self._reader().execute("PRAGMA journal_mode").fetchone()[0]
        if str(mode).lower() != "wal":  # then a read can wait for a write
            logging.getLogger("mns.storage").warning(
                "%s: journal mode %s, not WAL: reads may wait behind writes", self.path, mode
            )
        #: the web process's database writes run on this one thread (in order), not on
        #: the event loop nor in its shared thread pool: a disk that hangs holds up this
        #: thread only (:meth:`run`)
        self.writes = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mns-db-write")
        #: the login checks' reads (:meth:`read`): point queries only, so that no long
        #: read (those run in Starlette's thread pool) queues a heartbeat's check
        self.reads = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mns-db-login")
        #: fault injection: reads wait until this time (monotonic; :meth:`hold_reads`)
        self._reads_held_until = 0.0

    def _migrate(self) -> None:
        """Columns added since a database was created (``CREATE TABLE IF NOT EXISTS``
        leaves an existing table as it was)."""
        cols = {r[1] for r in self._conn.execute("PRAGMA table_info(users)")}
        if "login_gen" not in cols:
            try:  # the logins made before it carry no generation: '' matches them
                self._conn.execute(
                    "ALTER TABLE users ADD COLUMN login_gen TEXT NOT NULL DEFAULT ''"
                )
            except sqlite3.OperationalError as exc:  # another process added it first
                if "duplicate column" not in str(exc):
                    raise

    def _reader(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            # busy only in WAL's rare cases (recovery); then a read fails fast, and a
            # failed login check still lets a signed STOP through (app/deps.py)
            conn = sqlite3.connect(
                self.path, check_same_thread=False, isolation_level=None, timeout=0.1
            )  # used by this thread only; closed by another once this one has ended
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA query_only=ON")
            self._local.conn = conn
            with self._readers_lock:
                ended = [t for t in self._readers if not t.is_alive()]  # pool threads end
                for t in ended:
                    with contextlib.suppress(sqlite3.Error):
                        self._readers.pop(t).close()
                self._readers[threading.current_thread()] = conn
        return conn

    def execute(self, sql: str, params: Iterable[Any] = ()) -> sqlite3.Cursor:
        """Run one statement in autocommit mode (durable when it returns)."""
        if self.fail_audit_writes and _writes_audit(sql):
            raise sqlite3.OperationalError("disk I/O error (injected audit write failure)")
        with self._lock:
            return self._conn.execute(sql, tuple(params))

    def hold_writes(self, seconds: float, wait: bool = True) -> None:
        """Fault injection: the writing connection is held for ``seconds``, as a write
        stuck in fsync on a slow disk holds it; returns once it is held (at once if not
        ``wait``: the live loop's thread must not wait for the lock)."""
        held = threading.Event()

        def hold() -> None:
            with self._lock:
                held.set()
                time.sleep(seconds)

        threading.Thread(target=hold, name="mns-slow-disk", daemon=True).start()
        if wait:
            held.wait(5.0)

    def query(self, sql: str, params: Iterable[Any] = ()) -> list[dict[str, Any]]:
        """A read, on this thread's reading connection: it waits for no write in
        progress and no other thread's read (and cannot write: ``query_only``)."""
        held = self._reads_held_until - time.monotonic()
        if held > 0.0:  # fault injection: a disk whose reads hang
            time.sleep(held)
        rows = self._reader().execute(sql, tuple(params)).fetchall()
        return [dict(r) for r in rows]

    async def run(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        """``fn(*args, **kw)`` on the database's writing thread, awaited (in order)."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.writes, functools.partial(fn, *args, **kw))

    async def read(self, fn: Callable[..., Any], *args: Any, wait_s: float | None = None) -> Any:
        """``fn(*args)``, a short read (a login check's), on a reading thread of its own,
        awaited; with ``wait_s``, at most that long, then :class:`TimeoutError` (a read
        that had not started is dropped, one that had finishes in its thread).  A closed
        database raises ``sqlite3.OperationalError``, as a failing one would."""
        loop = asyncio.get_running_loop()
        try:
            fut = loop.run_in_executor(self.reads, functools.partial(fn, *args))
        except RuntimeError as exc:  # shut down: after close()
            raise sqlite3.OperationalError("the database is closed") from exc
        try:
            return await (fut if wait_s is None else asyncio.wait_for(fut, wait_s))
        except asyncio.CancelledError:
            task = asyncio.current_task()
            if task is not None and task.cancelling():
                raise  # this request was cancelled
            # the read was, by close(): not this request's doing
            raise sqlite3.OperationalError("the database is closed") from None

    def hold_reads(self, seconds: float) -> None:
        """Fault injection: every read started in the next ``seconds`` waits until then."""
        self._reads_held_until = time.monotonic() + seconds

    def close(self) -> None:
        """Write what was queued, then close (call it off the event loop: the queue may
        wait for the disk)."""
        # reads not started are dropped; a running one is waited for (as the writes are:
        # close waits for the disk), so no connection is closed under a read
        self.reads.shutdown(wait=True, cancel_futures=True)
        self.writes.shutdown(wait=True)
        with self._readers_lock:
            readers, self._readers = self._readers, {}
        for conn in readers.values():
            with contextlib.suppress(sqlite3.Error):
                conn.close()
        with self._lock:
            self._conn.close()
