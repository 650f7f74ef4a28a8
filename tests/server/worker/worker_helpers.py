"""Helpers of the worker tests: run `condo` commands and `condo serve` / `condo worker` as real processes."""

from __future__ import annotations

from pathlib import Path

import processes
from processes import REPO, condo, start, stop  # noqa: F401  (re-exported for the tests)

from condo.demo.services import free_port, wait_for  # noqa: F401  (re-exported for the tests)

CLIENT, ADMIN = "client-e2e", "admin-e2e"


def condo_env(data_dir: Path, **overrides: str) -> dict[str, str]:
    return processes.condo_env(data_dir, CLIENT, ADMIN, **overrides)


def upload_frames(settings, frames) -> None:
    """POST each frame's image bytes to the smoke scene through the app (in-process), asserting 201."""
    from fastapi.testclient import TestClient

    from server.api.app import create_app

    with TestClient(create_app(settings)) as http:
        for f in frames:
            r = http.post("/v1/scenes/smoke/images", content=f.image_path.read_bytes(),
                          headers={"Authorization": f"Bearer {CLIENT}", "Content-Type": "image/png"})
            assert r.status_code == 201
