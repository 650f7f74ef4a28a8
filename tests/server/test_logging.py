"""JSON logs (CONDO_LOG_FORMAT=json): every line of a real `condo serve` / `condo worker` process parses
as one JSON object; lines logged while serving a request carry its X-Request-ID (echoed, or made when
absent or malformed); every worker line carries the worker id (docs/server.md, "Observability")."""

from __future__ import annotations

import json

import cv2
import httpx
import numpy as np
import pytest
from obs_helpers import CLIENT, bootstrapped_copy, condo, condo_env, free_port, start, stop, wait_for
from sqlalchemy import select

from server.bootstrap import register_scene
from server.core.config import Settings
from server.core.db import Database
from server.data.scans import load_dataset
from server.store.tables import Image, WorkerHeartbeat

AUTH = {"Authorization": f"Bearer {CLIENT}", "Content-Type": "image/jpeg"}


def json_lines(path) -> list[dict]:
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    assert lines, "no log lines"
    return [json.loads(line) for line in lines]  # a line that is not JSON fails here


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """`condo serve` with JSON logs on a migrated data dir with scene 'lab'; yields (http, log path)."""
    tmp = tmp_path_factory.mktemp("json-serve")
    env = condo_env(tmp / "data", CONDO_LOG_FORMAT="json")
    condo("db", "upgrade", env=env)
    db = Database(Settings(data_dir=tmp / "data", _env_file=None).db_url)
    register_scene(db, "lab", tmp / "data", teacher_kind="hloc", map_path=None, arch="posenet")
    db.dispose()
    port, log = free_port(), tmp / "serve.log"
    proc = start(["serve", "--host", "127.0.0.1", "--port", str(port)], env, log)
    http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30)

    def ready():
        assert proc.poll() is None, log.read_text()
        try:
            return http.get("/healthz").status_code == 200
        except httpx.TransportError:
            return False

    wait_for(ready, 60, "the server to be ready")
    yield http, log, proc
    http.close()
    stop(proc)


def jpeg(seed: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.random.default_rng(seed).integers(0, 255, (48, 64, 3), dtype=np.uint8))
    assert ok
    return buf.tobytes()


def test_request_id_is_echoed_and_on_every_line_of_its_request(served):
    http, log, proc = served
    r = http.post("/v1/scenes/lab/images", content=jpeg(0), headers={**AUTH, "X-Request-ID": "req-42.a:b"})
    assert r.status_code == 201 and r.headers["x-request-id"] == "req-42.a:b"
    made = http.post("/v1/scenes/lab/images", content=jpeg(1), headers=AUTH)
    assert made.status_code == 201 and len(made.headers["x-request-id"]) == 32
    refused = http.post("/v1/scenes/lab/images", content=jpeg(2), headers={**AUTH, "X-Request-ID": "a b;c"})
    assert refused.headers["x-request-id"] not in ("a b;c", made.headers["x-request-id"])
    assert len(refused.headers["x-request-id"]) == 32  # malformed: replaced, and the upload still stored
    stop(proc)  # flushes and closes the log
    lines = json_lines(log)
    assert all({"ts", "level", "logger", "message"} <= set(line) for line in lines)
    ours = [line for line in lines if line.get("request_id") == "req-42.a:b"]
    assert {line["logger"] for line in ours} >= {"server.api.routes.images", "uvicorn.access"}, ours
    assert any("image 1 for lab" in line["message"] for line in ours)
    assert any(line.get("request_id") == made.headers["x-request-id"] and line["logger"] == "uvicorn.access"
               for line in lines)
    assert not any(line.get("request_id") for line in lines if "Started server process" in line["message"])


def test_worker_lines_carry_the_worker_id(tmp_path_factory, smoke_dataset, bootstrapped, tmp_path):
    data_dir = bootstrapped_copy(tmp_path_factory, bootstrapped)
    env = condo_env(data_dir, CONDO_LOG_FORMAT="json", CONDO_POLL_S="0.2", CONDO_AUTO_ROUNDS="false")
    settings = Settings(data_dir=data_dir, client_tokens=CLIENT, _env_file=None)
    from fastapi.testclient import TestClient

    from server.api.app import create_app

    with TestClient(create_app(settings)) as http:
        for f in load_dataset(smoke_dataset).by_role("inference")[0].frames[:2]:
            assert http.post("/v1/scenes/smoke/images", content=f.image_path.read_bytes(),
                             headers={**AUTH, "Content-Type": "image/png"}).status_code == 201
    db = Database(settings.db_url)
    log = tmp_path / "worker.log"
    proc = start(["worker"], env, log)
    try:
        def labelled():
            assert proc.poll() is None, log.read_text()
            with db.session() as s:
                return s.scalar(select(Image.id).where(Image.status == "pending").limit(1)) is None

        wait_for(labelled, 120, "the worker to label both uploads")
    finally:
        stop(proc)
    with db.session() as s:
        (worker_id,) = s.scalars(select(WorkerHeartbeat.worker_id)).all()
    db.dispose()
    lines = json_lines(log)
    assert all(line.get("worker_id") == worker_id for line in lines), [ln for ln in lines if "worker_id" not in ln]
    assert any(line["message"].startswith(f"worker {worker_id} started") for line in lines)
