"""Content-addressed storage of uploaded image bytes: key ``<ab>/<cd>/<sha256>.<ext>`` in the blob store.

The store (`server.store.objects`: the blob directory, ``<data dir>/blobs``, by default; a bucket with
``CONDO_STORE=s3``) writes atomically and durably, so once `put_blob` returns the bytes survive a crash.
Writing the same bytes twice is a no-op. Every function takes the store or, as before, the blob directory.

Blobs are shared by every image row with the same bytes (two scenes, or a row and a retry), so deleting one
races with a writer whose row is about to reference it. The protocol (docs/input.md, "Deleting a shared
blob"): the deleter moves the blob aside to its tombstone, *then* asks the database whether a row needs it,
and deletes or moves it back (`delete_unless_referenced`); a writer, after its row commits, checks that the
blob is still there and writes it again if not (`ensure_blob`). A row committed before the deleter's check
is seen by it; one committed after finds the blob gone and rewrites it. Either way a committed row keeps
its bytes.
"""

from __future__ import annotations

import hashlib
import logging
import secrets
from collections.abc import Callable
from pathlib import Path

from server.store.objects import ObjectStore, as_store

EXTENSIONS = {"image/jpeg": "jpg", "image/png": "png"}
TOMBSTONE = ".tomb"  # suffix of a blob a deleter has moved aside: ``<key>.<nonce>.tomb``, one per attempt, so
                     # two deleters of one key never share (and overwrite) a tombstone; `tombstone_of` inverts it

logger = logging.getLogger(__name__)


def blob_relpath(sha256: str, content_type: str) -> str:
    return f"{sha256[:2]}/{sha256[2:4]}/{sha256}.{EXTENSIONS[content_type]}"


def put_blob(store: ObjectStore | Path, data: bytes, content_type: str,
             sha256: str | None = None) -> tuple[str, str]:
    """Store bytes durably; returns (sha256, key: the path relative to the blob directory). ``sha256``: the
    caller's hex digest of ``data`` (hashing 1 MB costs about 1 ms; the upload route already has it).
    The bytes are written and renamed without fsync, then the store's ``sync()`` makes them durable: on
    `LocalStore` one syncfs shared by the concurrent callers (`shared.durable.GroupSync`), not two fsyncs
    per blob. A blob already there is not rewritten but synced too: its writer may still be waiting for
    that same sync."""
    store = as_store(store)
    sha = sha256 or hashlib.sha256(data).hexdigest()
    rel = blob_relpath(sha, content_type)
    info = store.stat(rel)
    if info is None or info.size != len(data):
        store.put(rel, data, sync=False)
    store.sync()
    return sha, rel


def ensure_blob(store: ObjectStore | Path, rel: str, data: bytes) -> bool:
    """After the row that references ``rel`` has committed: write the bytes again if a concurrent deleter
    removed them meanwhile. Returns whether it had to."""
    store = as_store(store)
    if store.exists(rel):
        return False
    store.put(rel, data)
    return True


def delete_unless_referenced(store: ObjectStore | Path, rel: str, referenced: Callable[[], bool]) -> bool:
    """Delete blob ``rel`` unless ``referenced()`` (a fresh database read) says a row needs it: moved to its
    tombstone first, checked after the move, then deleted or moved back (checked before the move too, so a
    blob in use is never moved). Returns whether it is gone."""
    store = as_store(store)
    if referenced():
        return False
    tomb = f"{rel}.{secrets.token_hex(8)}{TOMBSTONE}"
    try:
        store.move(rel, tomb)
    except FileNotFoundError:
        return True
    if referenced():
        try:
            store.move(tomb, rel)
        except FileNotFoundError:  # not ours to lose: the committed row's writer rewrites its bytes
            logger.error("tombstone %s vanished before it could be moved back to %s", tomb, rel)
        return False
    store.delete(tomb)
    return True


def tombstone_of(key: str) -> str | None:
    """The blob key a tombstone (``<key>.<nonce>.tomb``) stands for, or None when ``key`` is no tombstone."""
    return key[:-len(TOMBSTONE)].rpartition(".")[0] or None if key.endswith(TOMBSTONE) else None


def read_blob(store: ObjectStore | Path, rel: str) -> bytes:
    return as_store(store).get(rel)


def delete_blob(store: ObjectStore | Path, rel: str) -> None:
    as_store(store).delete(rel)


def blob_path(store: ObjectStore | Path, rel: str) -> Path:
    """A local file with the blob's bytes (the file itself on the local store, a cached copy otherwise)."""
    store = as_store(store)
    local = store.local_path(rel)
    return local if local is not None else store.materialise(rel)
