"""Uploads in the database: the image row and its label job (+ the idempotency answer, one transaction).

The bytes themselves are written first, by `server.store.blobs.put_blob`; `create_upload` then records
them. Every function takes the caller's session and leaves the commit to it (``Database.write()`` commits
on exit), so the image row, its label job and the idempotency answer commit together or not at all.

The upload route runs `create_upload` through the process's group-commit writer
(`server.store.group_commit`): many uploads' rows commit in one transaction, each in its own savepoint.
Idempotency keys (reserve, answer, drop, crash recovery): `server.store.idempotency`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from sqlalchemy import bindparam, insert, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import Session

from server.store.driver_sql import DriverStatement, prepare
from server.store.idempotency import ANSWERED, IN_FLIGHT, IdempotentRequest, KeyTakenOver, reserve_key
from server.store.tables import LABEL_JOB, PENDING, IdempotencyKey, Image, Job
from shared.schemas import ImageAccepted, ImageMetadata


@dataclass(frozen=True)
class StoredBlob:
    """What `put_blob` wrote and the image check found: everything an image row needs but the metadata."""

    sha256: str
    blob_path: str  # relative to the blob directory
    content_type: str
    size: int  # bytes
    width: int
    height: int


def create_upload(session: Session, scene: str, blob: StoredBlob, meta: ImageMetadata,
                  idempotency: IdempotentRequest | None = None) -> ImageAccepted:
    """Record an uploaded image (status pending) and queue its label job; the same bytes in the same
    scene again answer the existing image with ``duplicate: true`` and queue nothing.

    With ``idempotency`` the answer is stored on the reserved key in the same transaction. Two backends
    racing on the same bytes never raise: the image is ``INSERT … ON CONFLICT (scene, sha256) DO NOTHING
    RETURNING id``, so the loser inserts nothing and reads the winner's row.

    Statements compiled once per dialect and run on the driver's cursor (`_statements`,
    `server.store.driver_sql`): this runs once per upload inside the group-commit writer, where the engine's
    per-call work costs several times the SQL itself (docs/input.md, "Ingest").
    """
    sql = _statements(session.get_bind().dialect)
    row = sql.insert_image.execute(session, {
        "scene": scene, "sha256": blob.sha256, "blob_path": blob.blob_path, "content_type": blob.content_type,
        "bytes": blob.size, "width": blob.width, "height": blob.height, "client_id": meta.client_id,
        "metadata": meta.model_dump(mode="json", exclude_none=True)}).row  # `metadata`: `Image.meta`
    if row is not None:
        image_id = row[0]
        sql.insert_job.execute(session, {"kind": LABEL_JOB, "scene": scene, "image_id": image_id})
        answer = ImageAccepted(id=image_id, scene=scene, sha256=blob.sha256, status=PENDING, duplicate=False)
    else:
        existing_id, status = sql.find_image.execute(session, {"b_scene": scene, "b_sha256": blob.sha256}).row
        answer = ImageAccepted(id=existing_id, scene=scene, sha256=blob.sha256, status=status, duplicate=True)
    if idempotency is not None:
        answered = sql.answer_key.execute(session, {
            "b_principal": idempotency.principal, "b_key": idempotency.key, "b_owner": idempotency.owner,
            "fingerprint": idempotency.fingerprint, "response": answer.model_dump()}).rowcount
        if not answered:  # another instance took the key over (ours looked dead): roll this unit back
            raise KeyTakenOver(f"Idempotency-Key {idempotency.key!r} was taken over by another request")
    return answer


def create_keyed_upload(session: Session, scene: str, blob: StoredBlob, meta: ImageMetadata,
                        idempotency: IdempotentRequest, lease_s: float,
                        stale_s: float) -> ImageAccepted | IdempotencyKey:
    """Reserve the key and record the upload in one transaction (`create_upload` with the answer on the
    key). For a request whose body came whole before its key was reserved: if the key has a row by now (a
    request with the same key committed first), nothing is recorded and that row is returned, detached
    (`reserve_key`: in flight, or answered), for the caller to answer 409 or replay."""
    previous = reserve_key(session, idempotency.principal, idempotency.key, idempotency.owner, lease_s, stale_s)
    if previous is not None:
        return previous
    return create_upload(session, scene, blob, meta, idempotency)


@dataclass(frozen=True)
class _Statements:
    insert_image: DriverStatement  # RETURNING the new id, nothing on a duplicate
    insert_job: DriverStatement
    find_image: DriverStatement
    answer_key: DriverStatement


@functools.lru_cache(maxsize=32)
def _statements(dialect: Dialect) -> _Statements:
    """The upload's statements for an engine's dialect, compiled once (`server.store.driver_sql.prepare`)."""
    images, jobs, keys = Image.__table__, Job.__table__, IdempotencyKey.__table__
    dialect_insert = postgresql.insert if dialect.name == "postgresql" else sqlite.insert
    image_columns = ["scene", "sha256", "blob_path", "content_type", "bytes", "width", "height", "client_id",
                     "metadata"]
    return _Statements(
        insert_image=prepare(dialect_insert(images).on_conflict_do_nothing(index_elements=["scene", "sha256"])
                             .returning(images.c.id), dialect, image_columns),
        insert_job=prepare(insert(jobs), dialect, ["kind", "scene", "image_id"]),
        find_image=prepare(select(images.c.id, images.c.status).where(
            images.c.scene == bindparam("b_scene"), images.c.sha256 == bindparam("b_sha256")),
            dialect, ["b_scene", "b_sha256"]),
        answer_key=prepare(update(keys).where(keys.c.principal == bindparam("b_principal"),
                                              keys.c.key == bindparam("b_key"), keys.c.owner == bindparam("b_owner"),
                                              keys.c.state == IN_FLIGHT)
                           .values(state=ANSWERED, status_code=201),  # + fingerprint, response from the call
                           dialect, ["b_principal", "b_key", "b_owner", "fingerprint", "response"]),
    )
