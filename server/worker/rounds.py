"""One round job: freeze → train → evaluate → publish gate → publish.

1. **freeze** (`server.store.rounds.freeze`, first claim only): the round row with its new images, the
   reservoir's decision on them and the pool it trains on; evicted blobs are deleted after that commits;
2. **train** (`server.training.rounds.run_round`): ``ceil(N·b/batch)`` iterations over S ∪ pool from the
   base version; skipped when a previous holder of the job already wrote the checkpoint;
3. **evaluate** the base version and the new checkpoint on the validation chunks of the scene's split;
4. **publish gate** (`publish_gate`): publish only if the validation error did not regress;
5. **publish** (`server.store.registry.publish`) and finish the round and its job in one transaction,
   only while the lease is still ours.
"""

from __future__ import annotations

import logging
import math
import time
import traceback
from typing import Any

from server.core.config import Settings
from server.core.db import lock_scene
from server.store import jobs, pool, registry
from server.store import rounds as round_rows
from server.store.blobs import blob_path
from server.store.jobs import LeaseLost
from server.store.objects import blob_store, model_store
from server.store.tables import DONE, Job, Round

logger = logging.getLogger(__name__)


def publish_gate(before: dict[str, float], after: dict[str, float], settings: Settings) -> tuple[bool, str]:
    """Publish only if the validation error did not regress beyond the tolerance (position and rotation).

    (Not the teacher's label gate, `server.teacher.gate`, which decides whether a label is trusted.)"""
    if not before.get("n") or not after.get("n") or math.isnan(before["median_m"]):
        return True, "no validation frames: published ungated"
    limit_m = before["median_m"] * (1 + settings.publish_tolerance) + settings.publish_slack_m
    limit_deg = before["median_deg"] * (1 + settings.publish_tolerance) + settings.publish_slack_deg
    numbers = (f"validation median {before['median_m']:.3f} m {before['median_deg']:.2f} deg -> "
               f"{after['median_m']:.3f} m {after['median_deg']:.2f} deg")
    if after["median_m"] > limit_m or after["median_deg"] > limit_deg:
        return False, f"regressed: {numbers} (limit {limit_m:.3f} m {limit_deg:.2f} deg)"
    return True, f"ok: {numbers}"


def run_round_job(worker, job: Job, renewing) -> None:
    """Run ``job`` for ``worker`` (a `server.worker.loop.Worker`) while ``renewing`` holds its lease."""
    started, outcome = time.perf_counter(), "failed"
    try:
        round_row = freeze(worker, job)
        if round_row is None:
            return  # skipped: nothing to train, no duration
        outcome = _run(worker, job, round_row, renewing)
    except LeaseLost:
        outcome = "lease_lost"
        worker.metrics.lease_losses.labels("round").inc()
        logger.warning("lease on round job %d lost; another worker has it", job.id)
    except Exception as e:
        logger.exception("round job %d failed", job.id)
        with worker.db.session() as s:
            round_id = s.get(Job, job.id).round_id
            if round_id is not None and jobs.is_last_attempt(s, job.id, worker.id, worker.settings.max_attempts):
                round_rows.fail(s, round_id, f"{type(e).__name__}: {e}")
            jobs.release(s, job.id, worker.id, traceback.format_exc(), worker.settings.max_attempts)
    worker.metrics.round_seconds.labels(job.scene, outcome).observe(time.perf_counter() - started)


def freeze(worker, job: Job) -> Round | None:
    """The job's round row: created on first claim (freezing its inputs), reused on re-claim."""
    ctx = worker.scene(job.scene)  # loaded (a dataset read, on a cold worker) before the write lock is taken
    track = (ctx.track, ctx.extent_m) if ctx.track is not None else None
    with worker.db.write() as s:
        # the scene row, then the job row (FOR UPDATE on PostgreSQL; the order every round path takes): a
        # worker that took over an expired lease waits here, then sees this one's round row or its loss
        lock_scene(s, job.scene)
        db_job = s.get(Job, job.id, with_for_update=True, populate_existing=True)
        if not jobs.owns(s, job.id, worker.id):
            raise LeaseLost()
        if db_job.round_id is not None:
            row = s.get(Round, db_job.round_id)
            row.worker_id = worker.id  # re-claimed: this worker runs it now
            s.flush()
            s.expunge(row)
            return row
        base = registry.latest(s, job.scene)
        row = round_rows.freeze(s, db_job, base.version, worker.settings.replay_capacity,
                                worker_id=worker.id, track=track) if base else None
        if row is None:
            jobs.finish(s, job.id, worker.id, DONE,
                        "skipped: " + ("no published version" if base is None else "no new labelled images"))
            return None
        s.expunge(row)
    gone = pool.delete_evicted_blobs(worker.db, blob_store(worker.settings))  # after the freeze is durable
    if gone:
        logger.info("round %d of %s: deleted %d evicted images' blobs", row.id, job.scene, gone)
    return row


def samples(worker, ctx, round_row: Round):
    """S (ground truth of the split's training frames) and the round's teacher-labelled pool."""
    from server.training.samples import Sample, samples_from_frames
    from shared.geometry import Pose

    labelled = samples_from_frames(ctx.train_frames, "gt")
    with worker.db.session() as s:
        rows = pool.round_samples(s, round_row)
    blobs = blob_store(worker.settings)  # a local file per blob: the store's own, or a cached download
    teacher = [Sample(blob_path(blobs, p).resolve(), Pose(t, q), ctx.data_scene, "teacher") for p, t, q in rows]
    return labelled, teacher


def _run(worker, job: Job, round_row: Round, renewing) -> str:
    """Train, evaluate, gate, publish; the outcome: published | not_published."""
    from server.training.evaluate import evaluate_model
    from server.training.rounds import run_round
    from shared.checkpoint import load_checkpoint, read_manifest

    ctx = worker.scene(job.scene)
    with worker.db.session() as s:
        base = registry.get_version(s, job.scene, round_row.base_version)
        s.expunge(base)
    models = model_store(worker.settings)
    base_dir = registry.local_checkpoint(models, base)  # downloaded to the cache dir from an object store
    out_dir = worker.settings.work_dir / "rounds" / f"{round_row.id}"
    labelled, teacher = samples(worker, ctx, round_row)
    worker.heartbeat(f"round {round_row.id} of {job.scene}: training")
    done = (out_dir / "manifest.json").is_file() and read_manifest(out_dir).get("parent_sha256") == base.sha256
    if done:  # a previous holder finished training and died before publishing
        manifest = read_manifest(out_dir)
        result = {"iterations": manifest["iterations"], "loss": manifest["round"]["loss_last"],
                  "manifest": manifest}
    else:
        conf = {"processes": worker.settings.round_processes, **worker.settings.round_conf, **ctx.round_conf}
        result = run_round(base_dir, labelled, teacher, round_row.num_new, out_dir, conf,
                           progress=lambda i, n, st: renewing.check())
    renewing.check()

    worker.heartbeat(f"round {round_row.id} of {job.scene}: evaluating")
    base_model, base_manifest = load_checkpoint(base_dir)
    new_model, _ = load_checkpoint(out_dir)
    before = evaluate_model(base_model, ctx.validation, base_manifest["preprocess"])
    after = evaluate_model(new_model, ctx.validation, result["manifest"]["preprocess"])
    ok, reason = publish_gate(before, after, worker.settings)
    logger.info("round %d of %s: %s", round_row.id, job.scene, reason)

    # copy + fsync the files before the write transaction: uploads are not held up by the lock meanwhile
    staged = registry.stage_checkpoint(models, job.scene, out_dir) if ok else None
    with worker.db.write() as s:
        if not jobs.owns(s, job.id, worker.id):
            raise LeaseLost()
        version = None
        if ok:
            version = registry.publish(s, models, job.scene, out_dir, parent=base.version,
                                       round_id=round_row.id, metrics={"validation": after, "round": round_row.id},
                                       staged=staged, signing_key=worker.settings.signing_key_path,
                                       create_key=worker.settings.signing_key is None)
        round_rows.finish(s, round_row.id, published=ok, reason=reason, iterations=int(result["iterations"]),
                          loss=_float(result.get("loss")), budget_b=_float(result["manifest"].get("budget_b")),
                          num_pool=len(teacher), val_before=before, val_after=after,
                          version=version.version if version is not None else None, worker_id=worker.id)
        if not jobs.finish(s, job.id, worker.id, DONE):  # the same statement checks the owner: a lease
            raise LeaseLost()  # lost since `owns` rolls the whole transaction back (no second version)
    if not done:  # trained here (not by a previous holder of the job)
        worker.metrics.iterations.labels(job.scene).inc(int(result["iterations"]))
    if version is not None:
        worker.metrics.published.labels(job.scene).inc()
    return "published" if ok else "not_published"


def _float(x: Any) -> float | None:
    return float(x) if x is not None else None
