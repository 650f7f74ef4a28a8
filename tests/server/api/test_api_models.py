"""Model polling and downloads: ETag = the weights' sha256, 304 on a match, bytes that load safely."""

from __future__ import annotations

import hashlib
import io

import torch
from api_helpers import client_auth

from shared.checkpoint import model_from_manifest

LATEST = "/v1/scenes/lab/models/latest"


def test_no_published_version_is_404(client):
    r = client.get(LATEST, headers=client_auth())
    assert r.status_code == 404 and r.json()["error"] == "unknown_version"


def test_latest_has_the_sha256_as_quoted_etag(client, publish):
    row = publish(metrics={"validation": {"median_m": 1.0}})
    r = client.get(LATEST, headers=client_auth())
    assert r.status_code == 200
    body = r.json()
    assert body["version"] == 1 and body["sha256"] == row.sha256 and body["parent"] is None
    assert body["metrics"]["validation"]["median_m"] == 1.0
    assert set(body["files"]) == {"weights.pt", "model.onnx"}
    assert body["manifest"]["version"] == 1 and body["manifest"]["weights_sha256"] == row.sha256
    assert r.headers["etag"] == f'"{row.sha256}"'


def test_if_none_match_gives_304_with_or_without_quotes(client, publish):
    sha = publish().sha256
    for tag in (f'"{sha}"', sha, f'W/"{sha}"', f'"other", "{sha}"'):
        r = client.get(LATEST, headers={**client_auth(), "If-None-Match": tag})
        assert r.status_code == 304 and r.content == b"" and r.headers["etag"] == f'"{sha}"'
    assert client.get(LATEST, headers={**client_auth(), "If-None-Match": '"stale"'}).status_code == 200


def test_new_version_changes_latest(client, publish):
    first = publish()
    second = publish(parent=1)
    body = client.get(LATEST, headers={**client_auth(), "If-None-Match": f'"{first.sha256}"'})
    # same bytes, so the same ETag: 304 is right; the version number is still visible without the header
    assert body.status_code == 304
    assert client.get(LATEST, headers=client_auth()).json()["version"] == second.version == 2


def test_weights_download_matches_sha256_and_loads_weights_only(client, publish):
    row = publish()
    r = client.get("/v1/scenes/lab/models/1/weights", headers=client_auth())
    assert r.status_code == 200
    assert hashlib.sha256(r.content).hexdigest() == row.sha256 == r.headers["etag"].strip('"')
    state = torch.load(io.BytesIO(r.content), weights_only=True)
    model = model_from_manifest(client.get("/v1/scenes/lab/models/1", headers=client_auth()).json()["manifest"])
    model.load_state_dict(state)
    again = client.get("/v1/scenes/lab/models/1/weights", headers={**client_auth(), "If-None-Match": row.sha256})
    assert again.status_code == 304


def test_onnx_download_matches_its_sha256(client, publish):
    row = publish()
    r = client.get("/v1/scenes/lab/models/1/onnx", headers=client_auth())
    assert r.status_code == 200
    assert hashlib.sha256(r.content).hexdigest() == row.files["model.onnx"]["sha256"]


def test_unknown_version_and_bad_number(client, publish):
    publish()
    r = client.get("/v1/scenes/lab/models/7", headers=client_auth())
    assert r.status_code == 404 and r.json()["error"] == "unknown_version"
    r = client.get("/v1/scenes/lab/models/seven/weights", headers=client_auth())
    assert r.status_code == 422 and r.json()["error"] == "invalid_request"
    r = client.get(f"/v1/scenes/lab/models/{2**63}", headers=client_auth())  # past any database integer
    assert r.status_code == 422 and r.json()["error"] == "invalid_request"
    assert client.get("/v1/scenes/nowhere/models/latest", headers=client_auth()).status_code == 404


def test_metadata_carries_a_signature_that_the_served_public_key_verifies(client, publish):
    from shared import signing

    publish()
    key = client.get("/v1/signing-key", headers=client_auth())
    assert key.status_code == 200 and key.json()["algorithm"] == "ed25519"
    body = client.get(LATEST, headers=client_auth()).json()
    public_key = signing.load_public_key(key.json()["public_key"])
    signing.verify_manifest(public_key, "lab", body["manifest"], body["signature"])
    assert key.json()["key_id"] == signing.key_id(public_key)


def test_signing_key_needs_a_client_token(client):
    assert client.get("/v1/signing-key").status_code == 401


def test_the_generated_private_key_is_readable_by_its_owner_only(client, publish, settings):
    import stat

    publish()
    assert stat.S_IMODE(settings.signing_key_path.stat().st_mode) == 0o600


def test_a_file_tampered_with_on_disk_is_refused_with_503(client, publish, settings, caplog):
    row = publish()
    assert client.get("/v1/scenes/lab/models/1/weights", headers=client_auth()).status_code == 200
    path = settings.model_dir / row.path / "weights.pt"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size; the rewrite changes the mtime, so the cached check is redone
    path.write_bytes(bytes(data))
    r = client.get("/v1/scenes/lab/models/1/weights", headers=client_auth())
    assert r.status_code == 503 and r.json()["error"] == "integrity"
    assert any("integrity" in rec.getMessage() for rec in caplog.records)
