"""Wire models of the HTTP API (/v1), shared by the server (responses) and the client SDK (parsing)."""

from __future__ import annotations

from typing import Any

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field

API_PREFIX = "/v1"
METADATA_HEADER = "X-Condo-Metadata"  # JSON ImageMetadata for raw-body uploads
IDEMPOTENCY_HEADER = "Idempotency-Key"
MAX_METADATA_BYTES = 16 * 1024  # an ImageMetadata is a few hundred bytes; the header or part is refused above this


class ErrorBody(BaseModel):
    """Every 4xx/5xx answer carries this JSON body."""

    error: str = Field(description="machine-readable error code, e.g. 'payload_too_large'")
    detail: str = Field(description="what was wrong, for a person")


class PoseWire(BaseModel):
    """A pose in the project's convention: camera centre t (m) and camera-to-world quaternion wxyz."""

    model_config = ConfigDict(allow_inf_nan=False)  # a NaN pose or focal length must never reach the teacher

    t: list[float] = Field(min_length=3, max_length=3)
    q: list[float] = Field(min_length=4, max_length=4)


class IntrinsicsWire(BaseModel):
    model_config = ConfigDict(allow_inf_nan=False)

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float


class ImageMetadata(BaseModel):
    """Optional facts a client sends with an upload (strict JSON: finite numbers only)."""

    model_config = ConfigDict(allow_inf_nan=False)

    client_id: str | None = Field(default=None, max_length=128)
    captured_at: AwareDatetime | None = Field(default=None, description="ISO 8601 capture time with its UTC "
                                              "offset (e.g. 2026-12-14T10:00:00.250Z); the track check orders a "
                                              "client's uploads by it")
    intrinsics: IntrinsicsWire | None = None
    predicted_pose: PoseWire | None = Field(default=None, description="the client's own APR estimate")
    predicted_version: int | None = None


class ImageAccepted(BaseModel):
    id: int
    scene: str
    sha256: str
    status: str
    duplicate: bool = Field(description="the same bytes were already in this scene's pool")


class FileInfo(BaseModel):
    sha256: str
    bytes: int


class ModelVersion(BaseModel):
    """A published checkpoint. ``sha256`` is the weights file's and is also the HTTP ETag."""

    scene: str
    version: int
    sha256: str
    created: str
    parent: int | None
    metrics: dict[str, Any] = {}
    files: dict[str, FileInfo]
    manifest: dict[str, Any]
    signature: str | None = Field(default=None, description="base64 Ed25519 signature of the manifest "
                                  "for this scene (shared.signing); null = unsigned, refused by clients")


class SigningKey(BaseModel):
    """The public key that verifies every model this server publishes (shared.signing)."""

    algorithm: str = Field(description="always ed25519")
    public_key: str = Field(description="base64 of the 32 raw bytes")
    key_id: str = Field(description="first 16 hex digits of sha256(raw key): a fingerprint to compare")


# --- admin (dashboard and actions) ---------------------------------------------------------------------

class TeacherStats(BaseModel):
    labelled: int = Field(description="images the teacher has looked at")
    accepted: int
    rejected: int
    acceptance_rate: float | None
    ms_mean: float | None = Field(description="teacher time per query (ms)")
    ms_median: float | None


class RoundInfo(BaseModel):
    id: int
    scene: str
    state: str = Field(description="running | published | not_published | failed")
    trigger: str = Field(description="auto | admin")
    started: str
    finished: str | None
    base_version: int
    num_new: int = Field(description="newly labelled images the round revealed")
    num_pool: int = Field(description="teacher-labelled images replayed with S")
    iterations: int | None
    budget_b: float | None
    loss: float | None
    val_before: dict[str, Any] | None = Field(description="validation error of the base version")
    val_after: dict[str, Any] | None = Field(description="validation error of the round's checkpoint")
    published: bool
    version: int | None
    reason: str = Field(description="why it was (not) published, or the error")
    worker_id: str | None = Field(default=None, description="the worker that ran it (the last one, if re-run)")


class VersionSummary(BaseModel):
    version: int
    sha256: str
    created: str
    parent: int | None
    round_id: int | None
    metrics: dict[str, Any] = {}


class ReplayStats(BaseModel):
    """The scene's bounded pool (CONDO_REPLAY_CAPACITY): the reservoir of teacher-labelled images rounds use."""

    buffer_size: int = Field(0, description="accepted images rounds have used that the scene keeps")
    buffer_capacity: int | None = Field(None, description="the limit now (a fraction is of `seen`); null: unbounded")
    evicted: int = Field(0, description="accepted images the reservoir dropped")
    evicted_blobs_deleted: int = Field(0, description="evicted images whose stored bytes are deleted")
    seen: int = Field(0, description="accepted labels fed to the reservoir so far")


class SceneDashboard(BaseModel):
    scene: str
    published_version: int | None
    pool: dict[str, int] = Field(description="images by status: pending, labelled, rejected, evicted")
    rejected_reasons: dict[str, int]
    unused_labels: int = Field(description="accepted labels no round has used yet")
    replay: ReplayStats = Field(default_factory=ReplayStats)
    teacher: TeacherStats
    rounds: list[RoundInfo]
    versions: list[VersionSummary]


class WorkerInfo(BaseModel):
    worker_id: str
    hostname: str
    pid: int
    state: str
    started: str
    last_beat: str
    age_s: float
    alive: bool


class JobInfo(BaseModel):
    """A job an operator should look at: failed (retry it with `condo admin retry JOB`) or stuck (its lease
    ran out and no worker took it over yet: no worker is running)."""

    id: int
    kind: str = Field(description="label | round")
    scene: str
    state: str = Field(description="queued | leased | done | failed")
    attempts: int = Field(description="executions started (not claims)")
    owner: str | None = Field(description="the worker that holds or last held its lease")
    lease_expires: str | None
    updated: str
    error: str | None = Field(description="why it failed (the tail of the error, at most 500 characters)")


class Dashboard(BaseModel):
    generated: str
    scenes: list[SceneDashboard]
    workers: list[WorkerInfo]
    jobs: dict[str, int] = Field(description="jobs by '<kind>:<state>'")
    failed_jobs: list[JobInfo] = Field(default_factory=list, description="the 50 most recently failed jobs")
    stuck_jobs: list[JobInfo] = Field(default_factory=list,
                                      description="leased jobs whose lease ran out, not yet taken over")
    storage_bytes: dict[str, int] = Field(description="images, models, disk_free")


class RoundRequest(BaseModel):
    scene: str


class RoundQueued(BaseModel):
    job_id: int
    scene: str
    state: str
    duplicate: bool = Field(description="a round for this scene was already queued or running")
