"""End to end with the S3 backend: `condo scene init` + `condo serve` + `condo worker` (real processes)
with CONDO_STORE=s3 against an S3 HTTP server on loopback (moto's server process; why that one:
tests/server/store/conftest.py), and the client SDK downloading the published version.

Upload an inference scan's frames -> blobs land in the bucket -> labelled -> a round (its base checkpoint
and its images downloaded into the worker's cache dir) -> v2 uploaded to the bucket -> the client's
`Localizer` polls, downloads, verifies the signature and sha256, and swaps to v2. Nothing of the blobs
or the published versions is on the data dir.
"""

from __future__ import annotations

import json
from pathlib import Path

import httpx
from processes import condo, condo_env, start, stop

from condo.demo.services import free_port, wait_for
from server.data.scans import load_dataset

CLIENT, ADMIN = "client-s3", "admin-s3"


def _env(data_dir: Path, endpoint: str, bucket: str, **overrides: str) -> dict[str, str]:
    return condo_env(data_dir, CLIENT, ADMIN, CONDO_STORE="s3", CONDO_S3_BUCKET=bucket, CONDO_S3_PREFIX="e2e",
                     CONDO_S3_ENDPOINT_URL=endpoint, **overrides)


def _keys(endpoint: str, bucket: str, prefix: str) -> list[str]:
    import boto3

    pages = boto3.client("s3", endpoint_url=endpoint).get_paginator("list_objects_v2").paginate(
        Bucket=bucket, Prefix=prefix)
    return [o["Key"] for page in pages for o in page.get("Contents", [])]


def test_upload_label_round_publish_download_on_s3(s3_endpoint, s3_bucket, smoke_dataset, tmp_path):
    from client.localizer import Localizer

    data_dir = tmp_path / "data"
    env = _env(data_dir, s3_endpoint, s3_bucket, CONDO_ROUND_MIN_NEW="16", CONDO_POLL_S="0.2",
               CONDO_LABEL_BATCH="8", CONDO_PUBLISH_TOLERANCE="1.0")  # a 30-iteration model: gate loosely
    condo("db", "upgrade", env=env)
    assert "published version 1" in condo("scene", "init", "smoke", str(smoke_dataset), "--arch", "posenet",
                                           "--max-iters", "30", "--features", "sift", env=env).stdout
    assert "e2e/models/smoke/v1/manifest.json" in _keys(s3_endpoint, s3_bucket, "e2e/models/")
    port = free_port()
    server = start(["serve", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"], env,
                    tmp_path / "serve.log")
    worker = start(["worker", "--log-level", "info"], env, tmp_path / "worker.log")
    try:
        http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30)

        def ready():
            try:
                return http.get("/readyz").status_code == 200
            except httpx.TransportError:
                return False

        wait_for(ready, 60, "the server to be ready")
        key = http.get("/v1/signing-key", headers={"Authorization": f"Bearer {CLIENT}"}).json()["public_key"]
        with Localizer(f"http://127.0.0.1:{port}", "smoke", token=CLIENT, cache_dir=tmp_path / "client",
                       signing_key=key, poll_interval_s=0.2, upload=False) as loc:
            assert loc.wait_until_ready(60) and loc.version == 1

            scan = load_dataset(smoke_dataset).by_role("inference")[0]
            for frame in scan.frames:
                r = http.post("/v1/scenes/smoke/images", content=frame.image_path.read_bytes(),
                              headers={"Authorization": f"Bearer {CLIENT}", "Content-Type": "image/png",
                                       "X-Condo-Metadata": json.dumps({"client_id": "s3-e2e"})})
                assert r.status_code == 201, r.text
            blobs = _keys(s3_endpoint, s3_bucket, "e2e/blobs/")
            assert len(blobs) == len(scan.frames) and not (data_dir / "blobs").exists()

            def finished():
                scene = http.get("/v1/admin/dashboard", headers={"Authorization": f"Bearer {ADMIN}"}).json()
                done = [r for r in scene["scenes"][0]["rounds"] if r["state"] != "running"]
                return done[-1] if done else None

            round_ = wait_for(finished, 240, "a round to finish", interval=0.5)
            assert round_["state"] == "published", round_
            wait_for(lambda: loc.version == round_["version"], 60, "the client to swap to the new version")
            assert loc.localize(frame.image_path.read_bytes()).version == round_["version"]
        published = _keys(s3_endpoint, s3_bucket, f"e2e/models/smoke/v{round_['version']}/")
        assert {k.rsplit("/", 1)[1] for k in published} >= {"manifest.json", "manifest.sig", "weights.pt"}
        assert not (data_dir / "models").exists()
        assert list((data_dir / "work" / "cache" / "blobs").rglob("*.png"))  # the round's inputs, downloaded
    finally:
        stop(worker)
        stop(server)
        print((tmp_path / "worker.log").read_text()[-3000:])
