"""`server.store.driver_sql`: a Core statement compiled once and run on the DBAPI cursor writes what the
engine would have written, in the session's transaction, and fails as the engine fails (SQLite and
PostgreSQL: `db_url`)."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import bindparam, insert, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import IntegrityError

from server.core.db import Database
from server.store.driver_sql import prepare
from server.store.tables import IdempotencyKey, Job, Scene, utcnow


@pytest.fixture
def db(db_url):
    db = Database(db_url)
    with db.write() as s:
        s.add(Scene(name="s", dataset_dir="d", teacher_kind="hloc", map_path="", arch="posenet"))
    yield db
    db.dispose()


def _insert(dialect_name):
    return (postgresql.insert if dialect_name == "postgresql" else sqlite.insert)(IdempotencyKey.__table__)


def test_an_insert_fills_python_defaults_and_processes_json_and_datetimes(db):
    dialect = db.engine.dialect
    statement = prepare(insert(Job.__table__), dialect, ["kind", "scene", "params"])
    before = utcnow()
    with db.write() as s:
        statement.execute(s, {"kind": "round", "scene": "s", "params": {"n": 3, "names": ["a"]}})
    with db.session() as s:
        job = s.scalars(select(Job)).one()
    assert (job.kind, job.scene, job.params, job.state, job.attempts) == ("round", "s", {"n": 3, "names": ["a"]},
                                                                          "queued", 0)
    assert before <= job.created_at <= utcnow() and job.created_at.tzinfo is not None


def test_an_aware_datetime_is_stored_as_utc_as_by_the_engine(db):
    dialect = db.engine.dialect
    statement = prepare(_insert(dialect.name), dialect, ["principal", "key", "state", "created_at"])
    local = dt.datetime(2026, 12, 24, 12, 0, tzinfo=dt.timezone(dt.timedelta(hours=2)))
    with db.write() as s:
        statement.execute(s, {"principal": "p", "key": "driver", "state": "in_flight", "created_at": local})
        s.execute(insert(IdempotencyKey.__table__).values(principal="p", key="engine", state="in_flight",
                                                           created_at=local))
    with db.session() as s:
        rows = {k.key: k.created_at for k in s.scalars(select(IdempotencyKey))}
    assert rows["driver"] == rows["engine"] == local


def test_on_conflict_do_nothing_returns_the_new_id_then_none(db):
    from server.store.tables import Image

    dialect = db.engine.dialect
    insert_image = (postgresql.insert if dialect.name == "postgresql" else sqlite.insert)(Image.__table__)
    statement = prepare(insert_image.on_conflict_do_nothing(index_elements=["scene", "sha256"])
                        .returning(Image.__table__.c.id), dialect,
                        ["scene", "sha256", "blob_path", "content_type", "bytes", "width", "height"])
    row = {"scene": "s", "sha256": "ab" * 32, "blob_path": "ab/x.jpg", "content_type": "image/jpeg",
           "bytes": 10, "width": 4, "height": 3}
    with db.write() as s:
        first = statement.execute(s, row).row
        again = statement.execute(s, row).row
    assert first is not None and again is None
    with db.session() as s:
        assert s.scalars(select(Image.id)).all() == [first[0]]


def test_an_update_counts_its_rows_and_uses_the_statement_literals(db):
    dialect = db.engine.dialect
    keys = IdempotencyKey.__table__
    with db.write() as s:
        s.execute(insert(keys).values(principal="p", key="k", state="in_flight"))
    answer = prepare(update(keys).where(keys.c.key == bindparam("b_key"), keys.c.state == "in_flight")
                     .values(state="done", status_code=201), dialect, ["b_key", "response"])
    with db.write() as s:
        assert answer.execute(s, {"b_key": "k", "response": {"id": 1}}).rowcount == 1
        assert answer.execute(s, {"b_key": "k", "response": {"id": 2}}).rowcount == 0  # no longer in flight
    with db.session() as s:
        key = s.get(IdempotencyKey, ("p", "k"))
    assert (key.state, key.status_code, key.response) == ("done", 201, {"id": 1})


def test_it_runs_in_the_session_transaction(db):
    statement = prepare(insert(Job.__table__), db.engine.dialect, ["kind", "scene"])
    with pytest.raises(RuntimeError), db.write() as s:
        statement.execute(s, {"kind": "label", "scene": "s"})
        raise RuntimeError("roll back")
    with db.session() as s:
        assert s.scalars(select(Job)).all() == []


def test_a_driver_error_is_raised_as_the_engine_would(db):
    statement = prepare(insert(Job.__table__), db.engine.dialect, ["kind", "scene"])
    with pytest.raises(IntegrityError), db.write() as s:
        statement.execute(s, {"kind": "label", "scene": "no such scene"})  # foreign key to scenes


def test_a_parameter_neither_passed_nor_defaulted_is_refused_when_prepared(db):
    keys = IdempotencyKey.__table__
    with pytest.raises(ValueError, match="b_owner"):
        prepare(update(keys).where(keys.c.owner == bindparam("b_owner")).values(state="done"),
                db.engine.dialect, [])
