"""PostgreSQL as a first-class backend: the migrations, the database clock, claims that skip locked rows."""

from __future__ import annotations

import threading

from alembic import command
from sqlalchemy import inspect, select, text

from server.bootstrap import register_scene
from server.core.db import Database, alembic_config, current_revision, head_revision
from server.store import jobs
from server.store.idempotency import IN_FLIGHT, drop_key, reserve_key
from server.store.tables import LABEL_JOB, IdempotencyKey, Job


def test_the_migrations_run_on_postgres_down_and_up(pg_url):
    db = Database(pg_url)
    assert current_revision(db.engine) == head_revision()
    indexes = {i["name"]: i for i in inspect(db.engine).get_indexes("jobs")}
    assert indexes["uq_jobs_open_round"]["unique"]
    command.downgrade(alembic_config(pg_url), "base")
    assert current_revision(db.engine) is None
    command.upgrade(alembic_config(pg_url), "head")
    assert current_revision(db.engine) == head_revision()
    db.dispose()


def _queue(db: Database, n: int) -> None:
    with db.write() as s:
        s.execute(text("DELETE FROM jobs"))
        s.add_all([Job(kind=LABEL_JOB, scene="pg") for _ in range(n)])


def test_lease_times_come_from_the_database_clock(pg_db, tmp_path):
    register_scene(pg_db, "pg", tmp_path, teacher_kind="hloc", map_path=None, arch="posenet")
    _queue(pg_db, 1)
    with pg_db.session() as s:
        with s.begin():
            now = s.scalar(text("SELECT now()"))  # a transaction's now() is its start: the same in both reads
            assert jobs.db_now(s) == now
    with pg_db.session() as s:
        job = jobs.claim(s, LABEL_JOB, "w", lease_s=60)[0]
        assert (job.lease_expires - job.updated_at).total_seconds() == 60


def test_a_claim_skips_rows_another_claimer_holds_instead_of_waiting(pg_db, tmp_path):
    """Without SKIP LOCKED the second claim blocks on job 1's row lock and then comes back empty (checked
    on the old code: it waited for the holder's commit)."""
    register_scene(pg_db, "pg", tmp_path, teacher_kind="hloc", map_path=None, arch="posenet")
    _queue(pg_db, 2)
    with pg_db.session() as holder:
        first = holder.scalar(select(Job.id).order_by(Job.id).limit(1).with_for_update())  # a claimer mid-way
        got: list = []
        thread = threading.Thread(target=lambda: got.append(_claim(pg_db)))
        thread.start()
        thread.join(10)
        blocked = thread.is_alive()
        holder.rollback()
        thread.join(10)
    assert not blocked, "the claim waited for another transaction's row lock"
    assert got and got[0] == [first + 1]


def _claim(db: Database) -> list[int]:
    with db.session() as s:
        return [j.id for j in jobs.claim(s, LABEL_JOB, "w2", lease_s=60)]


def test_many_claimers_take_every_job_exactly_once(pg_db, tmp_path):
    register_scene(pg_db, "pg", tmp_path, teacher_kind="hloc", map_path=None, arch="posenet")
    _queue(pg_db, 300)
    taken: list[int] = []
    lock = threading.Lock()

    def claimer(i: int) -> None:
        while True:
            with pg_db.session() as s:
                ids = [j.id for j in jobs.claim(s, LABEL_JOB, f"w{i}", lease_s=60, limit=4)]
            if not ids:
                return
            with lock:
                taken.extend(ids)

    threads = [threading.Thread(target=claimer, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(taken) == 300 == len(set(taken))


def test_a_key_freed_between_the_conflict_and_the_read_is_reserved_again(pg_db):
    """READ COMMITTED: another host's `drop_key` can commit between the INSERT that met its row and the read
    of that row; the reservation tries again instead of reading a row that is gone."""
    with pg_db.write() as s:
        reserve_key(s, principal="p-race", key="k", owner="other-host:1:cd", lease_s=60, stale_s=300)
    with pg_db.write() as s:
        get = s.get

        def get_after_a_drop(entity, ident):  # the interleaving, made deterministic
            s.get = get
            with pg_db.write() as other:
                drop_key(other, "p-race", "k")
            return get(entity, ident)

        s.get = get_after_a_drop
        assert reserve_key(s, principal="p-race", key="k", owner="host:1:ab", lease_s=6, stale_s=300) is None
    with pg_db.session() as s:
        key = s.get(IdempotencyKey, ("p-race", "k"))
    assert (key.state, key.owner) == (IN_FLIGHT, "host:1:ab")
