"""Durable writes: the one home of fsync and atomic rename, for the server and the client alike.

A file or directory that a reader may see must never be seen half-written, and once a call below returns
its bytes (and its name) survive a power cut:

* `atomic_write` / `atomic_open`: write a temporary file in the same directory, fsync it, rename it over
  the final name (atomic on POSIX and Windows), fsync the directory so the rename itself is on disk.
  On an exception nothing is left behind and the final name is untouched.
* `publish_dir`: the same for a directory whose files were already written and fsynced (checkpoints in
  the registry, verified downloads in the client cache).
* `fsync_file`, `fsync_dir`: the two primitives.
* `built`: whether something built once (a cache, a stage) is already there, asked under an exclusive
  lock so that the process that finds it missing builds it while the others wait (POSIX `flock`).
* `is_disk_full`: whether an OSError means no space (ENOSPC) or quota (EDQUOT) left. Such a failure
  inside `atomic_open` leaves nothing behind either (the temporary file is removed), so a caller can
  answer "storage full" and know nothing was half-written.

The temporary names start with ``.tmp-`` (or the caller's prefix) so directory scans can skip them.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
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


@contextmanager
def atomic_open(path: Path, prefix: str = TMP_PREFIX) -> Iterator[BinaryIO]:
    """``with atomic_open(p) as f: f.write(...)``: `p` gets all of it, durably, or keeps what it had."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=prefix)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write(path: Path, data: bytes) -> None:
    """Replace `path` with `data` atomically and durably (see `atomic_open`)."""
    with atomic_open(path) as f:
        f.write(data)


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
