"""shared.durable on real files: what is there after a write, and what is not left behind."""

from __future__ import annotations

import errno
import os
import stat
import threading
import time
from pathlib import Path

import pytest

from shared import durable


class Boom(RuntimeError):
    pass


def test_atomic_write_leaves_the_bytes_and_no_temporary_file(tmp_path: Path):
    durable.atomic_write(tmp_path / "a.bin", b"hello")
    assert (tmp_path / "a.bin").read_bytes() == b"hello"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]


def test_atomic_write_replaces_an_existing_file(tmp_path: Path):
    (tmp_path / "a.json").write_bytes(b"old")
    durable.atomic_write(tmp_path / "a.json", b"new")
    assert (tmp_path / "a.json").read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_an_exception_mid_write_keeps_the_old_file_and_removes_the_temporary_one(tmp_path: Path):
    (tmp_path / "a.bin").write_bytes(b"old")
    with pytest.raises(Boom):
        with durable.atomic_open(tmp_path / "a.bin") as f:
            f.write(b"half of the new")
            raise Boom()
    assert (tmp_path / "a.bin").read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]


def test_an_exception_mid_write_of_a_new_file_leaves_nothing(tmp_path: Path):
    with pytest.raises(Boom):
        with durable.atomic_open(tmp_path / "new.bin") as f:
            f.write(b"partial")
            raise Boom()
    assert list(tmp_path.iterdir()) == []


def test_a_failed_atomic_write_keeps_the_old_file_and_removes_the_temporary_one(tmp_path: Path, monkeypatch):
    (tmp_path / "a.bin").write_bytes(b"old")

    def full(fd, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "write", full)
    with pytest.raises(OSError) as e:
        durable.atomic_write(tmp_path / "a.bin", b"new")
    assert durable.is_disk_full(e.value)
    assert (tmp_path / "a.bin").read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]


@pytest.mark.skipif(os.name == "nt", reason="POSIX modes")
def test_atomic_write_and_atomic_open_make_files_of_the_same_mode(tmp_path: Path):
    durable.atomic_write(tmp_path / "a.bin", b"a")
    with durable.atomic_open(tmp_path / "b.bin") as f:
        f.write(b"b")
    assert stat.S_IMODE((tmp_path / "a.bin").stat().st_mode) == stat.S_IMODE((tmp_path / "b.bin").stat().st_mode)


def test_atomic_write_skips_a_temporary_name_another_process_holds(tmp_path: Path, monkeypatch):
    monkeypatch.setattr(durable, "_tmp_names", iter(range(2)))
    held = tmp_path / f"{durable.TMP_PREFIX}{durable._tmp_tag}-0"
    held.write_bytes(b"theirs")
    durable.atomic_write(tmp_path / "a.bin", b"ours")
    assert (tmp_path / "a.bin").read_bytes() == b"ours" and held.read_bytes() == b"theirs"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["a.bin", held.name])


@pytest.mark.skipif(os.name == "nt", reason="directories cannot be fsynced on Windows")
def test_atomic_write_fsyncs_the_file_and_then_its_directory(tmp_path: Path, monkeypatch):
    """The real os.fsync runs; the spy only records what each call was given."""
    synced: list[str] = []
    real_fsync = os.fsync

    def recording_fsync(fd):
        synced.append("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    durable.atomic_write(tmp_path / "a.bin", b"x")
    assert synced == ["file", "dir"]


@pytest.mark.skipif(os.name == "nt", reason="directories cannot be fsynced on Windows")
def test_fsync_dir_works_on_a_real_directory_and_refuses_a_missing_one(tmp_path: Path):
    durable.fsync_dir(tmp_path)  # no error
    with pytest.raises(FileNotFoundError):
        durable.fsync_dir(tmp_path / "missing")


def test_fsync_file_flushes_a_file_written_elsewhere(tmp_path: Path):
    (tmp_path / "copied.bin").write_bytes(b"abc")
    durable.fsync_file(tmp_path / "copied.bin")
    assert (tmp_path / "copied.bin").read_bytes() == b"abc"
    with pytest.raises(FileNotFoundError):
        durable.fsync_file(tmp_path / "missing.bin")


def test_publish_dir_renames_a_whole_directory_into_place(tmp_path: Path):
    staging = tmp_path / ".tmp-stage"
    staging.mkdir()
    durable.atomic_write(staging / "weights.pt", b"w")
    durable.publish_dir(staging, tmp_path / "v1")
    assert not staging.exists()
    assert (tmp_path / "v1" / "weights.pt").read_bytes() == b"w"


def test_publish_dir_refuses_to_overwrite_a_published_directory(tmp_path: Path):
    (tmp_path / "v1").mkdir()
    (tmp_path / "v1" / "weights.pt").write_bytes(b"published")
    staging = tmp_path / ".tmp-stage"
    staging.mkdir()
    (staging / "weights.pt").write_bytes(b"other")
    with pytest.raises(OSError):
        durable.publish_dir(staging, tmp_path / "v1")
    assert (tmp_path / "v1" / "weights.pt").read_bytes() == b"published"
    assert (staging / "weights.pt").read_bytes() == b"other"


def test_an_unsynced_write_is_atomic_and_calls_no_fsync(tmp_path: Path, monkeypatch):
    """``sync=False``: the same rename into place, no temporary file left, and no fsync (a later
    `GroupSync.sync` makes it durable)."""
    synced: list[int] = []
    monkeypatch.setattr(os, "fsync", synced.append)
    (tmp_path / "a.bin").write_bytes(b"old")
    durable.atomic_write(tmp_path / "a.bin", b"new", sync=False)
    durable.make_dirs(tmp_path / "x" / "y", sync=False)
    assert (tmp_path / "a.bin").read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "x"]
    assert (tmp_path / "x" / "y").is_dir()
    assert synced == []


@pytest.mark.skipif(os.name == "nt", reason="no syncfs on Windows")
def test_sync_filesystem_works_on_a_real_directory_and_refuses_a_missing_one(tmp_path: Path):
    durable.sync_filesystem(tmp_path)  # no error
    with pytest.raises(FileNotFoundError):
        durable.sync_filesystem(tmp_path / "missing")


def _call_sync_from_threads(gs: durable.GroupSync, threads: int, calls: int) -> list[tuple[float, float]]:
    spans: list[tuple[float, float]] = []
    lock = threading.Lock()

    def caller():
        for _ in range(calls):
            start = time.monotonic()
            gs.sync()
            with lock:
                spans.append((start, time.monotonic()))

    workers = [threading.Thread(target=caller) for _ in range(threads)]
    for t in workers:
        t.start()
    for t in workers:
        t.join()
    return spans


def test_group_sync_returns_only_after_a_sync_that_started_after_the_call_and_shares_syncs(tmp_path, monkeypatch):
    """The promise a caller relies on (its write, made before the call, is durable when it returns), and
    the point of it: concurrent callers share syncs."""
    syncs: list[tuple[float, float]] = []

    def slow_sync(path):
        start = time.monotonic()
        time.sleep(0.02)  # a syncfs that takes a while, so callers pile up behind it
        syncs.append((start, time.monotonic()))

    monkeypatch.setattr(durable, "sync_filesystem", slow_sync)
    spans = _call_sync_from_threads(durable.GroupSync(tmp_path), threads=16, calls=4)
    assert len(spans) == 64
    for called, returned in spans:
        assert any(called <= start and end <= returned for start, end in syncs)
    assert len(syncs) <= len(spans) // 2  # shared: 16 callers at a time wait for one or two syncs


def test_a_failed_group_sync_raises_in_its_caller_and_the_next_one_is_tried_afresh(tmp_path, monkeypatch):
    def failing_sync(path):
        raise OSError(errno.EIO, "writeback failed")

    monkeypatch.setattr(durable, "sync_filesystem", failing_sync)
    gs = durable.GroupSync(tmp_path)
    with pytest.raises(OSError) as e:
        gs.sync()
    assert e.value.errno == errno.EIO
    monkeypatch.setattr(durable, "sync_filesystem", lambda path: None)
    gs.sync()  # the next generation succeeds: the failure was that sync's, not the store's for good


def test_group_sync_is_one_per_directory():
    assert durable.group_sync(Path("/tmp")) is durable.group_sync(Path("/tmp"))
    assert durable.group_sync(Path("/tmp")) is not durable.group_sync(Path("/var"))
