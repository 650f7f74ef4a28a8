"""Admin routes: the dashboard, queueing a round, moving the published alias."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from server.api.deps import AdminAuth, DatabaseDep, JobIdPath, SceneDep, SettingsDep, VersionPath
from server.api.errors import ApiError, responses
from server.core.config import Settings
from server.core.db import Database, lock_scene
from server.store import jobs, registry, rounds, stats
from shared.schemas import Dashboard, JobInfo, ModelVersion, RoundQueued, RoundRequest

router = APIRouter(prefix="/admin")


def build_dashboard(db: Database, settings: Settings) -> Dashboard:
    """The dashboard (this route's JSON, the `/admin` page's numbers)."""
    with db.session() as s:
        timeout = settings.lease_s + 3 * settings.poll_s + 5  # a training round beats every lease_s / 3
        return stats.dashboard(s, settings.data_dir, heartbeat_timeout_s=timeout,
                               replay_capacity=settings.replay_capacity)


@router.get("/dashboard", response_model=Dashboard, responses=responses(401, 403),
            operation_id="getDashboard", summary="Pool, teacher, rounds, versions, workers, storage",
            description="Per scene: images by status, rejection reasons, teacher acceptance and time, the "
                        "last 20 rounds with their validation errors, every version; then workers (alive = a "
                        "heartbeat within the lease timeout), jobs by kind and state, and storage (admin "
                        "token). Read from the tables only, so cheap to poll. `GET /admin` renders it as a page.")
async def dashboard(_: AdminAuth, settings: SettingsDep, db: DatabaseDep):
    return await run_in_threadpool(build_dashboard, db, settings)


def _queue_round(db: Database, scene: str, max_attempts: int) -> RoundQueued:
    with db.write() as s:
        if lock_scene(s, scene) is None:  # the scene row first, as every per-scene write (docs/server.md)
            raise ApiError(404, "unknown_scene", f"no scene {scene!r}")
        jobs.expire(s, max_attempts)  # a round job whose worker died on its last attempt is no duplicate
        job, queued = rounds.queue(s, scene, "admin")
        return RoundQueued(job_id=job.id, scene=scene, state=job.state, duplicate=not queued)


@router.post("/rounds", status_code=202, response_model=RoundQueued,
             responses=responses(400, 401, 403, 404, 413, 422), operation_id="queueRound",  # 400: not JSON
             summary="Queue a round now (the worker runs it with the labels it has)",
             description="Queues a round job for the scene (admin token), or returns the one already queued "
                         "or running (`duplicate: true`): at most one round per scene at a time.")
async def run_round_now(_: AdminAuth, body: RoundRequest, db: DatabaseDep, settings: SettingsDep):
    queued = await run_in_threadpool(_queue_round, db, body.scene, settings.max_attempts)
    return JSONResponse(queued.model_dump(), status_code=202)


def _retry(db: Database, job_id: int) -> JobInfo:
    with db.write() as s:
        try:
            return stats.job_info(jobs.retry(s, job_id))
        except jobs.JobError as e:
            raise ApiError(e.status, e.error, e.detail) from e


@router.post("/jobs/{job_id}/retry", response_model=JobInfo, responses=responses(401, 403, 404, 409, 422),
             operation_id="retryJob", summary="Queue a failed job again",
             description="Re-queues a failed job with fresh attempts (admin token); a failed round job's "
                         "round row runs again on its frozen inputs. 404: no such job; 409: the job is not "
                         "failed, or its scene has another round queued or running.")
async def retry_job(_: AdminAuth, job_id: JobIdPath, db: DatabaseDep):
    return await run_in_threadpool(_retry, db, job_id)


def _promote(db: Database, scene: str, version: int) -> ModelVersion:
    with db.write() as s:
        try:
            return registry.to_wire(registry.promote(s, scene, version))
        except registry.RegistryError as e:
            raise ApiError(404, "unknown_version", str(e)) from e


@router.post("/scenes/{scene}/models/{version}/promote", response_model=ModelVersion,
             responses=responses(401, 403, 404, 422), operation_id="promoteVersion",
             summary="Point `latest` at a version (roll back/forward)",
             description="Moves the scene's `latest` alias to an existing version (admin token); clients "
                         "polling `latest` swap to it. Rounds train from the published version, and the next "
                         "publish still takes a new, higher number.")
async def promote(_: AdminAuth, scene: SceneDep, version: VersionPath, db: DatabaseDep):
    return await run_in_threadpool(_promote, db, scene.name, version)
