"""Round rows: queued (a job), frozen (the row with its inputs), finished (published, not, or failed).

Races (docs/server.md, "Concurrency"): `queue` and `freeze` lock the scene row first (`lock_scene`), so on
PostgreSQL two API servers or workers take turns exactly as SQLite's single writer does; the partial unique
index ``uq_jobs_open_round`` backs `queue` up (a second open round job of a scene cannot exist, whoever
inserts it), and its loser reads the winner's job.

A round's inputs are decided once, in the transaction that creates its row: the new images it reveals
(``image_ids``, N = ``num_new``), the reservoir's decision on them (`server.store.pool.admit`) and the
pool it trains on (``sample_ids``). A re-claimed round job reads them back, so it runs on the same inputs.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.core.db import lock_scene
from server.store import jobs, pool, tracks
from server.store.pool import Capacity
from server.store.tables import ROUND_JOB, Image, Job, Round, RoundState, Scene, utcnow


def queue(s: Session, scene: str, trigger: str) -> tuple[Job, bool]:
    """Queue a round job for the scene unless one is open (queued or running): (the job, whether new).

    Under the scene's row lock; should another path insert an open round job meanwhile (the index
    ``uq_jobs_open_round`` refuses the second), the answer is that job, ``False``."""
    lock_scene(s, scene)
    job = jobs.open_round_job(s, scene)
    if job is not None:
        return job, False
    job = Job(kind=ROUND_JOB, scene=scene, params={"trigger": trigger})
    try:
        with s.begin_nested():
            s.add(job)
            s.flush()
    except IntegrityError:
        winner = jobs.open_round_job(s, scene)
        if winner is None:  # not the open-round index: a real integrity error
            raise
        return winner, False
    return job, True


def freeze(s: Session, job: Job, base_version: int, capacity: Capacity,
           worker_id: str | None = None, track: tuple[dict, float] | None = None) -> Round | None:
    """The round row of a job's first claim: its new images frozen, the reservoir updated, its pool fixed.
    None when there is nothing new (the caller finishes the job as skipped).

    ``track`` (the scene's track-check conf and its extent in metres; None: off): first the unused labels
    go through `tracks.track_check`: its rejections leave the pool, its held labels wait for a later round,
    its corrected labels carry the track's pose and its filled images join this round. Under the scene's
    row lock (the caller holds the job's): two round jobs of one scene never freeze the same images, and the
    reservoir's counter on the scene row is updated by one transaction at a time."""
    lock_scene(s, job.scene)
    new_ids = pool.unused_ids(s, job.scene)  # read once: on PostgreSQL a label may land meanwhile
    if track is not None and new_ids:
        done = tracks.track_check(s, job.scene, *track, new_ids)
        out = set(done["rejected"]) | set(done["held"])
        new_ids = sorted({i for i in new_ids if i not in out} | set(done["filled"]))
        db_job = s.get(Job, job.id)  # what the check did, on the job (the dashboard's job list shows params)
        db_job.params = {**(db_job.params or {}), **{f"track_{k}": len(v) for k, v in done.items()}}
    if not new_ids:
        return None
    row = Round(scene=job.scene, trigger=(job.params or {}).get("trigger", "auto"), base_version=base_version,
                image_ids=list(new_ids), num_new=len(new_ids), worker_id=worker_id)
    s.add(row)
    s.flush()
    for image in s.scalars(select(Image).where(Image.id.in_(new_ids))):
        image.round_id = row.id
    pool.admit(s, s.get(Scene, job.scene), new_ids, capacity)
    s.flush()
    row.sample_ids = pool.members_ids(s, job.scene)
    s.get(Job, job.id).round_id = row.id
    s.flush()
    return row


def finish(s: Session, round_id: int, *, published: bool, reason: str, iterations: int, loss: float | None,
           budget_b: float | None, num_pool: int, val_before: dict[str, Any], val_after: dict[str, Any],
           version: int | None = None, worker_id: str | None = None) -> Round:
    """Record a trained round's outcome: published as ``version``, or refused by the publish gate, by
    ``worker_id`` (kept as it was when None)."""
    r = s.get(Round, round_id)
    r.worker_id = worker_id or r.worker_id
    r.iterations, r.loss, r.budget_b = iterations, loss, budget_b
    r.num_pool = num_pool
    r.val_before, r.val_after, r.reason, r.finished_at = val_before, val_after, reason, utcnow()
    r.state = RoundState.PUBLISHED if published else RoundState.NOT_PUBLISHED
    r.published, r.version = published, version
    return r


def fail(s: Session, round_id: int, reason: str) -> None:
    """A round whose job used up its attempts."""
    r = s.get(Round, round_id)
    r.state, r.reason, r.finished_at = RoundState.FAILED, reason, utcnow()
