"""app/db.py: reads never wait for a write nor for another thread's read; the writes of
the web process run in order on one thread; readers of ended threads are closed."""

from __future__ import annotations

import asyncio
import threading
import time

from app.db import Database


def test_a_read_does_not_wait_for_a_write_held_on_a_slow_disk(tmp_path) -> None:
    db = Database(tmp_path / "mns.db")
    db.execute("INSERT INTO vectors (name, direction) VALUES ('a', '[1,0,0]')")
    db.hold_writes(1.5)  # the writing connection is held, as by a write stuck in fsync
    t0 = time.monotonic()
    rows = db.query("SELECT name FROM vectors")
    assert time.monotonic() - t0 < 0.5
    assert rows == [{"name": "a"}]  # committed rows are seen
    t0 = time.monotonic()
    db.execute("INSERT INTO vectors (name, direction) VALUES ('b', '[0,1,0]')")
    assert time.monotonic() - t0 > 1.0  # the write did wait
    assert len(db.query("SELECT name FROM vectors")) == 2
    db.close()


def test_each_thread_reads_on_its_own_connection_and_ended_ones_are_closed(tmp_path) -> None:
    db = Database(tmp_path / "mns.db")
    for _ in range(5):
        t = threading.Thread(target=db.query, args=("SELECT 1",))
        t.start()
        t.join()
    db.query("SELECT 1")  # this thread's reader prunes the ended threads' ones
    assert len(db._readers) <= 2  # this thread's, and at most the last ended one's
    assert threading.current_thread() in db._readers
    db.close()
    assert db._readers == {}


def test_the_writes_run_in_order_on_one_thread(tmp_path) -> None:
    db = Database(tmp_path / "mns.db")
    names: list[str] = []

    def write(k: int) -> None:
        names.append(threading.current_thread().name)
        db.execute("INSERT INTO vectors (name, direction) VALUES (?, '[1,0,0]')", (f"v{k:02d}",))

    async def main() -> None:
        await asyncio.gather(*(db.run(write, k) for k in range(20)))

    asyncio.run(main())
    assert len(set(names)) == 1 and names[0].startswith("mns-db-write")
    rows = db.query("SELECT rowid, name FROM vectors ORDER BY rowid")
    assert [r["name"] for r in rows] == [f"v{k:02d}" for k in range(20)]
    db.close()
