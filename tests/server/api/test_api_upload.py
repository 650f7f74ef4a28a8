"""Uploads: accepted only when durable and valid; every rejection is a JSON error and stores nothing."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import time
import zlib
from urllib.parse import urlparse

import httpx
import pytest
from api_helpers import client_auth, encode
from sqlalchemy import func, select

from server.store.gc import collect
from server.store.tables import IdempotencyKey, Image, Job

URL = "/v1/scenes/lab/images"


def stored(db, settings) -> tuple[int, int]:
    with db.session() as s:
        rows = s.scalar(select(func.count()).select_from(Image))
    blobs = sum(1 for p in settings.blob_dir.rglob("*") if p.is_file()) if settings.blob_dir.exists() else 0
    return rows, blobs


def assert_error(response, status: int, code: str | None = None):
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error", "detail"} and body["detail"]
    if code:
        assert body["error"] == code


def test_raw_jpeg_is_stored_with_a_label_job(client, db, settings, jpeg):
    meta = {"client_id": "phone-1", "captured_at": "2026-12-14T10:00:00Z"}
    r = client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg",
                                                "X-Condo-Metadata": json.dumps(meta)})
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["scene"] == "lab" and body["status"] == "pending" and body["duplicate"] is False
    with db.session() as s:
        image = s.get(Image, body["id"])
        job = s.scalar(select(Job).where(Job.image_id == image.id))
    assert image.sha256 == body["sha256"] and image.client_id == "phone-1" and (image.width, image.height) == (64, 48)
    assert (settings.blob_dir / image.blob_path).read_bytes() == jpeg
    assert job.kind == "label" and job.state == "queued"
    assert image.meta["captured_at"] == "2026-12-14T10:00:00Z"  # kept as ISO 8601, for the track check


def test_multipart_png_with_metadata_part(client, db, png):
    meta = {"intrinsics": {"width": 64, "height": 48, "fx": 50, "fy": 50, "cx": 32, "cy": 24}}
    r = client.post(URL, headers=client_auth(), files={"image": ("a.png", png, "image/png")},
                    data={"metadata": json.dumps(meta)})
    assert r.status_code == 201, r.text
    with db.session() as s:
        assert s.get(Image, r.json()["id"]).meta["intrinsics"]["fx"] == 50


def test_same_bytes_again_is_a_201_duplicate_with_the_same_id(client, db, settings, jpeg):
    headers = {**client_auth(), "Content-Type": "image/jpeg"}
    first = client.post(URL, content=jpeg, headers=headers).json()
    second = client.post(URL, content=jpeg, headers=headers)
    assert second.status_code == 201
    assert second.json()["id"] == first["id"] and second.json()["duplicate"] is True
    assert stored(db, settings) == (1, 1)


def test_body_over_the_limit_is_413_and_stores_nothing(client, db, settings):
    big = encode(".png", 400, 300)  # random pixels do not compress: > 200 kB
    assert len(big) > settings.max_upload_bytes
    r = client.post(URL, content=big, headers={**client_auth(), "Content-Type": "image/png"})
    assert_error(r, 413, "payload_too_large")
    r = client.post(URL, headers=client_auth(), files={"image": ("a.png", big, "image/png")})
    assert_error(r, 413, "payload_too_large")
    assert stored(db, settings) == (0, 0)


def test_chunked_body_over_the_limit_is_413(client, db, settings):
    def chunks():
        for _ in range(50):
            yield b"\xff" * 10_000

    r = client.post(URL, content=chunks(), headers={**client_auth(), "Content-Type": "image/jpeg"})
    assert_error(r, 413, "payload_too_large")
    assert stored(db, settings) == (0, 0)


def test_413_is_answered_before_the_body_is_sent(live_server):
    """The server answers from Content-Length alone: the client never sends its 1 GB."""
    url = urlparse(live_server)
    with socket.create_connection((url.hostname, url.port), timeout=5) as sock:
        sock.sendall(b"POST /v1/scenes/lab/images HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer client-token-1\r\n"
                     b"Content-Type: image/jpeg\r\nContent-Length: 1000000000\r\n\r\n")
        answer = b""
        while chunk := sock.recv(65536):  # the server closes the connection after answering
            answer += chunk
    text = answer.decode(errors="replace")
    assert text.startswith("HTTP/1.1 413"), text
    assert '"payload_too_large"' in text


def test_not_an_image_is_422(client, db, settings):
    r = client.post(URL, content=b"hello, not a jpeg", headers={**client_auth(), "Content-Type": "image/jpeg"})
    assert_error(r, 422, "not_an_image")
    assert stored(db, settings) == (0, 0)


def test_truncated_jpeg_and_png_are_422(client, db, settings, jpeg, png):
    for data, kind in ((jpeg[: len(jpeg) * 2 // 3], "image/jpeg"), (png[: len(png) // 2], "image/png")):
        r = client.post(URL, content=data, headers={**client_auth(), "Content-Type": kind})
        assert_error(r, 422, "truncated_image")
    assert stored(db, settings) == (0, 0)


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def test_decompression_bomb_is_422_from_the_header(client, db, settings):
    """A 100 kB-ish PNG declaring 50000 x 50000 pixels is refused before any pixel is decoded."""
    ihdr = struct.pack(">IIBBBBB", 50_000, 50_000, 8, 0, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 1_000_000, 9)
    bomb = b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")
    r = client.post(URL, content=bomb, headers={**client_auth(), "Content-Type": "image/png"})
    assert_error(r, 422, "image_too_large")
    assert stored(db, settings) == (0, 0)


def test_content_type_that_lies_is_422(client, jpeg):
    r = client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/png"})
    assert_error(r, 422, "content_type_mismatch")


def test_wrong_media_type_is_415(client, db, settings, jpeg):
    r = client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "application/octet-stream"})
    assert_error(r, 415, "unsupported_media_type")
    r = client.post(URL, headers=client_auth(), files={"image": ("a.gif", jpeg, "image/gif")})
    assert_error(r, 415, "unsupported_media_type")
    assert stored(db, settings) == (0, 0)


def test_unknown_scene_is_404(client, db, settings, jpeg):
    r = client.post("/v1/scenes/nowhere/images", content=jpeg,
                    headers={**client_auth(), "Content-Type": "image/jpeg"})
    assert_error(r, 404, "unknown_scene")
    assert stored(db, settings) == (0, 0)


def test_bad_metadata_is_422(client, db, settings, jpeg):
    for meta in ("{not json", json.dumps({"intrinsics": {"width": -1}})):
        r = client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg",
                                                    "X-Condo-Metadata": meta})
        assert_error(r, 422, "invalid_metadata")
    assert stored(db, settings) == (0, 0)


def test_multipart_without_image_part_is_422(client, jpeg):
    r = client.post(URL, headers=client_auth(), files={"picture": ("a.jpg", jpeg, "image/jpeg")})
    assert_error(r, 422)


def test_unknown_route_is_a_json_404(client):
    assert_error(client.get("/v1/nothing-here", headers=client_auth()), 404, "not_found")


# --- idempotency -----------------------------------------------------------------------------------

def test_same_key_same_payload_replays_the_answer(client, jpeg):
    headers = {**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "k-1"}
    first = client.post(URL, content=jpeg, headers=headers)
    again = client.post(URL, content=jpeg, headers=headers)
    assert first.status_code == again.status_code == 201
    assert again.json() == first.json()


def test_same_key_again_rewrites_bytes_lost_after_the_first_answer(client, db, settings, jpeg):
    """The first answer's bytes vanished (a concurrent eviction, its answer a 503 after the commit): the
    retry that replays the answer also writes them back."""
    headers = {**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "k-lost"}
    first = client.post(URL, content=jpeg, headers=headers)
    with db.session() as s:
        blob = settings.blob_dir / s.get(Image, first.json()["id"]).blob_path
    blob.unlink()
    again = client.post(URL, content=jpeg, headers=headers)
    assert again.status_code == 201 and again.json() == first.json()
    assert blob.read_bytes() == jpeg


def test_same_key_again_with_another_declared_type_replays_the_answer(client, jpeg):
    headers = {**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "k-type"}
    first = client.post(URL, content=jpeg, headers=headers)
    again = client.post(URL, content=jpeg, headers={**headers, "Content-Type": "image/png"})
    assert first.status_code == again.status_code == 201 and again.json() == first.json()


def test_same_key_other_payload_is_422_and_records_nothing(client, db, settings, jpeg, png):
    client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "k"})
    r = client.post(URL, content=png, headers={**client_auth(), "Content-Type": "image/png", "Idempotency-Key": "k"})
    assert_error(r, 422, "idempotency_key_reused")
    # the key is reserved with the row (docs/input.md, "Eighth pass"): its blob was written before the
    # unit found the key in use, no row references it, and gc collects it
    assert stored(db, settings) == (1, 2)
    collect(db, settings.model_copy(update={"gc_grace_s": 0}))
    assert stored(db, settings) == (1, 1)


def test_keys_are_scoped_per_client_token(client, jpeg, png):
    client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "k"})
    r = client.post(URL, content=png, headers={**client_auth("client-token-2"), "Content-Type": "image/png",
                                                "Idempotency-Key": "k"})
    assert r.status_code == 201


def test_rejected_request_frees_its_key(client, jpeg):
    headers = {**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "k"}
    assert client.post(URL, content=b"garbage", headers=headers).status_code == 422
    assert client.post(URL, content=jpeg, headers=headers).status_code == 201


@pytest.fixture
def anyio_backend():
    return "asyncio"


def _key_state(db, key: str) -> str | None:
    with db.session() as s:
        return s.scalar(select(IdempotencyKey.state).where(IdempotencyKey.key == key))


@pytest.mark.anyio
async def test_same_key_while_in_flight_is_409(live_server, db, jpeg):
    release = asyncio.Event()

    async def slow_body():
        yield jpeg[:100]
        await release.wait()
        yield jpeg[100:]

    headers = {**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": "slow"}
    async with httpx.AsyncClient(base_url=live_server, timeout=10) as http:
        first = asyncio.create_task(http.post(URL, content=slow_body(), headers=headers))
        deadline = time.monotonic() + 10
        while _key_state(db, "slow") != "in_flight":  # the first request holds the key, body half sent
            assert time.monotonic() < deadline
            await asyncio.sleep(0.01)
        second = await http.post(URL, content=jpeg, headers=headers)
        release.set()
        first = await first
    assert_error(second, 409, "idempotency_in_flight")
    assert first.status_code == 201
    assert _key_state(db, "slow") == "done"
