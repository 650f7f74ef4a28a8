"""The versioned model registry: published checkpoints per scene and the ``latest`` alias.

Publish protocol (a reader never sees a partial checkpoint; version numbers only increase):
1. verify the checkpoint against its manifest, copy its files into ``<models>/<scene>/.tmp-<random>/``,
   fsync each file and the directory;
2. under the scene's row lock (`lock_scene`: ``SELECT ... FOR UPDATE`` on PostgreSQL, inside SQLite's
   ``BEGIN IMMEDIATE`` on SQLite), pick ``n = 1 + max(versions in the table, v<k> directories on disk)``,
   write ``version: n`` into the copied manifest and sign it (``manifest.sig``, `sign_manifest`);
3. rename the temporary directory to ``v<n>`` and fsync the parent directory (on an object store,
   `server.store.objects.S3Store`: upload every file to ``<scene>/v<n>/``, the manifest and its signature
   last; staging then copies into the local cache dir, and the uploads happen under the lock);
4. insert the version row (and move the alias) in the same transaction, then commit (which releases the
   lock: the next publisher of the scene sees row ``n`` and directory ``v<n>``, and picks ``n + 1``).
A crash before 4 leaves a ``v<n>`` directory without a row: no reader can reach it, and the next publish
skips ``n`` because it counts directories too. The unique constraint (scene, version) is the last guard:
two publishers can never both commit ``n``.

Lock scope: step 1 (copying and fsyncing megabytes) needs no lock. Call `stage_checkpoint` *before*
opening the write transaction and pass its result as ``publish(..., staged=...)``: the lock is then held
only for steps 2-4 (a manifest write, a rename, two fsyncs, one insert), so uploads do not stall behind
a copy. Without ``staged``, `publish` stages first itself, which is only lock-free if nothing ran in the
session before it (SQLite's ``BEGIN IMMEDIATE`` is issued at the session's first statement).
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.core.db import lock_scene
from server.store.objects import LocalStore, ObjectStore, as_store
from server.store.tables import ModelVersionRow, Scene
from shared import signing
from shared.checkpoint import MANIFEST, ONNX, WEIGHTS, read_manifest, sha256_file
from shared.durable import atomic_write, copy_tree, mkdtemp
from shared.schemas import FileInfo, ModelVersion
from shared.signing import DEFAULT_KEY_FILE

logger = logging.getLogger(__name__)

class RegistryError(ValueError):
    """A checkpoint that cannot be published, or a version that does not exist."""


def _stored_max_version(store: ObjectStore, scene: str) -> int:
    numbers = [int(name[1:]) for name in store.children(scene) if name.startswith("v") and name[1:].isdigit()]
    return max(numbers, default=0)


def stage_checkpoint(models: ObjectStore | Path, scene: str, ckpt_dir: Path) -> tuple[Path, dict[str, Any]]:
    """Steps 1: verify the checkpoint and copy it under a temporary name. Returns (tmp dir, manifest).

    ``models``: the model store (`server.store.objects.model_store`) or, as before, the model directory."""
    ckpt_dir = Path(ckpt_dir)
    manifest = read_manifest(ckpt_dir)
    if sha256_file(ckpt_dir / WEIGHTS) != manifest["weights_sha256"]:
        raise RegistryError(f"{ckpt_dir}: weights do not match the manifest's sha256")
    tmp = mkdtemp(as_store(models).staging_dir(scene))
    try:  # weights, ONNX, manifest and the trainer state rounds resume from
        copy_tree(ckpt_dir, tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return tmp, manifest


def sign_manifest(directory: Path, scene: str, key_path: Path, create: bool = True) -> str:
    """Sign ``directory``'s manifest.json for ``scene`` (shared.signing) into ``manifest.sig``; returns it.

    Runs inside step 2, before the rename, so a published version never lacks its signature.
    """
    key = signing.load_or_create_private_key(key_path, create=create)
    signature = signing.sign_manifest(key, scene, read_manifest(directory))
    atomic_write(Path(directory) / signing.SIGNATURE_FILE, signature.encode())
    return signature


def publish(session: Session, models: ObjectStore | Path, scene: str, ckpt_dir: Path, *, parent: int | None,
            metrics: dict[str, Any] | None = None, round_id: int | None = None,
            promote: bool = True, staged: tuple[Path, dict[str, Any]] | None = None,
            signing_key: Path | None = None, create_key: bool | None = None) -> ModelVersionRow:
    """Steps 1-4 above. ``session`` must be a write session (it holds the lock until it commits).

    ``models``: the model store (`server.store.objects.model_store`) or, as before, the model directory.
    ``staged``: the result of `stage_checkpoint`, called before that session began (see "Lock scope").
    ``signing_key``: the key file (None = ``<data dir>/signing-key.pem``, the parent of a model directory);
    ``create_key``: create it when missing (default: only when ``signing_key`` is None, as
    ``Settings.signing_key_path`` is used: a configured key must exist).
    """
    store = as_store(models)
    if signing_key is None and not isinstance(store, LocalStore):
        raise RegistryError("publishing to an object store needs signing_key (Settings.signing_key_path)")
    key_path = signing_key or store.root.parent / DEFAULT_KEY_FILE
    create = (signing_key is None) if create_key is None else create_key
    tmp, manifest = staged if staged is not None else stage_checkpoint(store, scene, ckpt_dir)
    try:
        scene_row = lock_scene(session, scene)  # held until commit: version numbers of a scene in turn
        if scene_row is None:
            raise RegistryError(f"no scene {scene!r}")
        db_max = session.scalar(select(func.max(ModelVersionRow.version)).where(ModelVersionRow.scene == scene))
        version = max(db_max or 0, _stored_max_version(store, scene)) + 1
        manifest = {**manifest, "version": version}  # lineage for the next round
        atomic_write(tmp / MANIFEST, json.dumps(manifest, indent=2).encode())
        sign_manifest(tmp, scene, key_path, create=create)
        files = {name: {"sha256": sha256_file(tmp / name), "bytes": (tmp / name).stat().st_size}
                 for name in (WEIGHTS, ONNX) if (tmp / name).is_file()}
        # local: one rename; object store: every file uploaded, the manifest and its signature last
        store.publish_dir(tmp, f"{scene}/v{version}", last=(MANIFEST, signing.SIGNATURE_FILE))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    row = ModelVersionRow(scene=scene, version=version, sha256=files[WEIGHTS]["sha256"],
                          path=f"{scene}/v{version}", parent=parent, round_id=round_id,
                          metrics=metrics or {}, files=files, manifest=manifest)
    session.add(row)
    if promote:
        scene_row.published_version = version
    session.flush()
    logger.info("published %s v%d (sha256 %s)", scene, version, row.sha256[:12])
    return row


def get_version(session: Session, scene: str, version: int) -> ModelVersionRow | None:
    return session.scalar(select(ModelVersionRow).where(ModelVersionRow.scene == scene,
                                                        ModelVersionRow.version == version))


def latest(session: Session, scene: str) -> ModelVersionRow | None:
    """The version the alias points at; the newest one when no alias was set."""
    scene_row = session.get(Scene, scene)
    if scene_row is None:
        return None
    if scene_row.published_version is not None:
        return get_version(session, scene, scene_row.published_version)
    return session.scalar(select(ModelVersionRow).where(ModelVersionRow.scene == scene)
                          .order_by(ModelVersionRow.version.desc()).limit(1))


def versions(session: Session, scene: str) -> list[ModelVersionRow]:
    return list(session.scalars(select(ModelVersionRow).where(ModelVersionRow.scene == scene)
                                .order_by(ModelVersionRow.version)))


def promote(session: Session, scene: str, version: int) -> ModelVersionRow:
    """Point the ``latest`` alias at an existing version (roll back or forward), under the scene's row lock
    (a concurrent publish moves the alias either before or after, never interleaved)."""
    scene_row = lock_scene(session, scene)
    row = get_version(session, scene, version) if scene_row is not None else None
    if row is None:
        raise RegistryError(f"scene {scene!r} has no version {version}")
    scene_row.published_version = version
    session.flush()
    return row


def checkpoint_dir(model_dir: Path, row: ModelVersionRow) -> Path:
    """The version's directory in a local model directory (`local_checkpoint` works on every store)."""
    return Path(model_dir) / row.path


def file_key(row: ModelVersionRow, name: str) -> str:
    """The store key of one file of a published version (``<scene>/v<n>/<name>``)."""
    return f"{row.path}/{name}"


def local_checkpoint(models: ObjectStore | Path, row: ModelVersionRow) -> Path:
    """A local directory with every file of the version, for `load_checkpoint` and the trainer: the version's
    own directory on a local store, a cached download (manifest last) on an object store."""
    store = as_store(models)
    if isinstance(store, LocalStore):
        return store.path(row.path)
    keys = sorted((info.key for info in store.list(row.path + "/")), key=lambda k: k.endswith(MANIFEST))
    if not keys:
        raise RegistryError(f"{store.uri(row.path)}: the version's files are missing")
    return [store.materialise(k) for k in keys][-1].parent


def to_wire(row: ModelVersionRow) -> ModelVersion:
    return ModelVersion(scene=row.scene, version=row.version, sha256=row.sha256,
                        created=row.created_at.strftime("%Y-%m-%dT%H:%M:%SZ"), parent=row.parent,
                        metrics=row.metrics or {},
                        files={k: FileInfo(**v) for k, v in row.files.items()}, manifest=row.manifest)
