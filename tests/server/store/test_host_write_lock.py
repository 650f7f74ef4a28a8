"""SQLite writers of one host queue on a blocking flock (`server.core.db.HostWriteLock`) instead of
SQLite's sleeping busy handler; the flock only orders, SQLite's lock still excludes."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

from sqlalchemy import text

from server.core.db import Database, HostWriteLock, sqlite_file

TRY_LOCK = """
import fcntl, sys
with open(sys.argv[1], "a") as f:
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        sys.exit(3)
"""


def other_process_can_lock(path) -> bool:
    done = subprocess.run([sys.executable, "-c", TRY_LOCK, str(path)], capture_output=True, text=True)
    assert done.returncode in (0, 3), done.stderr
    return done.returncode == 0


def test_a_write_holds_the_host_lock_until_it_has_committed(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'condo.db'}")
    lock_file = tmp_path / "condo.db.lock"
    with db.write() as s:
        s.execute(text("CREATE TABLE t (x INTEGER)"))
        assert not other_process_can_lock(lock_file)  # another process's writer would wait here
    assert other_process_can_lock(lock_file)
    with db.session() as s:  # committed before the lock was let go
        assert s.execute(text("SELECT count(*) FROM t")).scalar() == 0
    db.dispose()


def test_reads_do_not_take_the_host_lock(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'condo.db'}")
    with db.session() as s:
        s.execute(text("SELECT 1"))
        assert other_process_can_lock(tmp_path / "condo.db.lock")
    db.dispose()


def test_a_thread_waits_for_another_threads_write_on_the_lock_not_in_sqlites_busy_handler(tmp_path):
    """With a 50 ms busy timeout, a second writer that met SQLite's lock would fail with "database is
    locked" while the first holds its transaction for 1 s; queued on the host lock it waits and lands."""
    db = Database(f"sqlite:///{tmp_path / 'condo.db'}", {"busy_timeout_ms": 50})
    with db.write() as s:
        s.execute(text("CREATE TABLE t (who TEXT)"))
    second_tries, errors = threading.Event(), []

    def second():
        second_tries.set()
        try:
            with db.write() as s:
                s.execute(text("INSERT INTO t VALUES ('second')"))
        except Exception as e:  # without the host lock: OperationalError, database is locked
            errors.append(e)

    with db.write() as s:
        s.execute(text("INSERT INTO t VALUES ('first')"))
        thread = threading.Thread(target=second)
        thread.start()
        second_tries.wait(5)
        time.sleep(1.0)  # hold the write lock 20x the busy timeout while the other thread tries
    thread.join(10)
    assert errors == []
    with db.session() as s:
        assert s.execute(text("SELECT who FROM t ORDER BY rowid")).scalars().all() == ["first", "second"]
    db.dispose()


def test_the_lock_is_reentrant_within_a_thread(tmp_path):
    lock = HostWriteLock(tmp_path / "x.lock")
    with lock, lock:
        assert not other_process_can_lock(tmp_path / "x.lock")
    assert other_process_can_lock(tmp_path / "x.lock")
    lock.close()


def test_only_a_sqlite_file_has_a_host_lock():
    assert sqlite_file("sqlite:////srv/condo/condo.db") == Path("/srv/condo/condo.db")
    assert sqlite_file("sqlite://") is None and sqlite_file("sqlite:///:memory:") is None
    assert sqlite_file("postgresql+psycopg://condo@db/condo") is None  # row locks there, no host lock
