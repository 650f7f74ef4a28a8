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
    LABEL_JOB,
    LABELLED,
    LEASED,
    PENDING,
    QUEUED,
    REJECTED,
    Image,
    Job,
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


def capture_time(image: Image) -> float | None:
    """Seconds since the epoch of an upload's ``captured_at`` (the API stores it as ISO 8601 with an offset;
    None when absent or, in a row from before the API checked it, unreadable)."""
    import datetime as dt

    text = (image.meta or {}).get("captured_at")
    try:
        return dt.datetime.fromisoformat(text).timestamp() if text else None
    except (TypeError, ValueError):
        return None


def _tracked(s: Session, scene: str, ids: list[int] | None) -> dict[str, list[Image]]:
    """Unused accepted labels (those of ``ids`` only, when given) with a client id and a capture time, by
    client."""
    query = select(Image).where(Image.scene == scene, *ACCEPTED_UNUSED, Image.client_id.is_not(None))
    if ids is not None:
        query = query.where(Image.id.in_(ids))
    out: dict[str, list[Image]] = {}
    for im in s.scalars(query.order_by(Image.id)):
        if capture_time(im) is not None:
            out.setdefault(im.client_id, []).append(im)
    return out


def held_ids(s: Session, scene: str, conf: dict | None = None, ids: list[int] | None = None) -> set[int]:
    """Unused labels (of ``ids``, when given) the track check must not judge yet: an upload of the same
    client within the check's ``window_s`` still waits for the teacher (an open label job), and its label
    could change the verdict. An upload whose label job failed for good is not waited for."""
    from server.teacher.track import default_conf

    window = {**default_conf, **(conf or {})}["window_s"]
    held: set[int] = set()
    for client, mine in _tracked(s, scene, ids).items():
        waiting = _waiting(s, scene, client)
        if len(waiting):
            held.update(im.id for im in mine if np.any(np.abs(waiting - capture_time(im)) <= window))
    return held


def _waiting(s: Session, scene: str, client: str) -> np.ndarray:
    """Capture times of the client's uploads still with the teacher (an open label job)."""
    return np.array([t for t in map(capture_time, s.scalars(
        select(Image).join(Job, Job.image_id == Image.id).where(
            Image.scene == scene, Image.client_id == client, Image.status == PENDING,
            Job.kind == LABEL_JOB, Job.state.in_((QUEUED, LEASED))))) if t is not None], dtype=np.float64)


def _near(times: np.ndarray, around: np.ndarray, reach: float) -> np.ndarray:
    """Which of ``times`` lie within ``reach`` of one of ``around`` (sorted)."""
    k = np.clip(np.searchsorted(around, times), 1, len(around)) if len(around) else None
    if k is None:
        return np.zeros(len(times), bool)
    return np.minimum(np.abs(times - around[k - 1]), np.abs(around[np.minimum(k, len(around) - 1)] - times)) <= reach


def track_check(s: Session, scene: str, conf: dict, extent_m: float, ids: list[int]) -> dict[str, list[int]]:
    """The track check (`server.teacher.track`) on the unused labels ``ids`` a round is about to freeze,
    inside the freezing transaction: each one with a client id and a capture time, unless held
    (`held_ids`), is compared with that client's other accepted labels around it (those earlier rounds
    used included). Returns the ids ``rejected``, ``held``, ``corrected`` and ``filled``.

    A rejected label's image becomes ``rejected`` (its label row ``accepted`` false, reason
    ``track_inconsistent``, the pose kept for inspection); a held one stays unused for a later round. With
    ``conf["complete"]`` the track completes the labels instead (`track.complete`): an off-track label
    takes the track's pose (reason ``track_corrected``, the teacher's position kept in it), and an image
    of the client that the frame gate rejected (not as blank, ``too_few_features``) within ``window_s`` of
    a judged label takes the track's pose and joins the pool (``track_filled``); only an off-track label
    without a track pose is rejected."""
    from server.teacher.track import REASON, default_conf, residuals

    conf = {**default_conf, **(conf or {})}
    held = held_ids(s, scene, conf, ids)
    out: dict[str, list[int]] = {"rejected": [], "held": sorted(held), "corrected": [], "filled": []}
    limit = conf["max_residual"] * extent_m
    for client, mine in _tracked(s, scene, ids).items():
        judged = [im for im in mine if im.id not in held]
        if not judged:
            continue
        rows = s.execute(select(Image, Label).join(Label, Label.image_id == Image.id).where(
            Image.scene == scene, Image.client_id == client, Image.status.in_((LABELLED, EVICTED)),
            Label.accepted.is_(True))).all()
        track = [(im, capture_time(im), label) for im, label in rows if capture_time(im) is not None]
        if conf["complete"]:
            _complete(s, scene, client, judged, track, conf, extent_m, out)
            continue
        position = {im.id: k for k, (im, _, _) in enumerate(track)}
        res = residuals(np.array([t for _, t, _ in track]), _positions(track), extent_m, conf,
                        targets=np.array([position[im.id] for im in judged]))
        for im in judged:
            r, label = res[position[im.id]], track[position[im.id]][2]
            if np.isfinite(r) and r > limit:
                im.status, label.accepted = REJECTED, False
                label.reason = f"{REASON}: {r:.3f} m from its neighbours' path"
                out["rejected"].append(im.id)
    return {k: sorted(v) for k, v in out.items()}


def _positions(track: list) -> np.ndarray:
    return np.array([label.t if label.t is not None else [np.nan] * 3 for _, _, label in track], dtype=np.float64)


def _complete(s: Session, scene: str, client: str, judged: list[Image], track: list, conf: dict,
              extent_m: float, out: dict[str, list[int]]) -> None:
    """`track_check` with ``complete``: one client's judged labels corrected or rejected, its frame-gate
    rejections near them filled (into ``out``)."""
    from server.teacher.track import REASON, complete

    times = np.sort(np.array([capture_time(im) for im in judged]))
    waiting = np.sort(_waiting(s, scene, client))
    gaps = [(im, t, label) for im, t, label in (
        (im, capture_time(im), label) for im, label in s.execute(
            select(Image, Label).join(Label, Label.image_id == Image.id).where(
                Image.scene == scene, Image.client_id == client, Image.status == REJECTED,
                Label.accepted.is_(False))).all())
        if t is not None and not (label.reason or "").startswith(("too_few_features", REASON))]
    # the refused frames next to a judged label and no upload still with the teacher (which could change
    # their track pose: they wait, as held labels do)
    gaps = [g for g, near, busy in zip(gaps, _near(np.array([t for _, t, _ in gaps]), times, conf["window_s"]),
                                       _near(np.array([t for _, t, _ in gaps]), waiting, conf["window_s"]),
                                       strict=True) if near and not busy]
    # only the labels that can bear on them: the whole history would be judged again at every freeze
    reach = 2 * conf["window_s"] + conf["max_gap_s"]
    track = [f for f, keep in zip(track, _near(np.array([t for _, t, _ in track]), times, reach), strict=True)
             if keep]
    frames = track + gaps
    kinds, positions, quats = complete(
        np.array([t for _, t, _ in frames]), np.concatenate([_positions(track), np.full((len(gaps), 3), np.nan)]),
        np.array([label.q if label.q is not None else [1.0, 0.0, 0.0, 0.0] for _, _, label in frames], float),
        np.array([k < len(track) for k in range(len(frames))]),
        np.array([k >= len(track) for k in range(len(frames))]), extent_m, conf)
    judged_ids = {im.id for im in judged}
    for (im, _, label), kind, p, q in zip(frames, kinds, positions, quats, strict=True):
        if kind == "filled":
            label.reason = f"track_filled: the teacher's {(label.reason or 'rejection').split(':', 1)[0]}"
            im.status, label.accepted = LABELLED, True
            label.t, label.q = [float(x) for x in p], [float(x) for x in q]
            out["filled"].append(im.id)
        elif im.id not in judged_ids or kind == "kept":
            continue  # labels of earlier rounds are frozen; a kept label stays as it is
        elif kind == "corrected":
            label.reason = f"track_corrected: the teacher's position {[round(x, 3) for x in label.t]}"
            label.t, label.q = [float(x) for x in p], [float(x) for x in q]
            out["corrected"].append(im.id)
        else:
            im.status, label.accepted = REJECTED, False
            label.reason = f"{REASON}: off its neighbours' path, and no track pose"
            out["rejected"].append(im.id)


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
