"""The upload's rows (`server.store.images.create_upload` and `idempotency.reserve_key` run prebuilt Core
statements, not the ORM) read back through the ORM whole, with every default and type the ORM would have
written: on SQLite and on PostgreSQL."""

from __future__ import annotations

import datetime as dt

from server.bootstrap import register_scene
from server.core.db import Database
from server.store.idempotency import ANSWERED, IN_FLIGHT, IdempotentRequest, reserve_key
from server.store.images import StoredBlob, create_keyed_upload, create_upload
from server.store.tables import LABEL_JOB, PENDING, QUEUED, IdempotencyKey, Image, Job
from shared.schemas import ImageMetadata

BLOB = StoredBlob(sha256="ab" * 32, blob_path="ab/ab/" + "ab" * 32 + ".jpg", content_type="image/jpeg",
                  size=1234, width=320, height=240)
META = ImageMetadata.model_validate({"client_id": "phone-1", "captured_at": "2026-12-22T10:00:00.250+00:00",
                                     "intrinsics": {"width": 320, "height": 240, "fx": 300.0, "fy": 300.0,
                                                    "cx": 160.0, "cy": 120.0}})


def _db(db_url, tmp_path) -> Database:
    db = Database(db_url)
    register_scene(db, "lab", tmp_path, teacher_kind="hloc", map_path=None, arch="posenet")
    return db


def test_a_keyed_upload_reads_back_whole_through_the_orm(db_url, tmp_path):
    db = _db(db_url, tmp_path)
    before = dt.datetime.now(dt.UTC)
    with db.write() as s:
        assert reserve_key(s, principal="p1", key="k1", owner="host:1:ab", lease_s=6, stale_s=300) is None
    with db.write() as s:
        answer = create_upload(s, "lab", BLOB, META, IdempotentRequest("p1", "k1", "f" * 64, "host:1:ab"))
    with db.session() as s:
        image, job, key = s.get(Image, answer.id), s.query(Job).one(), s.get(IdempotencyKey, ("p1", "k1"))
    assert (image.scene, image.sha256, image.blob_path, image.bytes, image.width, image.height) == \
        ("lab", BLOB.sha256, BLOB.blob_path, 1234, 320, 240)
    assert image.client_id == "phone-1" and image.status == PENDING and image.round_id is None
    assert image.meta == META.model_dump(mode="json", exclude_none=True)
    assert before <= image.created_at <= dt.datetime.now(dt.UTC)  # an aware UTC datetime, as the ORM's
    assert (job.kind, job.scene, job.image_id, job.state, job.attempts, job.params, job.owner) == \
        (LABEL_JOB, "lab", answer.id, QUEUED, 0, {}, None)
    assert job.created_at.tzinfo is not None and job.updated_at.tzinfo is not None
    assert (key.state, key.status_code, key.fingerprint, key.owner) == (ANSWERED, 201, "f" * 64, "host:1:ab")
    assert key.response == answer.model_dump() and key.beat_at.tzinfo is not None
    db.dispose()


def test_the_same_bytes_again_are_a_duplicate_with_the_first_ones_id(db_url, tmp_path):
    db = _db(db_url, tmp_path)
    with db.write() as s:
        first = create_upload(s, "lab", BLOB, META)
    with db.write() as s:
        again = create_upload(s, "lab", BLOB, ImageMetadata())
    assert (again.id, again.duplicate, first.duplicate) == (first.id, True, False)
    with db.session() as s:
        assert s.query(Job).count() == 1
    db.dispose()


def test_a_reserved_key_has_no_answer_yet(db_url, tmp_path):
    db = _db(db_url, tmp_path)
    with db.write() as s:
        reserve_key(s, principal="p1", key="k2", owner="host:1:ab", lease_s=6, stale_s=300)
    with db.session() as s:
        key = s.get(IdempotencyKey, ("p1", "k2"))
    assert (key.state, key.response, key.fingerprint, key.status_code) == ("in_flight", None, None, None)
    assert key.created_at.tzinfo is not None
    db.dispose()


def test_a_key_reserved_with_its_row_is_answered_in_the_same_transaction(db_url, tmp_path):
    db = _db(db_url, tmp_path)
    with db.write() as s:
        answer = create_keyed_upload(s, "lab", BLOB, META, IdempotentRequest("p1", "k3", "f" * 64, "host:1:ab"),
                                     lease_s=6, stale_s=300)
    with db.session() as s:
        key, image = s.get(IdempotencyKey, ("p1", "k3")), s.get(Image, answer.id)
    assert (key.state, key.status_code, key.fingerprint, key.owner) == (ANSWERED, 201, "f" * 64, "host:1:ab")
    assert key.response == answer.model_dump() and image.sha256 == BLOB.sha256
    db.dispose()


def test_a_keyed_upload_whose_key_has_a_row_records_nothing_and_returns_the_row(db_url, tmp_path):
    db = _db(db_url, tmp_path)
    other = StoredBlob(sha256="cd" * 32, blob_path="cd/cd/" + "cd" * 32 + ".jpg", content_type="image/jpeg",
                       size=99, width=320, height=240)
    with db.write() as s:
        reserve_key(s, principal="p1", key="held", owner="host:2:cd", lease_s=6, stale_s=300)
        first = create_keyed_upload(s, "lab", BLOB, META, IdempotentRequest("p1", "done", "f" * 64, "host:1:ab"),
                                    lease_s=6, stale_s=300)
    with db.write() as s:
        held = create_keyed_upload(s, "lab", other, META, IdempotentRequest("p1", "held", "e" * 64, "host:1:ab"),
                                   lease_s=6, stale_s=300)
        done = create_keyed_upload(s, "lab", other, META, IdempotentRequest("p1", "done", "e" * 64, "host:1:ab"),
                                   lease_s=6, stale_s=300)
    assert isinstance(held, IdempotencyKey) and (held.state, held.owner) == (IN_FLIGHT, "host:2:cd")
    assert isinstance(done, IdempotencyKey) and (done.state, done.fingerprint) == (ANSWERED, "f" * 64)
    assert done.response == first.model_dump()
    with db.session() as s:
        assert [i.sha256 for i in s.query(Image)] == [BLOB.sha256] and s.query(Job).count() == 1
    db.dispose()


