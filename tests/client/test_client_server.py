"""The client against the real server on loopback: hot-swap, rejected downloads, uploads across outages."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from client import Localizer
from client.updater import DownloadRejected
from condo.demo.services import free_port

REPO = Path(__file__).resolve().parents[2]
FAST_RETRY = {"uploader": {"backoff_base_s": 0.05, "max_backoff_s": 0.2}}


def distinct_jpegs(image_bgr: np.ndarray, n: int) -> list[bytes]:
    out = []
    for i in range(n):
        frame = image_bgr.copy()
        frame[:8, :8] = i * 20  # different bytes, so the server's content de-duplication stays out of it
        out.append(cv2.imencode(".jpg", frame)[1].tobytes())
    return out


def expected_position(ckpt: Path, image_bgr) -> np.ndarray:
    with Localizer.from_checkpoint(ckpt) as loc:
        return loc.localize(image_bgr).position


def test_new_version_is_hot_swapped_while_another_thread_localizes(server, checkpoints, image_bgr, tmp_path):
    server.start()
    server.publish(checkpoints[0])
    expected = {1: expected_position(checkpoints[0], image_bgr), 2: expected_position(checkpoints[1], image_bgr)}
    swapped, saw_v2, stop = threading.Event(), threading.Event(), threading.Event()
    results, errors = [], []

    def on_update(active):
        if active.version == 2:
            swapped.set()

    with Localizer(server.url, server.scene, token=server.token, cache_dir=tmp_path / "cache",
                   signing_key=server.signing_key, poll_interval_s=0.05,
                   upload=False, on_update=on_update) as loc:
        assert loc.wait_until_ready(30) and loc.version == 1

        def localize_loop():
            while not stop.is_set():
                try:
                    r = loc.localize(image_bgr)
                except Exception as e:  # the test fails on any error seen by the caller
                    errors.append(e)
                    return
                results.append((r.version, r.position))
                if r.version == 2:
                    saw_v2.set()

        worker = threading.Thread(target=localize_loop)
        worker.start()
        try:
            server.publish(checkpoints[1], parent=1)
            assert swapped.wait(60), "v2 was not picked up"
            assert saw_v2.wait(30)
        finally:
            stop.set()
            worker.join(30)
    assert not errors
    versions = [v for v, _ in results]
    assert versions[0] == 1 and versions[-1] == 2 and versions == sorted(versions)
    for version, position in results:  # each answer is wholly from the model it reports
        np.testing.assert_allclose(position, expected[version], atol=1e-5)


ROUTE_OF_FILE = {"weights.pt": "/weights", "model.onnx": "/onnx"}


class FlippingProxy:
    """A man in the middle on loopback: forwards every request to the server and, once `flipping` is set,
    flips one byte in the body of the file route it was given (same size: only the sha256 can tell)."""

    def __init__(self, upstream: str, route_suffix: str):
        import httpx
        import uvicorn
        from starlette.applications import Starlette
        from starlette.responses import Response
        from starlette.routing import Route

        self.flipping = False

        async def forward(request):
            async with httpx.AsyncClient(base_url=upstream) as client:
                r = await client.request(request.method, request.url.path, params=request.query_params,
                                         headers={k: v for k, v in request.headers.items() if k != "host"},
                                         content=await request.body())
            body = bytearray(r.content)
            if self.flipping and request.url.path.endswith(route_suffix) and body:
                body[len(body) // 2] ^= 0xFF
            drop = ("content-length", "content-encoding", "transfer-encoding")
            return Response(bytes(body), status_code=r.status_code,
                            headers={k: v for k, v in r.headers.items() if k not in drop})

        app = Starlette(routes=[Route("/{path:path}", forward, methods=["GET", "POST"])])
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self._thread = threading.Thread(target=self._server.run, daemon=True)

    def __enter__(self) -> FlippingProxy:
        import time

        self._thread.start()
        deadline = time.monotonic() + 15
        while not self._server.started:  # cross-thread start-up: poll with a deadline
            assert time.monotonic() < deadline and self._thread.is_alive(), "proxy did not start"
            time.sleep(0.01)
        return self

    def __exit__(self, *exc) -> None:
        self._server.should_exit = True
        self._thread.join(10)


@pytest.mark.parametrize("tampered", ["weights.pt", "model.onnx"])
def test_bytes_flipped_in_transit_are_rejected_and_the_old_model_keeps_serving(server, checkpoints, image_bgr,
                                                                            tmp_path, tampered):
    server.start()
    server.publish(checkpoints[0])
    with FlippingProxy(server.url, ROUTE_OF_FILE[tampered]) as proxy, \
            Localizer(proxy.url, server.scene, token=server.token, cache_dir=tmp_path / "cache",
                      signing_key=server.signing_key, poll_interval_s=3600, upload=False) as loc:
        assert loc.wait_until_ready(30) and loc.version == 1
        server.publish(checkpoints[1], parent=1)
        proxy.flipping = True
        with pytest.raises(DownloadRejected, match="sha256"):
            loc.check_for_update()
        assert loc.version == 1 and loc.localize(image_bgr).version == 1
        assert loc.cache.versions() == [1] and loc.stats()["updater"]["rejected"] >= 1
        proxy.flipping = False  # the same version through an honest path is taken
        assert loc.check_for_update() and loc.version == 2


@pytest.mark.parametrize("tampered", ["weights.pt", "model.onnx"])
def test_a_file_tampered_with_on_the_servers_disk_is_never_served_and_the_old_model_keeps_serving(
        server, checkpoints, image_bgr, tmp_path, tampered):
    server.start()
    server.publish(checkpoints[0])
    with Localizer(server.url, server.scene, token=server.token, cache_dir=tmp_path / "cache",
                   signing_key=server.signing_key, poll_interval_s=3600,
                   upload=False) as loc:
        assert loc.wait_until_ready(30) and loc.version == 1
        row = server.publish(checkpoints[1], parent=1)
        path = server.served_file(row, tampered)
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF  # one flipped byte, same size: only the sha256 can tell
        path.write_bytes(bytes(data))
        with pytest.raises(httpx.HTTPStatusError, match="503"):  # the server refuses to serve it (integrity)
            loc.check_for_update()
        assert loc.version == 1 and loc.localize(image_bgr).version == 1
        assert loc.cache.versions() == [1]
        server.publish(checkpoints[1], parent=1)  # a good v3 afterwards is taken
        assert loc.check_for_update() and loc.version == 3


def test_versions_only_move_forward_when_the_server_rolls_back(server, checkpoints, tmp_path):
    from server.store import registry

    server.start()
    server.publish(checkpoints[0])
    server.publish(checkpoints[1], parent=1)
    with Localizer(server.url, server.scene, token=server.token, cache_dir=tmp_path / "cache",
                   signing_key=server.signing_key, poll_interval_s=3600,
                   upload=False) as loc:
        assert loc.wait_until_ready(30)
        loc.check_for_update()
        assert loc.version == 2
        with server.db.write() as s:
            registry.promote(s, server.scene, 1)
        assert not loc.check_for_update() and loc.version == 2


def test_uploads_queued_while_the_server_is_down_arrive_once_when_it_returns(server, image_bgr, tmp_path):
    with Localizer(server.url, server.scene, token=server.token, cache_dir=tmp_path / "cache",
                   signing_key=server.signing_key, poll_interval_s=3600,
                   conf=FAST_RETRY) as loc:
        for body in distinct_jpegs(image_bgr, 5):
            loc.upload(body, {"client_id": "robot-1"})
        assert not loc.flush(0.3)  # nobody listening
        server.start()
        assert loc.flush(30)
        assert server.image_count() == 5
        assert loc.stats()["upload_queue"]["sent"] == 5


def test_queue_survives_a_client_process_restart(server, image_bgr, tmp_path):
    paths = []
    for i, body in enumerate(distinct_jpegs(image_bgr, 3)):
        paths.append(tmp_path / f"f{i}.jpg")
        paths[-1].write_bytes(body)
    script = """
import json, sys
from client import Localizer
url, key, cache, mode, *images = sys.argv[1:]
loc = Localizer(url, "lab", token="client-token", cache_dir=cache, poll_interval_s=3600, signing_key=key,
                conf={"uploader": {"backoff_base_s": 0.05, "max_backoff_s": 0.2}})
if mode == "queue":
    for path in images:
        loc.upload(path)
    loc.close(flush_timeout_s=0.2)
else:
    ok = loc.flush(60)
    print(json.dumps({"ok": ok, **loc.stats()["upload_queue"]}))
    loc.close()
"""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cache = str(tmp_path / "cache")
    args = [sys.executable, "-c", script, server.url, server.signing_key, cache]
    subprocess.run([*args, "queue", *map(str, paths)], env=env, cwd=REPO, check=True, timeout=120)
    server.start()
    out = subprocess.run([*args, "drain"], env=env, cwd=REPO, check=True, timeout=120, capture_output=True,
                         text=True).stdout
    report = json.loads(out.strip().splitlines()[-1])
    assert report["ok"] and report["length"] == 0 and report["sent"] == 3
    assert server.image_count() == 3


def test_a_retry_with_the_same_idempotency_key_is_not_stored_twice(server, jpeg_bytes, tmp_path):
    server.start()
    with Localizer(server.url, server.scene, token=server.token, cache_dir=tmp_path / "cache",
                   signing_key=server.signing_key, poll_interval_s=3600,
                   conf=FAST_RETRY) as loc:
        for _ in range(2):  # the second time is what a restart after a lost response does
            loc.uploader.put(jpeg_bytes, {"client_id": "c"}, key="frame-0001")
            assert loc.flush(30)
    assert server.image_count() == 1


def test_refused_token_keeps_the_uploads_queued(server, jpeg_bytes, tmp_path):
    server.start()
    with Localizer(server.url, server.scene, token="wrong", cache_dir=tmp_path / "cache",
                   signing_key=server.signing_key, poll_interval_s=3600,
                   conf={**FAST_RETRY, "close_flush_timeout_s": 0}) as loc:
        loc.upload(jpeg_bytes)
        assert not loc.flush(0.5)
        assert len(loc.queue) == 1 and loc.stats()["upload_queue"]["rejected"] == 0


def test_permanent_refusal_drops_the_upload_and_counts_it(server, jpeg_bytes, tmp_path):
    server.start()
    with Localizer(server.url, "no-such-scene", token=server.token, cache_dir=tmp_path / "cache",
                   signing_key=server.signing_key, poll_interval_s=3600, conf=FAST_RETRY) as loc:
        loc.upload(jpeg_bytes)
        assert loc.flush(30)
        assert loc.stats()["upload_queue"]["rejected"] == 1


def test_localize_samples_images_into_the_upload_queue(server, checkpoints, image_bgr, tmp_path):
    server.start()
    server.publish(checkpoints[0])
    with Localizer(server.url, server.scene, token=server.token, cache_dir=tmp_path / "cache",
                   signing_key=server.signing_key, poll_interval_s=3600,
                   conf={"upload_sample_rate": 0.5, **FAST_RETRY}) as loc:
        assert loc.wait_until_ready(30)
        for body in distinct_jpegs(image_bgr, 6):
            loc.localize(body)
        assert loc.flush(30)
    assert server.image_count() == 3


def test_uploads_carry_their_client_and_an_offset_aware_capture_time(server, image_bgr, tmp_path):
    import datetime as dt

    from sqlalchemy import select

    from server.store.tables import Image

    server.start()
    before = dt.datetime.now(dt.UTC)
    with Localizer(server.url, server.scene, token=server.token, cache_dir=tmp_path / "cache",
                   signing_key=server.signing_key, poll_interval_s=3600, conf=FAST_RETRY) as loc:
        for body in distinct_jpegs(image_bgr, 2):
            loc.upload(body, {"client_id": "robot-1"})
        assert loc.flush(30)
    with server.db.session() as s:
        rows = list(s.scalars(select(Image).order_by(Image.id)))
    times = [dt.datetime.fromisoformat(im.meta["captured_at"]) for im in rows]  # what the track check reads
    assert [im.client_id for im in rows] == ["robot-1", "robot-1"]
    # to the millisecond (a time cut to the second would fall before `before`)
    assert before - dt.timedelta(milliseconds=1) <= times[0] <= times[1] <= dt.datetime.now(dt.UTC)
