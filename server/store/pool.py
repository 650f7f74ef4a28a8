"""The pool of a scene: the teacher-labelled images rounds learn from, and the reservoir that bounds it.

An uploaded image moves ``pending`` → ``labelled`` (accepted: in the pool) or ``rejected``. A labelled
image is *unused* (Δ of the next round) until a round freezes it (``images.round_id``), *used* after.
With ``CONDO_REPLAY_CAPACITY`` set, the paper's reservoir (Algorithm R, `server.training.replay`) decides
which accepted images the scene keeps: when a round freezes its new images they are fed to the
reservoir, each dropped image (a new one, or the old one whose slot a new one takes) becomes ``evicted``,
leaves the pool, and its blob is deleted once no unfinished round references it. Rounds train on
S ∪ the pool (their frozen ``rounds.sample_ids``).

The reservoir is durable and deterministic: its counter is ``scenes.replay_seen``, each member's slot is
``images.replay_slot``, and every draw comes from an RNG keyed by (scene, image sha256, position in the
stream), so the decision does not depend on which worker makes it or when; it is made once, in the
transaction that creates the round row, and a re-run round reads it back.
"""

from __future__ import annotations

import zlib
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from server.core.db import Database
from server.store.blobs import delete_unless_referenced
from server.store.objects import ObjectStore
from server.store.tables import (
    ACCEPTED_UNUSED,
    EVICTED,
    LABELLED,
    Image,
    Label,
    Round,
    RoundState,
    Scene,
    utcnow,
)
from server.training.replay import fraction_take, reservoir_slot

Capacity = int | float | None  # a count, a fraction of all accepted labels seen, or unbounded


def counts(s: Session, scene: str) -> dict[str, int]:
    """Images of the scene by status (pending, labelled, rejected, evicted)."""
    out = {"pending": 0, "labelled": 0, "rejected": 0}  # and "evicted" once the reservoir dropped one
    for status, n in s.execute(select(Image.status, func.count()).where(Image.scene == scene)
                               .group_by(Image.status)):
        out[status] = n
    return out


def unused_ids(s: Session, scene: str) -> list[int]:
    """Δ of the next round: accepted images no round has frozen yet, oldest first."""
    return list(s.scalars(select(Image.id).where(Image.scene == scene, *ACCEPTED_UNUSED).order_by(Image.id)))


def num_unused(s: Session, scene: str) -> int:
    return int(s.scalar(select(func.count()).select_from(Image).where(Image.scene == scene, *ACCEPTED_UNUSED)))


def buffer_stats(s: Session, scene: Scene, capacity: Capacity) -> dict[str, Any]:
    """The dashboard's numbers: images in the pool that rounds have used (the buffer), the capacity now,
    evicted images and how many of their blobs are gone, accepted labels the reservoir has seen."""
    used = s.scalar(select(func.count()).select_from(Image).where(
        Image.scene == scene.name, Image.status == LABELLED, Image.round_id.is_not(None)))
    evicted = s.scalar(select(func.count()).select_from(Image).where(
        Image.scene == scene.name, Image.status == EVICTED))
    deleted = s.scalar(select(func.count()).select_from(Image).where(
        Image.scene == scene.name, Image.status == EVICTED, Image.blob_deleted_at.is_not(None)))
    return {"buffer_size": int(used or 0), "buffer_capacity": _limit(capacity, scene.replay_seen),
            "evicted": int(evicted or 0), "evicted_blobs_deleted": int(deleted or 0), "seen": scene.replay_seen}


def _limit(capacity: Capacity, seen: int) -> int | None:
    if capacity is None:
        return None
    return int(capacity) if isinstance(capacity, int) else int(round(capacity * seen))


def _rng(scene: str, sha256: str, position: int) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(scene.encode()), int(sha256[:16], 16), position])


def admit(s: Session, scene: Scene, new_ids: list[int], capacity: Capacity) -> list[int]:
    """Feed a round's new images to the scene's reservoir (inside the caller's transaction, the one that
    freezes the round). Returns the ids evicted; unbounded (``capacity`` None) keeps everything."""
    new = list(s.scalars(select(Image).where(Image.id.in_(new_ids)).order_by(Image.sha256)))  # content order
    seen_before = scene.replay_seen
    scene.replay_seen = seen_before + len(new)
    if capacity is None:
        return []
    members = list(s.scalars(select(Image).where(Image.scene == scene.name, Image.status == LABELLED,
                                                 Image.round_id.is_not(None), Image.id.not_in(new_ids))
                             .order_by(Image.sha256)))
    evicted: list[Image] = []
    if isinstance(capacity, float):
        take = fraction_take(len(new), len(members), scene.replay_seen, capacity)
        keys = [_rng(scene.name, im.sha256, seen_before + i + 1).random() for i, im in enumerate(new)]
        kept = sorted(np.argsort(keys, kind="stable")[:take].tolist())
        for rank, i in enumerate(kept):
            new[i].replay_slot = len(members) + rank
        evicted = [im for i, im in enumerate(new) if i not in set(kept)]
    else:
        slots: dict[int, Image] = {}
        loose = []
        for im in members:  # members from before the limit was set have no slot: they fill the first ones
            (slots.__setitem__(im.replay_slot, im) if im.replay_slot is not None else loose.append(im))
        for im in loose:
            free = next(k for k in range(len(slots) + 1) if k not in slots)
            im.replay_slot, slots[free] = free, im
        while len(slots) > capacity:  # a limit lowered below what is kept: drop the highest slots
            evicted.append(slots.pop(max(slots)))
        for i, im in enumerate(new):
            position = seen_before + i + 1
            slot = reservoir_slot(position, len(slots), capacity, _rng(scene.name, im.sha256, position))
            if slot is None:
                evicted.append(im)
                continue
            if slot in slots:
                evicted.append(slots[slot])
            im.replay_slot, slots[slot] = slot, im
    for im in evicted:
        im.status, im.replay_slot = EVICTED, None
    return [im.id for im in evicted]


def members_ids(s: Session, scene: str) -> list[int]:
    """The pool rounds train on: accepted images a round has frozen and the reservoir kept."""
    return list(s.scalars(select(Image.id).where(Image.scene == scene, Image.status == LABELLED,
                                                 Image.round_id.is_not(None)).order_by(Image.id)))


def round_samples(s: Session, round_row: Round) -> list[tuple[str, list, list]]:
    """(blob path, t, q) of a round's teacher-labelled samples, in content order: concurrent clients
    upload in any order, and the round's batches (index draws over the list) must depend on which images
    it has, not on when they came."""
    query = select(Image.blob_path, Label.t, Label.q).join(Label, Label.image_id == Image.id)
    if round_row.sample_ids is not None:
        query = query.where(Image.id.in_(round_row.sample_ids))
    else:  # a round from before the pool was frozen with it: every accepted label up to the round
        query = query.where(Image.scene == round_row.scene, Image.round_id <= round_row.id,
                            Image.status == LABELLED, Label.accepted.is_(True))
    return [tuple(r) for r in s.execute(query.order_by(Image.sha256)).all()]


def referenced_ids(s: Session) -> tuple[set[int], int | None]:
    """Images unfinished rounds train on: their frozen sample ids, and the highest id of an unfinished round
    without a frozen set (it reads every image up to it)."""
    ids, legacy = set(), None
    for rid, sample_ids in s.execute(select(Round.id, Round.sample_ids).where(Round.state == RoundState.RUNNING)):
        if sample_ids is None:
            legacy = max(legacy or 0, rid)
        else:
            ids.update(sample_ids)
    return ids, legacy


def delete_evicted_blobs(db: Database, blobs: ObjectStore | Path) -> int:
    """Delete the files (``blobs``: the blob store, or its directory) of evicted images that no unfinished
    round references and no other image row may still need (blobs are content-addressed, so another scene's
    row, or an upload committing right now, can share one: `server.store.blobs.delete_unless_referenced`).
    Returns how many rows gave up their blob (deleted, or left to the rows that share it).

    No file or object-store call runs inside a write transaction (uploads would wait behind it): the
    candidates come from one read, each delete's checks are fresh reads, and one short write marks the rows.
    A crash in between leaves rows unmarked whose files may be gone; the next call deletes nothing twice
    (a missing file counts as deleted) and marks them then."""
    with db.session() as s:
        referenced, legacy = referenced_ids(s)
        candidates = s.execute(select(Image.id, Image.blob_path, Image.round_id).where(
            Image.status == EVICTED, Image.blob_deleted_at.is_(None))).all()

    def in_use(image_id: int, round_id: int | None) -> bool:
        return image_id in referenced or (legacy is not None and round_id is not None and round_id <= legacy)

    def needed_by_another(image_id: int, path: str) -> bool:
        with db.session() as s:
            others = s.execute(select(Image.id, Image.status, Image.round_id).where(
                Image.blob_path == path, Image.id != image_id, Image.blob_deleted_at.is_(None))).all()
        return any(status != EVICTED or in_use(i, r) for i, status, r in others)

    released = []
    for image_id, path, round_id in candidates:
        if in_use(image_id, round_id):
            continue
        delete_unless_referenced(blobs, path, lambda i=image_id, p=path: needed_by_another(i, p))
        released.append(image_id)
    if released:
        with db.write() as s:
            s.execute(update(Image).where(Image.id.in_(released), Image.blob_deleted_at.is_(None))
                      .values(blob_deleted_at=utcnow()))
    return len(released)
