"""Service settings from the environment (prefix ``CONDO_``) or a ``.env`` file.

The names below are a contract: deployment files and automated checks set them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from shared.signing import DEFAULT_KEY_FILE


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CONDO_", env_file=".env", extra="ignore")

    # where blobs, checkpoints, teacher maps and (by default) the SQLite file live
    data_dir: Path = Path("data")
    # where scene datasets live: scenes.dataset_dir is stored relative to it (unset = <data_dir>/datasets)
    dataset_root: Path | None = None
    # SQLAlchemy URL; default: sqlite:///<data_dir>/condo.db
    database_url: str | None = None
    # bearer tokens of clients (upload, poll, download), comma-separated in the environment
    client_tokens: Annotated[list[str], NoDecode] = Field(default_factory=list)
    # bearer token of the admin routes; unset = admin routes refuse everyone
    admin_token: str | None = None

    # --- object store of blobs and published models (server.store.objects; docs/server.md "Storage") ---
    store: Literal["local", "s3"] = "local"  # local: files under data_dir; s3: an S3-compatible bucket
    s3_bucket: str | None = None  # CONDO_STORE=s3: the bucket (credentials: the standard AWS_* variables)
    s3_prefix: str = ""  # key prefix inside the bucket, e.g. "condo/" (objects: <prefix>blobs/..., <prefix>models/...)
    s3_endpoint_url: str | None = None  # an S3-compatible server (MinIO, Ceph, ...); unset = AWS
    store_cache_dir: Path | None = None  # local copies of objects (round inputs, base versions); unset = work/cache

    # --- uploads ---
    max_upload_bytes: int = 16 * 1024 * 1024  # whole request body, enforced while it streams in
    max_image_pixels: int = 40_000_000  # width * height from the header, checked before decoding
    max_image_side: int = 16384
    # an in-flight idempotency key whose server process stopped refreshing it this long ago (it died) is
    # taken over by a retry; its owner refreshes it every lease/3 while the request runs
    idempotency_lease_s: float = Field(default=6.0, gt=0)
    idempotency_stale_s: float = 300.0  # the same for a key written before keys had owners (no heartbeat)

    # --- worker ---
    lease_s: float = 60.0  # a job whose lease ran out is claimed again by any worker
    poll_s: float = 1.0  # idle worker sleep between looks at the queue
    label_batch: int = 8  # images claimed per lease
    max_attempts: int = 5  # a job failing this often is marked failed and left alone
    round_min_new: int = 32  # accepted labels not yet used by a round that trigger one
    auto_rounds: bool = True  # False: rounds only through POST /v1/admin/rounds
    # publish gate: validation median error may grow at most by this factor plus the absolute slack
    publish_tolerance: float = 0.10
    publish_slack_m: float = 0.05
    publish_slack_deg: float = 1.0
    round_conf: dict = Field(default_factory=dict)  # passed to server.training.rounds.run_round
    # data-parallel processes per round (torch.distributed, gloo on loopback; docs/training.md)
    round_processes: int = Field(1, ge=1)
    # teacher-labelled images a scene keeps (Algorithm R, server.store.pool): a count ("5000"), a fraction
    # of all accepted labels seen ("0.25"), or unset = unbounded (every accepted label is kept)
    replay_capacity: int | float | None = None

    # --- signed models (docs/client.md, "Trust") ---
    # Ed25519 private key (PEM) that signs every published manifest; unset = <data_dir>/signing-key.pem,
    # generated (mode 0600) on first use. A path set here must exist: a typo must not mint a new key.
    signing_key: Path | None = None

    # --- retention (server.store.gc: `condo admin gc`, and the worker every gc_interval_s) ---
    gc_interval_s: float = 3600.0  # the worker runs the retention steps this often; 0 = only `condo admin gc`
    gc_grace_s: float = 3600.0  # an unreferenced blob file younger than this may be an upload in progress
    idempotency_ttl_s: float = 86400.0  # answered idempotency keys are kept this long
    heartbeat_retention_s: float = 86400.0  # heartbeat rows of workers silent this long are deleted
    keep_versions: int | None = None  # newest versions kept per scene (files and row); unset = keep all
    # versions retention never deletes, besides the published one: "scene:version", comma-separated
    pinned_versions: Annotated[list[str], NoDecode] = Field(default_factory=list)

    # --- observability (docs/server.md, "Observability") ---
    log_format: Literal["text", "json"] = "text"  # json: one JSON object per line, with request / worker ids
    metrics_token: str | None = None  # a bearer token for GET /metrics besides the admin token (Prometheus)
    worker_metrics_port: int | None = None  # the worker serves /metrics on this port; unset = off
    worker_metrics_addr: str = "0.0.0.0"  # the interface it binds (unauthenticated: counts only)

    @field_validator("client_tokens", "pinned_versions", mode="before")
    @classmethod
    def _split_tokens(cls, value: object) -> object:
        if isinstance(value, str):
            return [t.strip() for t in value.split(",") if t.strip()]
        return value

    @field_validator("replay_capacity", mode="before")
    @classmethod
    def _capacity(cls, value: object) -> object:
        if value is None or (isinstance(value, str) and not value.strip()):
            return None
        text = str(value).strip()
        try:
            number = int(text) if text.isdigit() else float(text)
        except ValueError:
            raise ValueError(f"CONDO_REPLAY_CAPACITY {text!r}: a count like 5000 or a fraction like 0.25") from None
        if isinstance(number, float) and not 0 < number <= 1:
            raise ValueError(f"CONDO_REPLAY_CAPACITY {text!r}: a fraction must be in (0, 1]")
        return number

    @field_validator("s3_prefix", mode="after")
    @classmethod
    def _prefix(cls, value: str) -> str:
        value = value.strip("/")
        return f"{value}/" if value else ""

    @field_validator("metrics_token", "worker_metrics_port", "s3_bucket", "s3_endpoint_url", "store_cache_dir",
                     mode="before")
    @classmethod
    def _unset(cls, value: object) -> object:
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("keep_versions", mode="before")
    @classmethod
    def _keep(cls, value: object) -> object:
        if isinstance(value, str) and not value.strip():
            return None
        if value is not None and int(value) < 1:
            raise ValueError("CONDO_KEEP_VERSIONS must be at least 1 (the newest version is always kept)")
        return value

    @property
    def pinned(self) -> set[tuple[str, int]]:
        """``pinned_versions`` as (scene, version) pairs."""
        pairs = set()
        for entry in self.pinned_versions:
            scene, _, version = entry.rpartition(":")
            if not scene or not version.isdigit():
                raise ValueError(f"CONDO_PINNED_VERSIONS entry {entry!r}: use scene:version, e.g. lab:3")
            pairs.add((scene, int(version)))
        return pairs

    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'condo.db').resolve()}"

    @property
    def signing_key_path(self) -> Path:
        return self.signing_key or self.data_dir / DEFAULT_KEY_FILE

    @property
    def blob_dir(self) -> Path:
        return self.data_dir / "blobs"

    @property
    def model_dir(self) -> Path:
        return self.data_dir / "models"

    @property
    def work_dir(self) -> Path:
        return self.data_dir / "work"

    @property
    def store_cache(self) -> Path:
        return self.store_cache_dir or self.work_dir / "cache"

    @property
    def datasets_dir(self) -> Path:
        return self.dataset_root or self.data_dir / "datasets"

    @property
    def scene_dir(self) -> Path:
        return self.data_dir / "scenes"


def server_options() -> dict[str, str]:
    """uvicorn's event loop and HTTP parser: uvloop and httptools when installed (``uvicorn[standard]``,
    in the server extra), else asyncio and pure-Python h11. `condo bench ingest` runs its bare endpoint
    with the same two, so its ratio compares applications, not HTTP stacks (docs/input.md, "Ingest")."""
    import importlib.util

    def have(module: str) -> bool:
        return importlib.util.find_spec(module) is not None

    return {"loop": "uvloop" if have("uvloop") else "asyncio", "http": "httptools" if have("httptools") else "h11"}
