"""Retention: what the service deletes, and when (`condo admin gc`, and the worker every CONDO_GC_INTERVAL_S).

Each step below deletes only what nothing can still need; the database side commits before any file goes
(a crash in between leaves an unreferenced file, which the next run removes, never a row without its file):

* **orphan blobs**: objects in the blob store (`server.store.objects`) that no image row references (a crash between the
  blob's write and its row's commit), older than ``gc_grace_s`` so an upload in progress keeps its file;
  leftover ``.tmp-*`` files of interrupted writes, by the same rule;
* **idempotency keys**: answered keys older than ``idempotency_ttl_s`` (a client retrying later than that
  uploads a second time, deduplicated by sha256), in-flight keys older than ``idempotency_stale_s``;
* **round work dirs** (``work/rounds/<id>``) of rounds that are no longer running;
* **heartbeat rows** of workers silent for ``heartbeat_retention_s``;
* **versions** beyond ``keep_versions`` per scene (newest kept): never the published one, a pinned one
  (``pinned_versions``) or the base of a running round. Their row goes first, then their directory.
"""

from __future__ import annotations

import datetime as dt
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import delete, func, or_, select

from server.core.config import Settings
from server.core.db import Database
from server.store.blobs import delete_unless_referenced, tombstone_of
from server.store.objects import ObjectStore, blob_store, model_store
from server.store.tables import (
    IdempotencyKey,
    Image,
    ModelVersionRow,
    Round,
    RoundState,
    Scene,
    WorkerHeartbeat,
    utcnow,
)
from shared.durable import TMP_PREFIX

logger = logging.getLogger(__name__)


@dataclass
class Collected:
    """What one run deleted (counts; ``versions`` as ``scene vN``)."""

    orphan_blobs: int = 0
    idempotency_keys: int = 0
    round_dirs: int = 0
    heartbeats: int = 0
    versions: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        return (f"deleted {self.orphan_blobs} orphan blobs, {self.idempotency_keys} idempotency keys, "
                f"{self.round_dirs} round work dirs, {self.heartbeats} heartbeat rows, "
                f"{len(self.versions)} versions" + (f" ({', '.join(self.versions)})" if self.versions else ""))


def collect(db: Database, settings: Settings) -> Collected:
    """Run every retention step once."""
    out = Collected()
    now = utcnow()
    out.orphan_blobs = _orphan_blobs(db, blob_store(settings), settings.gc_grace_s)
    with db.write() as s:
        out.idempotency_keys = s.execute(delete(IdempotencyKey).where(or_(
            IdempotencyKey.created_at < now - dt.timedelta(seconds=settings.idempotency_ttl_s),
            # an in-flight key is dead once its owner stopped beating (keys from before owners: created_at)
            (IdempotencyKey.state == "in_flight")
            & (func.coalesce(IdempotencyKey.beat_at, IdempotencyKey.created_at)
               < now - dt.timedelta(seconds=settings.idempotency_stale_s))))).rowcount
        out.heartbeats = s.execute(delete(WorkerHeartbeat).where(
            WorkerHeartbeat.beat_at < now - dt.timedelta(seconds=settings.heartbeat_retention_s))).rowcount
    out.round_dirs = _round_dirs(db, settings.work_dir / "rounds")
    if settings.keep_versions is not None:
        out.versions = _old_versions(db, settings)
    logger.info("gc: %s", out)
    return out


def _orphan_blobs(db: Database, blobs: ObjectStore, grace_s: float) -> int:
    """Blobs no row references, older than the grace (`delete_unless_referenced`: an upload committing its
    row meanwhile keeps its blob), and leftovers: temporary files of interrupted writes; tombstones of a
    deleter that died between its move and its check (moved back when a row references the blob)."""
    with db.session() as s:
        referenced = set(s.scalars(select(Image.blob_path).where(Image.blob_deleted_at.is_(None))))

    def still_referenced(key: str) -> bool:
        with db.session() as s:
            return s.scalar(select(func.count()).select_from(Image).where(
                Image.blob_path == key, Image.blob_deleted_at.is_(None))) > 0

    cutoff, gone = time.time() - grace_s, 0
    for info in list(blobs.list()):
        if info.mtime > cutoff:
            continue
        original = tombstone_of(info.key)
        if info.key.rpartition("/")[2].startswith(TMP_PREFIX):
            blobs.delete(info.key)
            gone += 1
        elif original is not None:
            if still_referenced(original) and not blobs.exists(original):
                blobs.move(info.key, original)
            else:
                blobs.delete(info.key)
                gone += 1
        elif info.key not in referenced and delete_unless_referenced(blobs, info.key,
                                                                     lambda k=info.key: still_referenced(k)):
            gone += 1
    return gone


def _round_dirs(db: Database, rounds_dir: Path) -> int:
    if not rounds_dir.is_dir():
        return 0
    with db.session() as s:
        running = {str(i) for i in s.scalars(select(Round.id).where(Round.state == RoundState.RUNNING))}
    gone = 0
    for d in rounds_dir.iterdir():
        if d.is_dir() and d.name not in running:
            shutil.rmtree(d, ignore_errors=True)
            gone += 1
    return gone


def keep_set(s, scene: Scene, keep: int, pinned: set[tuple[str, int]]) -> set[int]:
    """The versions of a scene retention keeps: the newest ``keep``, the published one, the pinned ones and
    the base of every running round."""
    numbers = list(s.scalars(select(ModelVersionRow.version).where(ModelVersionRow.scene == scene.name)
                             .order_by(ModelVersionRow.version.desc())))
    kept = set(numbers[:max(keep, 1)]) | {v for sc, v in pinned if sc == scene.name}
    if scene.published_version is not None:
        kept.add(scene.published_version)
    kept |= set(s.scalars(select(Round.base_version).where(Round.scene == scene.name,
                                                           Round.state == RoundState.RUNNING)))
    return kept


def _old_versions(db: Database, settings: Settings) -> list[str]:
    pinned = settings.pinned
    doomed: list[tuple[str, int, str]] = []
    with db.write() as s:
        for scene in s.scalars(select(Scene)).all():
            kept = keep_set(s, scene, settings.keep_versions, pinned)
            for row in s.scalars(select(ModelVersionRow).where(ModelVersionRow.scene == scene.name,
                                                               ModelVersionRow.version.not_in(kept))).all():
                doomed.append((row.scene, row.version, row.path))
                s.delete(row)
    models = model_store(settings)
    for _, _, prefix in doomed:  # after the rows are gone: no row ever points at a missing directory
        models.delete_prefix(prefix)
    return [f"{scene} v{version}" for scene, version, _ in doomed]
