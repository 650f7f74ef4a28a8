"""Helpers of the worker tests: run `condo` commands and `condo serve` / `condo worker` as real processes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from condo.demo.services import free_port, wait_for  # noqa: F401  (re-exported for the tests)

REPO = Path(__file__).resolve().parents[3]
CLIENT, ADMIN = "client-e2e", "admin-e2e"
MAX_ITERS = 30  # the Train-only model only has to exist; the test is about the service


def condo_env(data_dir: Path, **overrides: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CONDO_")}
    env.update({"CONDO_DATA_DIR": str(data_dir), "CONDO_CLIENT_TOKENS": CLIENT, "CONDO_ADMIN_TOKEN": ADMIN,
                "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(REPO)})
    env.update(overrides)
    return env


def condo(*args: str, env: dict[str, str], timeout: float = 600) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", "condo.cli", *args], cwd=REPO, env=env, capture_output=True,
                            text=True, timeout=timeout)
    assert result.returncode == 0, f"condo {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}"
    return result


def start(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "condo.cli", *args], cwd=REPO, env=env,
                            stdout=open(log, "wb"), stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def upload_frames(settings, frames) -> None:
    """POST each frame's image bytes to the smoke scene through the app (in-process), asserting 201."""
    from fastapi.testclient import TestClient

    from server.api.app import create_app

    with TestClient(create_app(settings)) as http:
        for f in frames:
            r = http.post("/v1/scenes/smoke/images", content=f.image_path.read_bytes(),
                          headers={"Authorization": f"Bearer {CLIENT}", "Content-Type": "image/png"})
            assert r.status_code == 201
