"""Wire models of the HTTP API (/v1), shared by the server (responses) and the client SDK (parsing)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

API_PREFIX = "/v1"
METADATA_HEADER = "X-Condo-Metadata"  # JSON ImageMetadata for raw-body uploads
IDEMPOTENCY_HEADER = "Idempotency-Key"


class ErrorBody(BaseModel):
    """Every 4xx/5xx answer carries this JSON body."""

    error: str = Field(description="machine-readable error code, e.g. 'payload_too_large'")
    detail: str = Field(description="what was wrong, for a person")


class PoseWire(BaseModel):
    """A pose in the project's convention: camera centre t (m) and camera-to-world quaternion wxyz."""

    t: list[float] = Field(min_length=3, max_length=3)
    q: list[float] = Field(min_length=4, max_length=4)


class IntrinsicsWire(BaseModel):
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float


class ImageMetadata(BaseModel):
    """Optional facts a client sends with an upload."""

    client_id: str | None = Field(default=None, max_length=128)
    captured_at: str | None = Field(default=None, description="ISO 8601 capture time")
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
