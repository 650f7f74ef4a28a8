"""Prometheus metrics: the server's `/metrics` after real requests through a live uvicorn, and a real
worker's metrics (served over HTTP) after real label jobs and a round; the dashboard names each round's
worker (docs/server.md, "Observability")."""

from __future__ import annotations

import threading
import time

import cv2
import httpx
import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient
from obs_helpers import ADMIN, CLIENT, METRICS, bootstrapped_copy, free_port, samples, total, value, wait_for
from sqlalchemy import select, update

from server.api.app import create_app
from server.bootstrap import register_scene
from server.core.config import Settings
from server.core.db import Database, upgrade
from server.data.scans import load_dataset
from server.store.tables import Image, Round
from server.worker import Worker

UPLOAD = "/v1/scenes/{scene}/images"


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture
def server(tmp_path):
    """A migrated SQLite data dir with scene 'lab', the app under a real uvicorn on loopback."""
    settings = Settings(data_dir=tmp_path / "data", client_tokens=CLIENT, admin_token=ADMIN, metrics_token=METRICS,
                        _env_file=None)
    upgrade(settings.db_url)
    db = Database(settings.db_url)
    register_scene(db, "lab", settings.data_dir, teacher_kind="hloc", map_path=None, arch="posenet")
    port = free_port()
    uv = uvicorn.Server(uvicorn.Config(create_app(settings, db), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=uv.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not uv.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.01)
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as http:
        yield http, db
    uv.should_exit = True
    thread.join(5)
    db.dispose()


def jpeg(seed: int = 0) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.random.default_rng(seed).integers(0, 255, (48, 64, 3), dtype=np.uint8))
    assert ok
    return buf.tobytes()


def scrape(http: httpx.Client, token: str = METRICS) -> dict:
    r = http.get("/metrics", headers=auth(token))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    return samples(r.text)


def test_metrics_take_the_admin_or_the_metrics_token(server):
    http, _ = server
    for headers, status in (({}, 401), (auth("nobody"), 401), (auth(CLIENT), 403)):
        r = http.get("/metrics", headers=headers)
        assert r.status_code == status and r.json()["error"] in ("unauthorized", "forbidden"), r.text
    assert http.get("/metrics", headers=auth(METRICS)).status_code == 200
    assert http.get("/metrics", headers=auth(ADMIN)).status_code == 200
    assert "/metrics" not in http.get("/openapi.json").json()["paths"]


def test_requests_are_counted_and_timed_by_route_template_and_status(server):
    http, _ = server
    image = jpeg()
    assert http.post("/v1/scenes/lab/images", content=image,
                     headers={**auth(CLIENT), "Content-Type": "image/jpeg"}).status_code == 201
    assert http.post("/v1/scenes/lab/images", content=b"not a jpeg",
                     headers={**auth(CLIENT), "Content-Type": "image/jpeg"}).status_code == 422
    assert http.post("/v1/scenes/lab/images", content=image, headers={"Content-Type": "image/jpeg"}).status_code == 401
    assert http.get("/v1/scenes/nowhere/models/latest", headers=auth(CLIENT)).status_code == 404
    assert http.get("/no/such/path").status_code == 404
    m = scrape(http)
    for status in ("201", "422", "401"):
        assert value(m, "condo_http_requests_total", method="POST", route=UPLOAD, status=status) == 1.0, status
        assert value(m, "condo_http_request_duration_seconds_count", method="POST", route=UPLOAD,
                     status=status) == 1.0
        assert value(m, "condo_http_request_duration_seconds_sum", method="POST", route=UPLOAD, status=status) > 0
    assert value(m, "condo_http_requests_total", method="GET", route="/v1/scenes/{scene}/models/latest",
                 status="404") == 1.0
    assert value(m, "condo_http_requests_total", method="GET", route="unmatched", status="404") == 1.0
    assert not any("nowhere" in str(key) or "/no/such" in str(key) for key in m)  # no client text in labels
    # upload bytes: what the upload route received; the 401 was refused before reading a byte
    assert value(m, "condo_upload_bytes_sum", status="201") == len(image)
    assert value(m, "condo_upload_bytes_sum", status="422") == len(b"not a jpeg")
    assert value(m, "condo_upload_bytes_sum", status="401") == 0


def test_pool_sizes_by_status_per_scene_are_read_at_scrape_time(server):
    http, db = server
    assert value(scrape(http), "condo_pool_images", scene="lab", status="pending") == 0
    for seed in range(3):
        assert http.post("/v1/scenes/lab/images", content=jpeg(seed),
                         headers={**auth(CLIENT), "Content-Type": "image/jpeg"}).status_code == 201
    m = scrape(http)
    assert value(m, "condo_pool_images", scene="lab", status="pending") == 3
    assert value(m, "condo_pool_images", scene="lab", status="labelled") == 0
    assert value(m, "condo_jobs", kind="label", state="queued") == 3
    assert value(m, "condo_database_up") == 1
    with db.write() as s:  # as a worker would: the next scrape reads the database again
        first = s.scalar(select(Image.id).order_by(Image.id).limit(1))
        s.execute(update(Image).where(Image.id == first).values(status="labelled"))
    m = scrape(http)
    assert value(m, "condo_pool_images", scene="lab", status="pending") == 2
    assert value(m, "condo_pool_images", scene="lab", status="labelled") == 1


# --- the worker ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def worked(tmp_path_factory, smoke_dataset, bootstrapped):
    """A real worker (in-process, its metrics served on a free port) that labelled 10 uploads and ran one
    round; yields (worker, metrics URL, settings)."""
    data_dir = bootstrapped_copy(tmp_path_factory, bootstrapped)
    settings = Settings(data_dir=data_dir, client_tokens=CLIENT, admin_token=ADMIN, auto_rounds=False,
                        publish_tolerance=1.0, _env_file=None)
    frames = load_dataset(smoke_dataset).by_role("inference")[0].frames[:10]
    db = Database(settings.db_url)
    worker = Worker(settings)
    port = worker.serve_metrics(0)

    def no_pending():
        worker.step()
        with db.session() as s:
            return s.scalar(select(Image.id).where(Image.status == "pending").limit(1)) is None

    def finished():
        worker.step()
        with db.session() as s:
            return s.scalar(select(Round).where(Round.state != "running"))

    with TestClient(create_app(settings)) as http:
        for f in frames:
            assert http.post("/v1/scenes/smoke/images", content=f.image_path.read_bytes(),
                             headers={**auth(CLIENT), "Content-Type": "image/png"}).status_code == 201
        wait_for(no_pending, 120, "labels")
        assert http.post("/v1/admin/rounds", json={"scene": "smoke"}, headers=auth(ADMIN)).status_code == 202
        wait_for(finished, 240, "the round")
    db.dispose()
    yield worker, f"http://127.0.0.1:{port}/metrics", settings
    worker.metrics.close()


def test_worker_metrics_count_labels_by_result_and_reason(worked):
    worker, url, settings = worked
    m = samples(httpx.get(url).text)
    assert value(m, "condo_worker_info", worker_id=worker.id) == 1
    with Database(settings.db_url).session() as s:
        statuses = [st for st in s.scalars(select(Image.status))]
    assert total(m, "condo_worker_labels_total", scene="smoke") == len(statuses) == 10
    assert total(m, "condo_worker_labels_total", result="accepted") == statuses.count("labelled") > 0
    assert value(m, "condo_worker_labels_total", scene="smoke", result="accepted", reason="ok") == \
        statuses.count("labelled")
    assert total(m, "condo_worker_labels_total", result="rejected") == statuses.count("rejected")
    assert value(m, "condo_worker_label_duration_seconds_count", scene="smoke") == 10
    assert total(m, "condo_worker_lease_losses_total") == 0


def test_worker_metrics_time_the_round_and_count_iterations_and_versions(worked):
    worker, url, settings = worked
    m = samples(httpx.get(url).text)
    with Database(settings.db_url).session() as s:
        (round_row,) = s.scalars(select(Round)).all()
    assert value(m, "condo_worker_round_duration_seconds_count", scene="smoke", outcome=round_row.state) == 1
    assert value(m, "condo_worker_round_duration_seconds_sum", scene="smoke", outcome=round_row.state) > 0
    assert value(m, "condo_worker_round_iterations_total", scene="smoke") == round_row.iterations > 0
    assert value(m, "condo_worker_published_versions_total", scene="smoke") == (1 if round_row.published else 0)


def test_the_dashboard_says_which_worker_ran_each_round(worked):
    worker, _, settings = worked
    with TestClient(create_app(settings)) as http:
        (round_,) = http.get("/v1/admin/dashboard", headers=auth(ADMIN)).json()["scenes"][0]["rounds"]
        assert round_["worker_id"] == worker.id
        page = http.get("/admin", headers=auth(ADMIN))
        assert page.status_code == 200 and f'<td class="worker">{worker.id}</td>' in page.text
