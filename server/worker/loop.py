"""The worker's loop and leases: heartbeat -> a round job, if one is claimable -> a batch of label jobs ->
queue a round for every scene with enough unused accepted labels.

All work is held under leases (server.store.jobs): a worker killed at any point loses nothing, its jobs
are claimed again when their lease runs out, and a round re-run reuses its round row and its inputs
(server.store.rounds), so its result is the same.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid

from sqlalchemy import func, select

from server.core.config import Settings
from server.core.db import Database, check_at_head
from server.core.logging import bind_worker
from server.core.metrics import WorkerMetrics
from server.store import gc, jobs, pool, rounds, tracks
from server.store.jobs import LeaseLost
from server.store.tables import LABEL_JOB, ROUND_JOB, Job, Scene, WorkerHeartbeat, host_path, utcnow
from server.worker import labelling
from server.worker import rounds as round_lifecycle

logger = logging.getLogger(__name__)


class SceneContext:
    """What the worker needs of a scene, loaded once: dataset, its split (S, validation), teacher."""

    def __init__(self, scene: Scene, settings: Settings):
        from server.data.scans import load_dataset, split

        self.name = scene.name
        self.data_scene = (scene.conf or {}).get("data_scene") or scene.name
        # stored relative to the configured roots (absolute ones, from older rows, as they are)
        self.dataset = load_dataset(host_path(scene.dataset_dir, settings.datasets_dir))
        self.map_path = host_path(scene.map_path, settings.data_dir) if scene.map_path else None
        self.split = split(self.dataset, self.data_scene, scene.split_seed)  # the seed the scene was set up with
        self.train_frames, self.validation = self.split.train, self.split.validation
        self.round_conf = (scene.conf or {}).get("round_conf", {})
        self.track = (scene.conf or {}).get("track")  # the track check's conf (`server.teacher.track`; None: off)
        self._scene = scene
        self._teacher = None

    @property
    def extent_m(self) -> float:
        """The scene's extent, the scale of the track check's threshold (read only where the check runs)."""
        return self.dataset.scene_extent_m[self.data_scene]

    @property
    def teacher(self):
        if self._teacher is None:
            from server.teacher.teachers import load_teacher

            self._teacher = load_teacher(self._scene.teacher_kind, map_path=self.map_path,
                                         dataset=self.dataset, conf=self._scene.teacher_conf)
        return self._teacher


class Worker:
    def __init__(self, settings: Settings, db: Database | None = None, worker_id: str | None = None):
        self.settings = settings
        self.id = worker_id or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        bind_worker(self.id)  # every log line of this process names the worker (server.core.logging)
        self.db = db or Database(settings.db_url)
        check_at_head(self.db.engine)
        self.metrics = WorkerMetrics(self.id)  # served by `serve_metrics` (CONDO_WORKER_METRICS_PORT)
        self._scenes: dict[str, SceneContext] = {}
        self._started = utcnow()
        self._gc_at = 0.0  # monotonic time of the last retention run (server.store.gc)

    # --- bookkeeping ---

    def heartbeat(self, state: str) -> None:
        with self.db.write() as s:
            row = s.get(WorkerHeartbeat, self.id)
            if row is None:
                row = WorkerHeartbeat(worker_id=self.id, hostname=socket.gethostname(), pid=os.getpid(),
                                      started_at=self._started)
                s.add(row)
            row.state, row.beat_at = state[:500], utcnow()

    def scene(self, name: str) -> SceneContext:
        if name not in self._scenes:
            with self.db.session() as s:
                row = s.get(Scene, name)
                s.expunge(row)
            self._scenes[name] = SceneContext(row, self.settings)
        return self._scenes[name]

    # --- the loop ---

    def serve_metrics(self, port: int | None = None) -> int:
        """Serve this worker's Prometheus metrics (server.core.metrics) on ``port`` (default: the setting)."""
        port = self.settings.worker_metrics_port if port is None else port
        bound = self.metrics.serve(port, self.settings.worker_metrics_addr)
        logger.info("metrics on http://%s:%d/metrics", self.settings.worker_metrics_addr, bound)
        return bound

    def run(self, stop: threading.Event | None = None, max_steps: int | None = None) -> None:
        stop = stop or threading.Event()
        logger.info("worker %s started (data %s)", self.id, self.settings.data_dir)
        if self.settings.worker_metrics_port is not None:
            self.serve_metrics()
        steps = 0
        try:
            while not stop.is_set() and (max_steps is None or steps < max_steps):
                did = self.step()
                steps += 1
                if not did:
                    stop.wait(self.settings.poll_s)
            self.heartbeat("stopped")
        finally:
            self.metrics.close()

    def step(self) -> bool:
        """One look at the queue; True when it did some work."""
        self.heartbeat("idle")
        self.expire()
        self.collect_garbage()
        with self.db.session() as s:
            round_jobs = jobs.claim(s, ROUND_JOB, self.id, self.settings.lease_s, 1, self.settings.max_attempts)
        if round_jobs:
            self.run_round_job(round_jobs[0])
            return True
        with self.db.session() as s:
            label_jobs = jobs.claim(s, LABEL_JOB, self.id, self.settings.lease_s, self.settings.label_batch,
                                    self.settings.max_attempts)
        for job in label_jobs:
            self.label(job)
        queued = self.queue_rounds() if self.settings.auto_rounds else 0
        return bool(label_jobs or queued)

    def expire(self) -> int:
        """Fail the jobs whose worker died on their last attempt (and their rounds): nothing stays leased."""
        with self.db.write() as s:
            dead = jobs.expire(s, self.settings.max_attempts)
        for job in dead:
            logger.warning("job %d (%s of %s) failed: %s", job.id, job.kind, job.scene, job.error)
        return len(dead)

    def collect_garbage(self) -> None:
        """The retention steps (server.store.gc) every ``gc_interval_s``; an error is logged, never fatal."""
        interval = self.settings.gc_interval_s
        if interval <= 0 or time.monotonic() - self._gc_at < interval:
            return
        self._gc_at = time.monotonic()
        try:
            gc.collect(self.db, self.settings)
        except Exception:
            logger.exception("retention run failed; next try in %.0f s", interval)

    def label(self, job: Job) -> None:
        labelling.label(self, job)

    def run_round_job(self, job: Job) -> None:
        with self.db.session() as s:
            if not jobs.start(s, job.id, self.id, self.settings.lease_s):
                self.metrics.lease_losses.labels("round").inc()
                return
        renewing = LeaseRenewer(self, job)
        renewing.start()
        try:
            round_lifecycle.run_round_job(self, job, renewing)
        finally:
            renewing.stop()

    def queue_rounds(self) -> int:
        """A round job for every scene with enough new accepted labels and none open."""
        queued = 0
        with self.db.write() as s:
            for scene, conf in s.execute(select(Scene.name, Scene.conf)).all():
                unused = pool.num_unused(s, scene)
                track = (conf or {}).get("track")
                if track is not None and unused >= self.settings.round_min_new:
                    unused -= len(tracks.held_ids(s, scene, track))  # the freeze would leave them for later
                if unused >= self.settings.round_min_new and rounds.queue(s, scene, "auto")[1]:
                    queued += 1
                    logger.info("queued a round for %s (%d new labels)", scene, unused)
        return queued


class LeaseRenewer:
    """Renews a round job's lease from a thread while training runs; `check()` raises once it is lost."""

    def __init__(self, worker: Worker, job: Job):
        self.worker, self.job = worker, job
        self._stop = threading.Event()
        self.lost = False
        self._thread = threading.Thread(target=self._loop, daemon=True, name=f"lease-{job.id}")

    def start(self) -> None:
        self._thread.start()

    def _loop(self) -> None:
        interval = max(0.2, self.worker.settings.lease_s / 3)
        while not self._stop.wait(interval):
            try:
                with self.worker.db.session() as s:
                    if not jobs.renew(s, self.job.id, self.worker.id, self.worker.settings.lease_s):
                        self.lost = True
                        return
                self.worker.heartbeat(f"round job {self.job.id}: training")
            except Exception:  # a busy database: try again next interval
                logger.warning("lease renewal of job %d failed", self.job.id, exc_info=True)

    def check(self) -> None:
        if self.lost:
            raise LeaseLost()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def worker_alive(settings: Settings, within_s: float = 60.0) -> bool:
    """Some worker wrote a heartbeat in the last ``within_s`` seconds (the container healthcheck)."""
    with Database(settings.db_url).session() as s:
        last = s.scalar(select(func.max(WorkerHeartbeat.beat_at)))
    return last is not None and (utcnow() - last).total_seconds() < within_s
