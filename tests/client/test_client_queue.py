"""The upload queue is durable (a reopened file holds what was queued), bounded and FIFO."""

from __future__ import annotations

import pytest

from client.uploader import UploadQueue


def test_queued_uploads_survive_reopening(tmp_path, jpeg_bytes):
    queue = UploadQueue(tmp_path / "q.sqlite3")
    keys = [queue.put(jpeg_bytes + bytes([i]), {"client_id": f"c{i}"}) for i in range(3)]
    queue.close()
    reopened = UploadQueue(tmp_path / "q.sqlite3")
    assert len(reopened) == 3
    first = reopened.peek()
    assert first.idempotency_key == keys[0] and first.body == jpeg_bytes + b"\x00"
    assert '"client_id":"c0"' in first.metadata
    assert reopened.counters()["queued"] == 3


def test_oldest_are_dropped_first_and_counted_when_full(tmp_path, jpeg_bytes):
    queue = UploadQueue(tmp_path / "q.sqlite3", max_items=3)
    keys = [queue.put(jpeg_bytes, key=f"k{i}") for i in range(5)]
    assert len(queue) == 3
    assert queue.peek().idempotency_key == keys[2]
    assert queue.counters()["dropped"] == 2


def test_byte_bound_drops_oldest(tmp_path):
    queue = UploadQueue(tmp_path / "q.sqlite3", max_items=100, max_bytes=2500)
    for i in range(4):
        queue.put(bytes([i]) * 1000, key=f"k{i}")
    assert len(queue) == 2 and queue.size_bytes() == 2000
    assert queue.peek().idempotency_key == "k2"


def test_same_key_is_queued_once(tmp_path, jpeg_bytes):
    queue = UploadQueue(tmp_path / "q.sqlite3")
    queue.put(jpeg_bytes, key="same")
    queue.put(jpeg_bytes, key="same")
    assert len(queue) == 1


def test_done_removes_and_counts(tmp_path, jpeg_bytes):
    queue = UploadQueue(tmp_path / "q.sqlite3")
    queue.put(jpeg_bytes)
    queue.done(queue.peek(), "sent")
    assert len(queue) == 0 and queue.counters()["sent"] == 1


def test_invalid_metadata_is_refused_before_queueing(tmp_path, jpeg_bytes):
    queue = UploadQueue(tmp_path / "q.sqlite3")
    with pytest.raises(ValueError, match="predicted_pose"):
        queue.put(jpeg_bytes, {"predicted_pose": {"t": [1, 2]}})
    assert len(queue) == 0


def test_an_image_larger_than_the_queue_is_refused(tmp_path):
    queue = UploadQueue(tmp_path / "q.sqlite3", max_bytes=10)
    with pytest.raises(ValueError, match="exceeds the queue bound"):
        queue.put(b"x" * 11)
