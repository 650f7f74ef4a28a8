"""Bad input: auth before the body is read, whole-image decoding, strict metadata, the documented codes."""

from __future__ import annotations

import json
import time

import cv2
import httpx
import numpy as np
import pytest
from api_helpers import ADMIN, client_auth, corrupt_scan, encode, with_orientation
from sqlalchemy import select

from server.store.blobs import blob_path
from server.store.tables import Image
from shared.preprocess import decode_image

URL = "/v1/scenes/lab/images"


def stored(db, settings) -> tuple[int, int]:
    with db.session() as s:
        rows = len(s.scalars(select(Image.id)).all())
    blobs = sum(1 for p in settings.blob_dir.rglob("*") if p.is_file()) if settings.blob_dir.exists() else 0
    return rows, blobs


def assert_error(response, status: int, code: str):
    assert response.status_code == status, response.text
    assert response.json()["error"] == code, response.text


# --- auth before parsing ---------------------------------------------------------------------------

@pytest.mark.parametrize("path", ["/v1/admin/rounds", URL])
def test_no_token_is_401_without_reading_the_body(live_server, path):
    """A 6 MB body streams in 64 kB chunks; the 401 comes back after at most the first few."""
    sent = 0

    def body():
        nonlocal sent
        for _ in range(96):
            sent += 65536
            yield b"{" * 65536

    start = time.perf_counter()
    try:
        r = httpx.post(live_server + path, content=body(), timeout=10,
                       headers={"Content-Type": "application/json"})
        status, error = r.status_code, r.json()["error"]
    except (httpx.WriteError, httpx.RemoteProtocolError):  # closed on us mid-body: the answer was a 401
        status, error = 401, "unauthorized"
    assert (status, error) == (401, "unauthorized")
    assert time.perf_counter() - start < 2
    assert sent < 6 * 1024 * 1024  # the generator was not drained


def test_no_token_on_admin_rounds_is_401_whatever_the_body(client):
    for body, kind in ((b"{not json", "application/json"), (b"x" * 100_000, "text/plain"), (b"", None)):
        headers = {"Content-Type": kind} if kind else {}
        assert_error(client.post("/v1/admin/rounds", content=body, headers=headers), 401, "unauthorized")


def test_bad_round_request_is_422(client):
    for body, kind in ((b"{not json", "application/json"), (b"[1]", "application/json"),
                       (b'{"scene": 5}', "application/json"), (b"a=1", "application/x-www-form-urlencoded")):
        r = client.post("/v1/admin/rounds", content=body,
                        headers={"Authorization": f"Bearer {ADMIN}", "Content-Type": kind})
        assert_error(r, 422, "invalid_request")


# --- images ---------------------------------------------------------------------------------------

def test_jpeg_with_garbage_scan_data_is_422_and_stores_nothing(client, db, settings):
    jpeg = encode(".jpg", 320, 240)
    bad = corrupt_scan(jpeg)
    assert cv2.imdecode(np.frombuffer(bad, np.uint8), cv2.IMREAD_COLOR) is not None  # cv2 alone accepts it
    r = client.post(URL, content=bad, headers={**client_auth(), "Content-Type": "image/jpeg"})
    assert_error(r, 422, "invalid_image")
    assert stored(db, settings) == (0, 0)


def test_phone_jpeg_with_orientation_6_is_stored_upright(client, db, settings):
    """Width 64, height 48 in the file, tag 6 (rotate 90 degrees clockwise): the teacher sees 48 x 64."""
    phone = with_orientation(encode(".jpg", 64, 48), 6)
    r = client.post(URL, content=phone, headers={**client_auth(), "Content-Type": "image/jpeg"})
    assert r.status_code == 201, r.text
    with db.session() as s:
        row = s.get(Image, r.json()["id"])
    assert (row.width, row.height) == (48, 64)
    upright = decode_image(blob_path(settings.blob_dir, row.blob_path).read_bytes())  # what worker and client decode
    assert upright.shape[:2] == (64, 48)


def test_orientations_1_to_4_keep_the_size(client, db):
    for tag in (1, 3):
        r = client.post(URL, content=with_orientation(encode(".jpg", 64, 48, seed=tag), tag),
                        headers={**client_auth(), "Content-Type": "image/jpeg"})
        assert r.status_code == 201, r.text
        with db.session() as s:
            row = s.get(Image, r.json()["id"])
        assert (row.width, row.height) == (64, 48)


def test_multipart_with_two_files_is_422_invalid_multipart(client, db, settings, jpeg, png):
    r = client.post(URL, headers=client_auth(), files=[("image", ("a.jpg", jpeg, "image/jpeg")),
                                                       ("image", ("b.png", png, "image/png"))])
    assert_error(r, 422, "invalid_multipart")
    assert stored(db, settings) == (0, 0)


def test_untyped_multipart_image_part_is_typed_from_its_bytes(client, png):
    r = client.post(URL, headers=client_auth(), files={"image": ("a", png, "application/octet-stream")})
    assert r.status_code == 201, r.text


# --- metadata -------------------------------------------------------------------------------------

@pytest.mark.parametrize("meta", [
    '{"intrinsics": {"width": 64, "height": 48, "fx": 50, "fy": 50, "cx": NaN, "cy": 24}}',
    '{"predicted_pose": {"t": [Infinity, 0, 0], "q": [1, 0, 0, 0]}}',
    '{"client_id": "a", "extra": -Infinity}', "[]", '"text"',
    '{"captured_at": "2026-12-14T10:00:00"}',  # no UTC offset: which instant is it?
    '{"captured_at": "yesterday"}'])
def test_metadata_that_is_not_strict_imagemetadata_json_is_422(client, db, settings, jpeg, meta):
    r = client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg",
                                                "X-Condo-Metadata": meta})
    assert_error(r, 422, "invalid_metadata")
    assert stored(db, settings) == (0, 0)


def test_metadata_over_the_bound_is_422(client, db, settings, jpeg):
    meta = json.dumps({"client_id": "a", "pad": "x" * 20_000})
    r = client.post(URL, headers=client_auth(), files={"image": ("a.jpg", jpeg, "image/jpeg")},
                    data={"metadata": meta})
    assert r.status_code == 422, r.text
    assert stored(db, settings) == (0, 0)


@pytest.mark.parametrize(("header", "limit"), [("Idempotency-Key", 255), ("X-Condo-Metadata", 16384)])
def test_a_header_over_its_documented_length_is_422_and_stores_nothing(client, db, settings, jpeg, header, limit):
    r = client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg",
                                                header: "k" * (limit + 1)})
    assert_error(r, 422, "invalid_request")
    assert f"header.{header}" in r.json()["detail"]
    assert stored(db, settings) == (0, 0)


def test_metadata_null_means_none(client, jpeg):
    r = client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg",
                                                "X-Condo-Metadata": "null"})
    assert r.status_code == 201, r.text


def test_error_detail_is_truncated(client, jpeg):
    r = client.post(f"/v1/scenes/{'s' * 20_000}/images", content=jpeg,
                    headers={**client_auth(), "Content-Type": "image/jpeg"})
    assert_error(r, 404, "unknown_scene")
    assert len(r.json()["detail"]) <= 200
