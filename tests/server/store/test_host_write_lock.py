"""SQLite writers of one host queue on a blocking flock (`server.core.db.HostWriteLock`) instead of
SQLite's sleeping busy handler; the flock only orders, SQLite's lock still excludes."""

from __future__ import annotations

import subprocess
import sys
import threading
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


def test_threads_of_one_process_take_turns_and_every_write_lands(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'condo.db'}")
    with db.write() as s:
        s.execute(text("CREATE TABLE counter (n INTEGER)"))
        s.execute(text("INSERT INTO counter VALUES (0)"))

    def bump():
        for _ in range(25):
            with db.write() as s:  # read-modify-write: a lost update would show in the total
                n = s.execute(text("SELECT n FROM counter")).scalar()
                s.execute(text("UPDATE counter SET n = :n"), {"n": n + 1})

    threads = [threading.Thread(target=bump) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    with db.session() as s:
        assert s.execute(text("SELECT n FROM counter")).scalar() == 100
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
