"""End to end over real processes: `condo serve` (uvicorn on loopback) + `condo worker` + SQLite file.

Upload an inference scan's frames over HTTP -> labelled -> a round -> a new version -> `latest` changes
its ETag -> the weights match their sha256 and load with weights_only=True.
"""

from __future__ import annotations

import hashlib
import io
import json

import httpx
import torch
from worker_helpers import ADMIN, CLIENT, condo_env, free_port, start, stop, wait_for

from server.data.scans import load_dataset
from shared.checkpoint import model_from_manifest

CLIENT_AUTH = {"Authorization": f"Bearer {CLIENT}"}
ADMIN_AUTH = {"Authorization": f"Bearer {ADMIN}"}


def test_upload_label_round_publish_poll(data_dir, smoke_dataset, tmp_path):
    port = free_port()
    env = condo_env(data_dir, CONDO_ROUND_MIN_NEW="16", CONDO_POLL_S="0.2", CONDO_LABEL_BATCH="8",
                    CONDO_PUBLISH_TOLERANCE="1.0")  # a 30-iteration model is noisy: gate loosely here
    server = start(["serve", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"], env,
                   tmp_path / "serve.log")
    worker = start(["worker", "--log-level", "info"], env, tmp_path / "worker.log")
    try:
        base = f"http://127.0.0.1:{port}"
        http = httpx.Client(base_url=base, timeout=30)

        def ready():
            try:
                return http.get("/readyz").status_code == 200
            except httpx.TransportError:
                return False

        wait_for(ready, 60, "the server to be ready")
        first = http.get("/v1/scenes/smoke/models/latest", headers=CLIENT_AUTH)
        assert first.status_code == 200 and first.json()["version"] == 1
        old_etag = first.headers["etag"]
        assert http.get("/v1/scenes/smoke/models/latest",
                        headers={**CLIENT_AUTH, "If-None-Match": old_etag}).status_code == 304

        scan = load_dataset(smoke_dataset).by_role("inference")[0]
        for frame in scan.frames:
            r = http.post("/v1/scenes/smoke/images", content=frame.image_path.read_bytes(),
                          headers={**CLIENT_AUTH, "Content-Type": "image/png",
                                   "X-Condo-Metadata": json.dumps({"client_id": "e2e"})})
            assert r.status_code == 201, r.text

        def published():
            scene = http.get("/v1/admin/dashboard", headers=ADMIN_AUTH).json()["scenes"][0]
            done = [r for r in scene["rounds"] if r["state"] != "running"]
            return scene if done else None

        scene = wait_for(published, 150, "a round to finish", interval=0.5)
        assert scene["pool"]["labelled"] + scene["pool"]["rejected"] >= 16
        assert scene["teacher"]["acceptance_rate"] > 0.3
        (round_,) = [r for r in scene["rounds"] if r["state"] != "running"][-1:]
        assert round_["state"] == "published", round_
        assert round_["iterations"] > 0 and round_["num_new"] >= 16 and round_["val_after"]["n"] > 0

        latest = http.get("/v1/scenes/smoke/models/latest", headers={**CLIENT_AUTH, "If-None-Match": old_etag})
        assert latest.status_code == 200 and latest.headers["etag"] != old_etag
        body = latest.json()
        assert body["version"] >= 2 and body["parent"] == 1
        assert http.get("/v1/scenes/smoke/models/latest",
                        headers={**CLIENT_AUTH, "If-None-Match": latest.headers["etag"]}).status_code == 304
        assert http.get("/v1/scenes/smoke/models/1",
                        headers={**CLIENT_AUTH, "If-None-Match": old_etag}).status_code == 304

        weights = http.get(f"/v1/scenes/smoke/models/{body['version']}/weights", headers=CLIENT_AUTH)
        assert hashlib.sha256(weights.content).hexdigest() == body["sha256"] == latest.headers["etag"].strip('"')
        model = model_from_manifest(body["manifest"])
        model.load_state_dict(torch.load(io.BytesIO(weights.content), weights_only=True))
        assert any(w["alive"] for w in http.get("/v1/admin/dashboard", headers=ADMIN_AUTH).json()["workers"])
    finally:
        stop(worker)
        stop(server)
        print((tmp_path / "worker.log").read_text()[-3000:])
