"""The bounded pool (CONDO_REPLAY_CAPACITY): the reservoir keeps at most its capacity of teacher-labelled
images across rounds, evicted images' blobs are deleted, and nothing an unfinished round references is."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from pydantic import ValidationError
from sqlalchemy import select

from server.core.config import Settings
from server.core.db import Database, upgrade
from server.store import pool, rounds, stats
from server.store.blobs import blob_path, put_blob
from server.store.tables import EVICTED, LABELLED, Image, Job, Label, Round, RoundState, Scene


@pytest.fixture
def db(tmp_path):
    url = f"sqlite:///{tmp_path / 'condo.db'}"
    upgrade(url)
    database = Database(url)
    with database.write() as s:
        s.add(Scene(name="s", dataset_dir="/d", teacher_kind="gt", map_path="", arch="posenet"))
    yield database
    database.dispose()


def jpeg(seed: int) -> bytes:
    pixels = np.random.default_rng(seed).integers(0, 255, size=(24, 32, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", pixels)[1].tobytes()


def accept(db: Database, blobs, seeds) -> None:
    """Uploads the teacher accepted: a blob, an image row (labelled) and its label each."""
    with db.write() as s:
        for k in seeds:
            data = jpeg(k)
            sha, rel = put_blob(blobs, data, "image/jpeg")
            image = Image(scene="s", sha256=sha, blob_path=rel, content_type="image/jpeg", bytes=len(data),
                          width=32, height=24, status=LABELLED)
            s.add(image)
            s.flush()
            s.add(Label(image_id=image.id, accepted=True, t=[float(k), 0, 0], q=[1.0, 0, 0, 0]))


def freeze_round(db: Database, blobs, capacity) -> Round:
    with db.write() as s:
        job, _ = rounds.queue(s, "s", "auto")
        row = rounds.freeze(s, job, base_version=1, capacity=capacity)
        s.expunge(row)
    pool.delete_evicted_blobs(db, blobs)
    return row


def finish_round(db: Database, blobs, row: Round) -> None:
    with db.write() as s:
        rounds.finish(s, row.id, published=True, reason="ok", iterations=1, loss=None, budget_b=None,
                      num_pool=len(row.sample_ids), val_before={}, val_after={}, version=2)
        s.get(Job, s.scalar(select(Job.id).where(Job.round_id == row.id))).state = "done"
    pool.delete_evicted_blobs(db, blobs)


def images(db: Database) -> list[Image]:
    with db.session() as s:
        return list(s.scalars(select(Image).order_by(Image.id)))


def test_the_capacity_holds_across_rounds_and_evicted_blobs_are_deleted(db, tmp_path):
    blobs = tmp_path / "blobs"
    for r in range(4):
        accept(db, blobs, range(10 * r, 10 * r + 10))
        row = freeze_round(db, blobs, capacity=15)
        assert row.num_new == 10  # N counts every new label, kept or not
        assert len(row.sample_ids) == min(15, 10 * (r + 1))
        for image in images(db):
            kept = image.id in row.sample_ids
            assert (image.status == LABELLED) == kept and (image.status == EVICTED) == (not kept)
            assert blob_path(blobs, image.blob_path).is_file() == kept
        finish_round(db, blobs, row)
    evicted = [im for im in images(db) if im.status == EVICTED]
    assert len(evicted) == 25 and all(im.blob_deleted_at is not None for im in evicted)
    assert sorted(im.replay_slot for im in images(db) if im.status == LABELLED) == list(range(15))


def test_a_blob_an_unfinished_round_references_is_kept_until_it_finishes(db, tmp_path):
    blobs = tmp_path / "blobs"
    accept(db, blobs, range(6))
    first = freeze_round(db, blobs, capacity=6)  # still running: it trains on these six
    accept(db, blobs, range(6, 30))
    with db.write() as s:  # the reservoir drops some of the first round's images while it runs
        new = pool.unused_ids(s, "s")
        for image in s.scalars(select(Image).where(Image.id.in_(new))):
            image.round_id = first.id
        dropped = pool.admit(s, s.get(Scene, "s"), new, capacity=6)
    pool.delete_evicted_blobs(db, blobs)
    referenced = [im for im in images(db) if im.id in first.sample_ids and im.status == EVICTED]
    assert referenced and set(dropped) >= {im.id for im in referenced}
    assert all(blob_path(blobs, im.blob_path).is_file() for im in referenced)
    finish_round(db, blobs, first)
    assert not any(blob_path(blobs, im.blob_path).is_file() for im in referenced)


def test_the_reservoir_decides_the_same_whatever_the_upload_order(tmp_path):
    kept = []
    for name, direction in (("forward", 1), ("backward", -1)):
        url = f"sqlite:///{tmp_path / name / 'condo.db'}"
        upgrade(url)
        db = Database(url)
        with db.write() as s:
            s.add(Scene(name="s", dataset_dir="/d", teacher_kind="gt", map_path="", arch="posenet"))
        accept(db, tmp_path / name / "blobs", list(range(40))[::direction])
        row = freeze_round(db, tmp_path / name / "blobs", capacity=None)
        finish_round(db, tmp_path / name / "blobs", row)
        accept(db, tmp_path / name / "blobs", list(range(100, 120))[::direction])
        freeze_round(db, tmp_path / name / "blobs", capacity=25)
        kept.append(sorted(im.sha256 for im in images(db) if im.status == LABELLED))
        db.dispose()
    assert kept[0] == kept[1] and len(kept[0]) == 25


def test_a_fraction_keeps_that_share_of_all_accepted_labels_seen(db, tmp_path):
    blobs = tmp_path / "blobs"
    for r in range(3):
        accept(db, blobs, range(20 * r, 20 * r + 20))
        row = freeze_round(db, blobs, capacity=0.25)
        assert len(row.sample_ids) == round(0.25 * 20 * (r + 1))
        finish_round(db, blobs, row)
    with db.session() as s:
        d = stats.dashboard(s, tmp_path, heartbeat_timeout_s=60, replay_capacity=0.25).scenes[0]
    assert (d.replay.buffer_size, d.replay.buffer_capacity, d.replay.seen) == (15, 15, 60)
    assert d.replay.evicted == d.pool["evicted"] == 45 and d.replay.evicted_blobs_deleted == 45


def test_unbounded_by_default_keeps_every_accepted_label(db, tmp_path):
    blobs = tmp_path / "blobs"
    for r in range(2):
        accept(db, blobs, range(8 * r, 8 * r + 8))
        finish_round(db, blobs, freeze_round(db, blobs, Settings(_env_file=None).replay_capacity))
    assert all(im.status == LABELLED and blob_path(blobs, im.blob_path).is_file() for im in images(db))
    with db.session() as s:
        assert s.scalar(select(Round.state).order_by(Round.id.desc()).limit(1)) == RoundState.PUBLISHED


@pytest.mark.parametrize(("text", "value"), [("5000", 5000), ("0.25", 0.25), ("1", 1), ("", None)])
def test_replay_capacity_is_a_count_or_a_fraction(monkeypatch, text, value):
    monkeypatch.setenv("CONDO_REPLAY_CAPACITY", text)
    assert Settings(_env_file=None).replay_capacity == value


@pytest.mark.parametrize("text", ["lots", "1.5", "-3", "0.0"])
def test_a_bad_replay_capacity_is_refused_with_a_clear_message(monkeypatch, text):
    monkeypatch.setenv("CONDO_REPLAY_CAPACITY", text)
    with pytest.raises(ValidationError, match="CONDO_REPLAY_CAPACITY"):
        Settings(_env_file=None)
