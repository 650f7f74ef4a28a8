"""Deleting a blob that another row may share (docs/input.md, "Deleting a shared blob"): blobs are
content-addressed, so the same bytes uploaded to two scenes are one file. Eviction in one scene and the
orphan sweep must never take the bytes of a row that commits in another, whatever the interleaving.
Real SQLite, real files; the interleavings are the ones a concurrent writer can produce."""

from __future__ import annotations

import hashlib
import os
import sqlite3
import time

import cv2
import numpy as np
import pytest
from sqlalchemy import select

from server.core.config import Settings
from server.core.db import Database, upgrade
from server.store import gc, pool
from server.store.blobs import TOMBSTONE, delete_unless_referenced, ensure_blob, put_blob, tombstone_of
from server.store.images import StoredBlob, create_upload
from server.store.objects import LocalStore
from server.store.tables import EVICTED, Image, Scene
from shared.schemas import ImageMetadata


@pytest.fixture
def settings(tmp_path) -> Settings:
    s = Settings(data_dir=tmp_path / "data", gc_grace_s=0, _env_file=None)
    upgrade(s.db_url)
    return s


@pytest.fixture
def db(settings):
    database = Database(settings.db_url)
    with database.write() as s:
        for name in ("a", "b"):
            s.add(Scene(name=name, dataset_dir="/d", teacher_kind="gt", map_path="", arch="posenet"))
    yield database
    database.dispose()


@pytest.fixture
def store(settings) -> LocalStore:
    return LocalStore(settings.blob_dir)


def jpeg() -> bytes:
    pixels = np.random.default_rng(7).integers(0, 255, size=(24, 32, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", pixels)[1].tobytes()


def upload_row(db: Database, scene: str, data: bytes, rel: str) -> int:
    blob = StoredBlob(sha256=hashlib.sha256(data).hexdigest(), blob_path=rel, content_type="image/jpeg",
                      size=len(data), width=32, height=24)
    with db.write() as s:
        return create_upload(s, scene, blob, ImageMetadata()).id


def evicted_row(db: Database, data: bytes, rel: str) -> int:
    """Scene a's copy of the bytes, dropped by the reservoir and not needed by any round."""
    image_id = upload_row(db, "a", data, rel)
    with db.write() as s:
        s.get(Image, image_id).status = EVICTED
    return image_id


def test_an_upload_that_commits_after_another_scene_evicted_its_bytes_gets_them_back(db, store):
    data = jpeg()
    _, rel = put_blob(store, data, "image/jpeg")
    evicted_row(db, data, rel)
    put_blob(store, data, "image/jpeg")  # scene b's upload: the same bytes are there, nothing written
    assert pool.delete_evicted_blobs(db, store) == 1  # scene a's round, before b's row commits
    assert not store.exists(rel)
    upload_row(db, "b", data, rel)
    assert ensure_blob(store, rel, data)  # the writer's check after its commit writes the bytes again
    assert store.get(rel) == data


def test_a_row_that_commits_between_the_move_and_the_check_keeps_its_blob(db, store):
    data = jpeg()
    _, rel = put_blob(store, data, "image/jpeg")
    checks = []

    def referenced() -> bool:
        checks.append(store.exists(rel))
        if len(checks) == 2:  # after the move: scene b's row commits right now
            upload_row(db, "b", data, rel)
        with db.session() as s:
            return s.scalar(select(Image.id).where(Image.blob_path == rel)) is not None

    assert not delete_unless_referenced(store, rel, referenced)
    assert checks == [True, False]  # checked before the move, and again after it
    assert store.get(rel) == data and not [i for i in store.list() if i.key.endswith(TOMBSTONE)]


def test_eviction_keeps_a_blob_another_scene_still_uses(db, store):
    data = jpeg()
    _, rel = put_blob(store, data, "image/jpeg")
    evicted_row(db, data, rel)
    upload_row(db, "b", data, rel)
    pool.delete_evicted_blobs(db, store)
    assert store.get(rel) == data


def test_eviction_touches_no_file_while_holding_the_write_lock(db, store, settings):
    """Uploads commit while a round deletes its evicted blobs: every move and delete happens with the
    database's write lock free (a second connection can BEGIN IMMEDIATE at once)."""
    class Probe(LocalStore):
        lock_free: list[bool] = []

        def _check(self):
            con = sqlite3.connect(settings.data_dir / "condo.db", timeout=0)
            try:
                con.execute("BEGIN IMMEDIATE")
                con.rollback()
                self.lock_free.append(True)
            except sqlite3.OperationalError:  # database is locked
                self.lock_free.append(False)
            finally:
                con.close()

        def move(self, src, dst):
            self._check()
            return super().move(src, dst)

        def delete(self, key):
            self._check()
            return super().delete(key)

    probe = Probe(settings.blob_dir)
    for seed in range(3):
        data = jpeg() + bytes([seed])  # three distinct blobs
        _, rel = put_blob(probe, data, "image/jpeg")
        evicted_row(db, data, rel)
    assert pool.delete_evicted_blobs(db, probe) == 3
    assert Probe.lock_free and all(Probe.lock_free)
    with db.session() as s:
        assert all(im.blob_deleted_at is not None for im in s.scalars(select(Image)))


def test_gc_moves_back_the_tombstone_of_a_deleter_that_died_before_its_check(db, store, settings):
    data = jpeg()
    _, rel = put_blob(store, data, "image/jpeg")
    upload_row(db, "b", data, rel)
    tomb = f"{rel}.0123456789abcdef{TOMBSTONE}"
    store.move(rel, tomb)  # the deleter moved it aside, then was killed
    _, lone = put_blob(store, b"no row has these bytes", "image/jpeg")
    lone_tomb = f"{lone}.fedcba9876543210{TOMBSTONE}"
    store.move(lone, lone_tomb)
    old = time.time() - 60
    for key in (tomb, lone_tomb):
        os.utime(store.path(key), (old, old))
    collected = gc.collect(db, settings)
    assert store.get(rel) == data and not store.exists(tomb)
    assert not store.exists(lone_tomb) and collected.orphan_blobs == 1


def test_each_delete_attempt_moves_the_blob_to_a_tombstone_of_its_own(store):
    """Two deleters of one key at once never share (and overwrite) one tombstone."""
    data = jpeg()
    _, rel = put_blob(store, data, "image/jpeg")
    tombs = []
    for _ in range(2):
        calls = []

        def referenced(calls=calls) -> bool:  # no row before the move; a row after it: moved back
            calls.append(1)
            if len(calls) == 2:
                tombs.extend(i.key for i in store.list() if i.key.endswith(TOMBSTONE))
            return len(calls) == 2

        assert not delete_unless_referenced(store, rel, referenced)
    assert len(set(tombs)) == 2 and all(tombstone_of(t) == rel for t in tombs)
    assert store.get(rel) == data
