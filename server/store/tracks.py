"""The track check at a round's freeze (`server.teacher.track`, scene conf ``track``): each unused label of a
client with a capture time is judged against that client's other labels around it, in the freezing
transaction (docs/teacher.md, "The track check in the server"). The pure model of the path is
`server.teacher.track`; this module reads and writes the rows it judges.
"""

from __future__ import annotations

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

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
)


def capture_time(image: Image) -> float | None:
    """Seconds since the epoch of an upload's ``captured_at`` (the API stores it as ISO 8601 with an offset;
    None when absent or, in a row from before the API checked it, unreadable)."""
    import datetime as dt

    text = (image.meta or {}).get("captured_at")
    try:
        return dt.datetime.fromisoformat(text).timestamp() if text else None
    except (TypeError, ValueError):
        return None


def _tracked(s: Session, scene: str, ids: list[int] | None) -> dict[str, list[tuple[Image, float]]]:
    """Unused accepted labels (those of ``ids`` only, when given) with a client id and a capture time, by
    client: (image, capture time) pairs."""
    query = select(Image).where(Image.scene == scene, *ACCEPTED_UNUSED, Image.client_id.is_not(None))
    if ids is not None:
        query = query.where(Image.id.in_(ids))
    out: dict[str, list[tuple[Image, float]]] = {}
    for im in s.scalars(query.order_by(Image.id)):
        if (t := capture_time(im)) is not None:
            out.setdefault(im.client_id, []).append((im, t))
    return out


def held_ids(s: Session, scene: str, conf: dict | None = None, ids: list[int] | None = None) -> set[int]:
    """Unused labels (of ``ids``, when given) the track check must not judge yet: an upload of the same
    client within the check's ``window_s`` still waits for the teacher (an open label job), and its label
    could change the verdict. An upload whose label job failed for good is not waited for."""
    from server.teacher.track import default_conf

    window = {**default_conf, **(conf or {})}["window_s"]
    tracked = _tracked(s, scene, ids)
    return _held(tracked, _waiting_of(s, scene, tracked), window)


def _held(tracked: dict[str, list[tuple[Image, float]]], waiting: dict[str, np.ndarray], window: float) -> set[int]:
    held: set[int] = set()
    for client, mine in tracked.items():
        times = np.array([t for _, t in mine])
        held.update(im.id for (im, _), near in zip(mine, _near(times, waiting[client], window), strict=True)
                    if near)
    return held


def _waiting_of(s: Session, scene: str, tracked: dict[str, list]) -> dict[str, np.ndarray]:
    """`_waiting` of every tracked client, read once per check."""
    return {client: _waiting(s, scene, client) for client in tracked}


def _waiting(s: Session, scene: str, client: str) -> np.ndarray:
    """Capture times (sorted) of the client's uploads still with the teacher (an open label job)."""
    return np.sort(np.array([t for t in map(capture_time, s.scalars(
        select(Image).join(Job, Job.image_id == Image.id).where(
            Image.scene == scene, Image.client_id == client, Image.status == PENDING,
            Job.kind == LABEL_JOB, Job.state.in_((QUEUED, LEASED))))) if t is not None], dtype=np.float64))


def _near(times: np.ndarray, around: np.ndarray, reach: float) -> np.ndarray:
    """Which of ``times`` lie within ``reach`` of one of ``around`` (sorted)."""
    if not len(around):
        return np.zeros(len(times), bool)
    after = np.minimum(np.searchsorted(around, times), len(around) - 1)  # the first at or after, or the last
    before = np.maximum(after - 1, 0)
    return np.minimum(np.abs(times - around[before]), np.abs(times - around[after])) <= reach


def _labelled(s: Session, scene: str, client: str, statuses: tuple[str, ...], accepted: bool) -> list[tuple]:
    """The client's (image, capture time, label) with a capture time, images in ``statuses``."""
    rows = s.execute(select(Image, Label).join(Label, Label.image_id == Image.id).where(
        Image.scene == scene, Image.client_id == client, Image.status.in_(statuses),
        Label.accepted.is_(accepted))).all()
    return [(im, t, label) for im, label in rows if (t := capture_time(im)) is not None]


def track_check(s: Session, scene: str, conf: dict, extent_m: float, ids: list[int]) -> dict[str, list[int]]:
    """The track check (`server.teacher.track`) on the unused labels ``ids`` a round is about to freeze,
    inside the freezing transaction: each one with a client id and a capture time, unless held
    (`held_ids`), is compared with that client's other accepted labels around it (those earlier rounds
    used included). Returns the ids ``rejected``, ``held``, ``corrected`` and ``filled``.

    With ``conf["complete"]`` (the default) the track completes the labels (`track.complete`): an off-track
    label takes the track's pose (reason ``track_corrected``, the teacher's position kept in it), and an
    image of the client that the frame gate rejected (not as blank, ``too_few_features``) within
    ``window_s`` of a judged label takes the track's pose and joins the pool (``track_filled``). An
    off-track label without a track pose (reject-only: every off-track label) is rejected: its image
    becomes ``rejected``, its label row ``accepted`` false with reason ``track_inconsistent`` (the pose kept
    for inspection). A held label stays unused for a later round."""
    from server.teacher.track import default_conf

    conf = {**default_conf, **(conf or {})}
    tracked = _tracked(s, scene, ids)
    waiting = _waiting_of(s, scene, tracked)
    held = _held(tracked, waiting, conf["window_s"])
    out: dict[str, list[int]] = {"rejected": [], "held": sorted(held), "corrected": [], "filled": []}
    for client, mine in tracked.items():
        judged = [(im, t) for im, t in mine if im.id not in held]
        if judged:
            _judge_client(s, scene, client, judged, waiting[client], conf, extent_m, out)
    return {k: sorted(v) for k, v in out.items()}


def _positions(track: list) -> np.ndarray:
    return np.array([label.t if label.t is not None else [np.nan] * 3 for _, _, label in track], dtype=np.float64)


def _judge_client(s: Session, scene: str, client: str, judged: list[tuple[Image, float]], waiting: np.ndarray,
                  conf: dict, extent_m: float, out: dict[str, list[int]]) -> None:
    """`track_check` for one client: its judged labels kept, corrected or rejected, its frame-gate
    rejections near them filled (into ``out``)."""
    from server.teacher.track import REASON, complete, fillable

    times = np.sort(np.array([t for _, t in judged]))
    gaps = []
    if conf["complete"]:
        gaps = [g for g in _labelled(s, scene, client, (REJECTED,), accepted=False) if fillable(g[2].reason)]
        # the refused frames next to a judged label and no upload still with the teacher (which could
        # change their track pose: they wait, as held labels do)
        gap_times = np.array([t for _, t, _ in gaps])
        gaps = [g for g, near, busy in zip(gaps, _near(gap_times, times, conf["window_s"]),
                                           _near(gap_times, waiting, conf["window_s"]), strict=True)
                if near and not busy]
    # only the labels that can bear on them: the whole history would be judged again at every freeze
    reach = 2 * conf["window_s"] + conf["max_gap_s"]
    track = _labelled(s, scene, client, (LABELLED, EVICTED), accepted=True)
    track = [f for f, keep in zip(track, _near(np.array([t for _, t, _ in track]), times, reach), strict=True)
             if keep]
    frames = track + gaps
    kinds, positions, quats = complete(
        np.array([t for _, t, _ in frames]), np.concatenate([_positions(track), np.full((len(gaps), 3), np.nan)]),
        np.array([label.q if label.q is not None else [1.0, 0.0, 0.0, 0.0] for _, _, label in frames], float),
        np.array([k < len(track) for k in range(len(frames))]),
        np.array([k >= len(track) for k in range(len(frames))]), extent_m, conf)
    judged_ids = {im.id for im, _ in judged}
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
            label.reason = f"{REASON}: off its neighbours' path" + (", and no track pose" if conf["complete"] else "")
            out["rejected"].append(im.id)
