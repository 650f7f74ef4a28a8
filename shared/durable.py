"""Durable writes: the one home of fsync and atomic rename, for the server and the client alike.

A file or directory that a reader may see must never be seen half-written, and once a call below returns
its bytes (and its name) survive a power cut:

* `atomic_write` / `atomic_open`: write a temporary file in the same directory, fsync it, rename it over
  the final name (atomic on POSIX and Windows), fsync the directory so the rename itself is on disk.
  On an exception nothing is left behind and the final name is untouched.
* `publish_dir`: the same for a directory whose files were already written and fsynced (checkpoints in
  the registry, verified downloads in the client cache).
* `fsync_file`, `fsync_dir`: the two primitives; `make_dirs`: ``mkdir -p`` whose new entries are durable.
* ``atomic_write(path, data, sync=False)`` then ``group_sync(path).sync()``: durability shared by many
  writes (the upload route's blobs, `server.store.blobs.put_blob`; docs/input.md, "Fourth pass"): each write is atomic
  (temporary file, rename) but not yet durable; the threads that then call `GroupSync.sync` share one
  ``syncfs`` that started after their write, one journal flush instead of two fsyncs per file.
* `built`: whether something built once (a cache, a stage) is already there, asked under an exclusive
  lock so that the process that finds it missing builds it while the others wait (POSIX `flock`).
* `is_disk_full`: whether an OSError means no space (ENOSPC) or quota (EDQUOT) left. Such a failure
  inside `atomic_open` leaves nothing behind either (the temporary file is removed), so a caller can
  answer "storage full" and know nothing was half-written.

The temporary names start with ``.tmp-`` (or the caller's prefix) so directory scans can skip them.
"""

from __future__ import annotations

import ctypes
import errno
import itertools
import os
import secrets
import shutil
import sys
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

TMP_PREFIX = ".tmp-"
DISK_FULL = frozenset({errno.ENOSPC, errno.EDQUOT})


def is_disk_full(exc: BaseException) -> bool:
    """An OSError saying the filesystem (or the user's quota) has no room left."""
    return isinstance(exc, OSError) and exc.errno in DISK_FULL


def fsync_file(path: Path) -> None:
    """Flush a file's bytes (written by someone else, e.g. `shutil.copyfile`) to disk."""
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def sync_filesystem(path: Path) -> None:
    """Make everything written (data, names, directories) on ``path``'s filesystem before this call durable:
    Linux ``syncfs(2)``, which waits for the writeback and, since Linux 5.8, reports its errors (OSError);
    elsewhere ``sync()``, or nothing on Windows."""
    if os.name == "nt":
        return
    if _syncfs is None:
        os.sync()
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        if _syncfs(fd) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"syncfs({path}): {os.strerror(err)}")
    finally:
        os.close(fd)


def _load_syncfs():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True).syncfs
    except (OSError, AttributeError):
        return None


_syncfs = _load_syncfs()


class GroupSync:
    """``sync()`` returns once a `sync_filesystem` that started after the call has finished; concurrent
    callers share it (the first caller that finds none pending runs it, the others wait for it). So N
    threads that each wrote a file and then call ``sync()`` cost one or two syncfs, not 2N fsyncs, and none
    returns before its own write is durable. A failed syncfs raises in every caller that waited for it."""

    def __init__(self, path: Path):
        self.path = path
        self._cond = threading.Condition()
        self._started = self._done = 0  # generations: a sync started / finished
        self._waiting: dict[int, int] = {}  # generation -> callers that wait for it
        self._errors: dict[int, OSError] = {}  # generation -> its failure, while a caller waits for it

    def sync(self) -> None:
        with self._cond:
            target = self._started + 1  # one that is running now may have started before our write
            self._waiting[target] = self._waiting.get(target, 0) + 1
            try:
                while self._done < target:
                    if self._started == self._done:  # none running: run generation `target` ourselves
                        self._started = target
                        self._cond.release()
                        try:
                            sync_filesystem(self.path)
                        except OSError as e:
                            self._errors[target] = e
                        finally:
                            self._cond.acquire()
                        self._done = target
                        self._cond.notify_all()
                    else:
                        self._cond.wait()
                error = self._errors.get(target)
            finally:
                self._waiting[target] -= 1
                if not self._waiting[target]:
                    del self._waiting[target]
                    self._errors.pop(target, None)
            if error is not None:
                raise error


_group_syncs: dict[Path, GroupSync] = {}
_group_syncs_lock = threading.Lock()


def group_sync(path: Path) -> GroupSync:
    """The process's `GroupSync` of a directory (its filesystem)."""
    with _group_syncs_lock:
        return _group_syncs.setdefault(Path(path), GroupSync(Path(path)))


def fsync_dir(path: Path) -> None:
    """Flush a directory's entries (a create, rename or delete inside it) to disk.

    Windows cannot open a directory for fsync and its renames are durable without it: a no-op there.
    """
    if os.name == "nt":
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_tmp_names = itertools.count()
_TMP_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
_tmp_tag = secrets.token_hex(4)  # this process's temporary names (O_EXCL decides; the tag avoids retries)


def _create_tmp(directory: str, prefix: str = TMP_PREFIX) -> tuple[int, str]:
    """A new, empty temporary file in ``directory`` (mode 0600, as `tempfile.mkstemp`): (descriptor, path).
    Named by this process's tag and a counter, not `mkstemp`'s random letters (a cost on the upload path)."""
    while True:
        tmp = os.path.join(directory, f"{prefix}{_tmp_tag}-{next(_tmp_names)}")
        try:
            return os.open(tmp, _TMP_FLAGS, 0o600), tmp
        except FileExistsError:  # a forked copy of this process took the name
            continue


@contextmanager
def atomic_open(path: Path, prefix: str = TMP_PREFIX, sync: bool = True) -> Iterator[BinaryIO]:
    """``with atomic_open(p) as f: f.write(...)``: `p` gets all of it, durably, or keeps what it had.
    ``sync=False``: atomic but durable only after a later `sync_filesystem`."""
    path = Path(path)
    fd, tmp = _create_tmp(str(path.parent), prefix)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            if sync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if sync:
        fsync_dir(path.parent)


def atomic_write(path: Path, data: bytes, sync: bool = True) -> None:
    """Replace `path` with `data` atomically and durably (as `atomic_open`; ``sync=False``: durable after
    the next `sync_filesystem`). Without a file object: with ``sync=False`` four system calls (open,
    write, close, rename), and on the upload path each is a GIL hand-over (docs/input.md, "Seventh pass")."""
    directory = os.path.dirname(path)
    fd, tmp = _create_tmp(directory)
    try:
        try:
            view = memoryview(data).cast("B")  # sliced by byte, whatever the buffer's item size
            while view:
                view = view[os.write(fd, view):]
            if sync:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if sync:
        fsync_dir(Path(directory))


def make_dirs(directory: Path, sync: bool = True) -> None:
    """Create missing directories, fsyncing each parent whose entry is new (none once they exist)."""
    if directory.is_dir():
        return
    make_dirs(directory.parent, sync)
    try:
        directory.mkdir()
    except FileExistsError:
        return
    if sync:
        fsync_dir(directory.parent)


def publish_dir(staging: Path, final: Path) -> None:
    """Rename a fully written, fsynced directory to `final` and fsync the parent.

    Readers see the whole directory or none. A `final` that exists and is not empty raises OSError and
    `staging` stays where it was (the caller discards it).
    """
    os.rename(staging, final)
    fsync_dir(Path(final).parent)


def copy_tree(src: Path, dest: Path) -> None:
    """Copy ``src``'s files into the existing ``dest``, fsyncing each and then ``dest`` (a staging copy)."""
    for path in Path(src).iterdir():
        if path.is_file():
            shutil.copyfile(path, dest / path.name)
            fsync_file(dest / path.name)
    fsync_dir(dest)


def mkdtemp(parent: Path) -> Path:
    return Path(tempfile.mkdtemp(dir=parent, prefix=TMP_PREFIX))


@contextmanager
def built(path: Path, marker: Path | None = None) -> Iterator[bool]:
    """Whether ``path`` is already built (``marker`` exists: by default ``path`` itself, a file; a directory
    passes the file its builder writes last), asked and answered under an exclusive lock on ``PATH.lock``:
    the caller builds it inside the ``with`` when it is not, while other processes asking wait. The lock is
    released when the process ends, so what a killed builder left half-done is built again by the next one."""
    import fcntl  # POSIX only; the rest of this module also serves the client on Windows

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield (marker or path).exists()
