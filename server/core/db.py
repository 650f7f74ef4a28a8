"""Database engine, sessions, row locks and the schema-version check.

SQLite (the default) is opened in WAL mode with a busy timeout and ``synchronous=FULL``: a write the API
acknowledged survives a power cut. Transactions that read then write use ``BEGIN IMMEDIATE``
(`Database.write`), so on SQLite two writers never race on a snapshot; plain reads use a deferred ``BEGIN``.
Writers of one SQLite file on one host also queue on a blocking ``flock`` (`HostWriteLock`) before BEGIN:
SQLite's own busy handler polls with sleeps of up to 100 ms, which cost several server processes most of
their throughput; the kernel wakes the next writer as soon as the lock is released. The flock only
orders; SQLite's lock stays what makes a write exclusive (docs/input.md, "Fourth pass").

PostgreSQL (READ COMMITTED) has no database-wide write lock, and `Database.write` does not pretend to take
one: it is an ordinary transaction. Every read-modify-write therefore names the lock that makes it safe on
both backends: a row lock on the scene (`lock_scene`, ``SELECT ... FOR UPDATE``; a no-op inside SQLite's
``BEGIN IMMEDIATE``, which already holds the only lock), a conditional UPDATE, ``FOR UPDATE SKIP LOCKED``
for claims, or a unique index (docs/server.md, "Concurrency", lists them per operation).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import logging
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, select
from sqlalchemy.orm import Session, sessionmaker

logger = logging.getLogger(__name__)

default_conf = {
    "busy_timeout_ms": 30_000,  # a writer waits this long for the lock before failing
}


class DatabaseNotAtHead(RuntimeError):
    """The database schema is older (or newer) than this code: run `condo db upgrade`."""


def make_engine(url: str, conf: dict | None = None) -> Engine:
    conf = {**default_conf, **(conf or {})}
    if not url.startswith("sqlite"):
        return create_engine(url, pool_pre_ping=True)
    if (file := sqlite_file(url)) is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, connect_args={"timeout": conf["busy_timeout_ms"] / 1000,
                                              "check_same_thread": False})

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        # let SQLAlchemy, not the sqlite3 module, decide where transactions begin
        dbapi_conn.isolation_level = None
        cursor = dbapi_conn.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA busy_timeout={int(conf['busy_timeout_ms'])}")
        cursor.execute("PRAGMA synchronous=FULL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn):
        immediate = conn.get_execution_options().get("sqlite_immediate", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

    return engine


class HostWriteLock:
    """Writers of one SQLite file take turns on this host: an exclusive ``flock`` on ``<file>.lock``, held
    from before BEGIN IMMEDIATE until after COMMIT. Blocking, so a waiting writer wakes the moment the
    previous one is done, where SQLite's busy handler would sleep 1, 2, 5, ... 100 ms between tries. A
    flock belongs to an open file, so the threads of one process first take a thread lock (reentrant: a
    nested write then meets SQLite's lock and its busy timeout, as without this). Writers that do not
    take it (another host on a network file system, a sqlite3 shell) are still excluded by SQLite."""

    def __init__(self, path: Path):
        self.path = path
        self._thread_lock = threading.RLock()
        self._fd: int | None = None
        self._pid = 0
        self._depth = 0

    def __enter__(self) -> HostWriteLock:
        self._thread_lock.acquire()
        try:
            if self._depth == 0:
                if self._fd is None or self._pid != os.getpid():  # not an fd inherited across fork
                    self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
                    self._pid = os.getpid()
                fcntl.flock(self._fd, fcntl.LOCK_EX)
            self._depth += 1
        except BaseException:
            self._thread_lock.release()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._depth -= 1
        try:
            if self._depth == 0 and self._fd is not None:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            self._thread_lock.release()

    def close(self) -> None:
        if self._fd is not None and self._pid == os.getpid():
            os.close(self._fd)
        self._fd = None


def sqlite_file(url: str) -> Path | None:
    """The database file of a SQLite URL (None for PostgreSQL and in-memory SQLite)."""
    if not url.startswith("sqlite") or "///" not in url:
        return None
    path = url.split("///", 1)[1].split("?", 1)[0]
    return Path(path) if path and path != ":memory:" else None


class Database:
    """An engine plus two session factories: reads (deferred) and read-modify-writes (immediate)."""

    def __init__(self, url: str, conf: dict | None = None):
        self.url = url
        self.engine = make_engine(url, conf)
        file = sqlite_file(url)
        self._host_lock = HostWriteLock(file.with_name(file.name + ".lock")) if file else contextlib.nullcontext()
        self._read = sessionmaker(self.engine, expire_on_commit=False)
        self._write = sessionmaker(self.engine.execution_options(sqlite_immediate=True),
                                   expire_on_commit=False)

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session for reads; commit explicitly if you write a single independent row."""
        with self._read() as s:
            yield s

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A read-modify-write transaction; commits on exit. SQLite: it holds the database's write lock from
        its first statement. PostgreSQL: a plain READ COMMITTED transaction, so the caller takes the row
        lock its operation needs (`lock_scene`, ``FOR UPDATE``). SQLite writers of this host queue on
        `HostWriteLock` first."""
        with self._host_lock, self._write() as s, s.begin():
            yield s

    def dispose(self) -> None:
        self.engine.dispose()
        if isinstance(self._host_lock, HostWriteLock):
            self._host_lock.close()


def is_postgres(session: Session) -> bool:
    return session.get_bind().dialect.name == "postgresql"


def lock_scene(session: Session, name: str):
    """The scene row, locked until the transaction ends (``SELECT ... FOR UPDATE``; None if there is none).

    The one lock of every per-scene read-modify-write (queue or freeze a round, allocate a version, move
    the alias): two transactions on one scene take turns, on different scenes they do not wait. Inside
    SQLite's ``BEGIN IMMEDIATE`` the clause is not rendered: the transaction already excludes every writer.
    """
    from server.store.tables import Scene

    return session.scalar(select(Scene).where(Scene.name == name).with_for_update()
                          .execution_options(populate_existing=True))


# --- migrations ----------------------------------------------------------------------------------

def migrations_dir() -> Path:
    """The Alembic script directory, from a source checkout or an installed package."""
    import importlib.util

    spec = importlib.util.find_spec("migrations")
    if spec is not None and spec.submodule_search_locations:
        for loc in spec.submodule_search_locations:
            if (Path(loc) / "env.py").is_file():
                return Path(loc)
    here = Path(__file__).resolve().parents[2] / "migrations"
    if (here / "env.py").is_file():
        return here
    raise FileNotFoundError("cannot find the migrations/ directory (is the package installed whole?)")


def alembic_config(url: str):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(migrations_dir()))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def upgrade(url: str, revision: str = "head") -> None:
    from alembic import command

    make_engine(url).dispose()  # creates the parent directory of a SQLite file
    command.upgrade(alembic_config(url), revision)


@functools.cache
def head_revision() -> str:
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()


def current_revision(engine: Engine) -> str | None:
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def check_at_head(engine: Engine) -> None:
    """Refuse to run on a schema this code was not written for."""
    current, head = current_revision(engine), head_revision()
    if current != head:
        raise DatabaseNotAtHead(
            f"database {engine.url.render_as_string(hide_password=True)} is at revision {current or 'none'}, "
            f"this code needs {head}: run `condo db upgrade`")
