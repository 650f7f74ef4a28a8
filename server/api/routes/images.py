"""`POST /v1/scenes/{scene}/images`: accept one image into a scene's pool.

Order of checks: auth (401/403, `AuthMiddleware`, before the body) -> scene
(404) -> media type (415) -> idempotency key in flight (409) -> body
(413, bounded while it streams) -> metadata and image (422) -> blob (`server.store.blobs.put_blob`: written
and renamed, then made durable by a syncfs shared with the concurrent uploads, `shared.durable.GroupSync`)
-> image row + label job (`server.store.images.create_upload`, through the process's group-commit writer,
`server.store.group_commit`: committed with synchronous=FULL before the 201) -> 201. Nothing is
written before every check passed. A full disk (blob or database) is 507 `insufficient_storage`.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import functools
import hashlib
import json
import logging
import weakref
from concurrent.futures import ThreadPoolExecutor

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException
from starlette.formparsers import MultiPartException

from server.api import imagecheck
from server.api.deps import existing_scene, principal_of
from server.api.errors import ApiError, responses
from server.core.config import Settings
from server.core.db import Database
from server.core.security import Role
from server.store import group_commit
from server.store.blobs import blob_relpath, ensure_blob, put_blob
from server.store.idempotency import IN_FLIGHT, IdempotentRequest, KeyTakenOver, drop_key, reserve_key
from server.store.images import StoredBlob, create_upload
from server.store.objects import blob_store
from shared.durable import is_disk_full
from shared.schemas import IDEMPOTENCY_HEADER, MAX_METADATA_BYTES, METADATA_HEADER, ImageAccepted, ImageMetadata

logger = logging.getLogger(__name__)
router = APIRouter()

RAW_TYPES = (imagecheck.JPEG, imagecheck.PNG)
UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "description": f"raw JPEG/PNG bytes (metadata in the {METADATA_HEADER} header as ImageMetadata "
                       "JSON), or multipart/form-data with a file part `image` and a text part `metadata`",
        "content": {
            imagecheck.JPEG: {"schema": {"type": "string", "format": "binary"}},
            imagecheck.PNG: {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object", "required": ["image"],
                    "properties": {"image": {"type": "string", "format": "binary"},
                                   "metadata": {"type": "string", "description": "ImageMetadata JSON"}}},
                # an image part without a type (or application/octet-stream) is typed from its bytes
                "encoding": {"image": {"contentType": "image/jpeg, image/png, application/octet-stream"}}},
        },
    }
}

# The route solves no FastAPI dependency (each node costs CPU on every upload, docs/input.md, "Seventh
# pass"): it reads its principal from `AuthMiddleware`'s answer and its two headers itself, and declares
# them here as FastAPI would from parameters (the same OpenAPI: tests/server/api/test_api_docs.py).
HEADER_LIMITS = {IDEMPOTENCY_HEADER: 255, METADATA_HEADER: MAX_METADATA_BYTES}
METADATA_DOC = "ImageMetadata as strict JSON (no NaN/Infinity); `null` or absent: no metadata"
UPLOAD_PARAMETERS = [
    {"name": "scene", "in": "path", "required": True, "schema": {"type": "string", "title": "Scene"}},
    {"name": IDEMPOTENCY_HEADER, "in": "header", "required": False,
     "schema": {"anyOf": [{"type": "string", "maxLength": HEADER_LIMITS[IDEMPOTENCY_HEADER]}, {"type": "null"}],
                "title": IDEMPOTENCY_HEADER}},
    {"name": METADATA_HEADER, "in": "header", "required": False, "description": METADATA_DOC,
     "schema": {"anyOf": [{"type": "string", "maxLength": HEADER_LIMITS[METADATA_HEADER]}, {"type": "null"}],
                "description": METADATA_DOC, "title": METADATA_HEADER}},
]


def upload_headers(request: Request) -> tuple[str | None, str | None]:
    """(Idempotency-Key, metadata JSON) of an upload, each absent or within its length (422
    `invalid_request` otherwise, worded as FastAPI's header validation words it)."""
    values = {name: request.headers.get(name) for name in HEADER_LIMITS}
    too_long = [f"header.{name}: String should have at most {limit} characters"
                for name, limit in HEADER_LIMITS.items() if values[name] is not None and len(values[name]) > limit]
    if too_long:
        raise ApiError(422, "invalid_request", "; ".join(too_long))
    return values[IDEMPOTENCY_HEADER], values[METADATA_HEADER]


_known_scenes: weakref.WeakKeyDictionary[Database, set[str]] = weakref.WeakKeyDictionary()


async def upload_scene(scene: str, request: Request) -> str:
    """The ``{scene}`` of an upload, 404 `unknown_scene` if there is none (`existing_scene`). The upload
    needs only the name, and scenes are never deleted, so a scene found once is remembered per database
    in this process: later uploads skip the query and its thread hop (docs/input.md, "Ingest")."""
    db = request.app.state.db
    known = _known_scenes.setdefault(db, set())
    if scene not in known:
        await existing_scene(scene, db)
        known.add(scene)
    return scene


def _no_constants(name: str):
    raise ValueError(f"{name} is not JSON (strict JSON has no NaN or Infinity)")


def parse_metadata(text: str | None) -> ImageMetadata:
    """Strict JSON (RFC 8259: no NaN/Infinity), at most MAX_METADATA_BYTES, then ImageMetadata; 422."""
    if text is None:
        return ImageMetadata()
    if len(text) > MAX_METADATA_BYTES:
        raise ApiError(422, "invalid_metadata", f"metadata is over {MAX_METADATA_BYTES} bytes")
    try:
        value = json.loads(text, parse_constant=_no_constants)
    except ValueError as e:
        raise ApiError(422, "invalid_metadata", f"metadata is not strict JSON: {e}") from e
    if value is None:
        return ImageMetadata()
    try:
        return ImageMetadata.model_validate(value)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "metadata"
        raise ApiError(422, "invalid_metadata", f"metadata is not valid ImageMetadata JSON: "
                       f"{where}: {first.get('msg')}") from e


def _media_type(value: str | None) -> str:
    return (value or "").split(";", 1)[0].strip().lower()


def _storage_full(e: BaseException) -> ApiError:
    logger.error("upload refused, storage full: %s", e)
    return ApiError(507, "insufficient_storage", "the server is out of storage space; retry later "
                    "(nothing of this upload was stored)", {"Retry-After": "60"})


_blob_threads = ThreadPoolExecutor(max_workers=32, thread_name_prefix="condo-upload")  # decode + fsync


async def _in_thread(fn, *args):
    """``fn(*args)`` on the upload threads, in this request's context (its request id on log lines): a
    plain executor hop, lighter than anyio's `run_in_threadpool` (no capacity limiter, no cancel scope)."""
    return await asyncio.get_running_loop().run_in_executor(_blob_threads, contextvars.copy_context().run,
                                                            fn, *args)


def _check_and_write_blob(settings: Settings, data: bytes, info: imagecheck.ImageInfo) -> StoredBlob:
    """Hash, decode check (422), then the blob, durable before this returns (written without fsync, then one
    syncfs shared with the concurrent uploads): the row comes after, so a crash between them leaves an
    orphan blob (collected by `server.store.gc`), never a row without its bytes. On the upload threads:
    hashing, decoding and syncing release the GIL, and the event loop must not wait to take it back."""
    sha = hashlib.sha256(data).hexdigest()  # once: the fingerprint and the blob name both use it
    try:
        imagecheck.decode_check(data, info)
    except imagecheck.InvalidImage as e:
        raise ApiError(422, e.error, str(e)) from e
    try:
        _, rel = put_blob(blob_store(settings), data, info.content_type, sha256=sha)
    except OSError as e:
        if is_disk_full(e):
            raise _storage_full(e) from e
        raise
    return StoredBlob(sha256=sha, blob_path=rel, content_type=info.content_type, size=len(data),
                      width=info.width, height=info.height)


def _ensure_blob(settings: Settings, rel: str, data: bytes) -> None:
    """`ensure_blob` after the row committed (docs/server.md, "Deleting a shared blob"), on an upload thread:
    a local file that is there costs one stat. A failure is 503 (the row stands; the same request again,
    answered as a duplicate, repairs the bytes)."""
    try:
        rewritten = ensure_blob(blob_store(settings), rel, data)
    except Exception as e:  # the row is committed; the same request again repairs its bytes
        if is_disk_full(e):
            raise _storage_full(e) from e
        logger.error("blob %s could not be checked or rewritten after its row committed: %s", rel, e)
        raise ApiError(503, "storage_unavailable", "the image was recorded but its bytes could not be "
                       "verified; send the same request again", {"Retry-After": "5"}) from e
    if rewritten:
        logger.warning("blob %s was deleted by a concurrent eviction as its row committed; written again", rel)


def _store(scene: str, blob: StoredBlob, meta: ImageMetadata, idem: IdempotentRequest | None, session):
    """One unit of a group commit (a concurrent upload of the same bytes on another backend is a
    duplicate: `create_upload` inserts with ON CONFLICT DO NOTHING)."""
    return create_upload(session, scene, blob, meta, idem)


@contextlib.contextmanager
def _write_errors():
    """What a failed group-commit unit answers: 409 for a key taken over, 507 for a full disk, else itself."""
    try:
        yield
    except KeyTakenOver as e:  # our key looked dead and a retry took it: that retry answers, not we
        raise ApiError(409, "idempotency_in_flight", str(e)) from e
    except Exception as e:
        if group_commit.is_disk_full(e) or is_disk_full(e):
            raise _storage_full(e) from e
        raise


async def _write(writer: group_commit.GroupWriter, fn):
    """Run ``fn(session)`` in the next group commit (awaited on the event loop)."""
    with _write_errors():
        return await writer.run(fn)


def _store_upload(settings: Settings, writer: group_commit.GroupWriter, scene: str, data: bytes,
                  info: imagecheck.ImageInfo, meta: ImageMetadata,
                  key: tuple[str, str] | None) -> tuple[StoredBlob, ImageAccepted, ApiError | None]:
    """On an upload thread: the blob (`_check_and_write_blob`), then its row and label job through the
    group-commit writer, this thread waiting for the commit, then `_ensure_blob` (one hop from the event
    loop for all three: the loop does not wake in between). ``key``: (principal, Idempotency-Key) reserved
    for this request. Its third value: `_ensure_blob`'s failure, returned, not raised, because the row (and
    the key's answer) committed: the route must not free the key."""
    blob = _check_and_write_blob(settings, data, info)
    idem = (IdempotentRequest(key[0], key[1], _fingerprint(scene, blob.sha256, meta), writer.owner)
            if key is not None else None)
    with _write_errors():
        answer = writer.submit(lambda s: _store(scene, blob, meta, idem, s)).result()
    # a deleter of another row with these bytes may have raced our commit (a duplicate checks too: it
    # repairs a row whose earlier answer failed here)
    try:
        _ensure_blob(settings, blob.blob_path, data)
    except ApiError as e:
        return blob, answer, e
    return blob, answer, None


def _fingerprint(scene: str, sha256_hex: str, meta: ImageMetadata) -> str:
    digest = hashlib.sha256(scene.encode() + b"\0" + bytes.fromhex(sha256_hex) + b"\0")
    digest.update(json.dumps(meta.model_dump(mode="json", exclude_none=True), sort_keys=True).encode())
    return digest.hexdigest()


async def _read_upload(request: Request, media_type: str, metadata_header: str | None) -> tuple[bytes, str, str | None]:
    """(bytes, declared image type, metadata JSON) from a raw or a multipart body."""
    if media_type in RAW_TYPES:
        return await request.body(), media_type, metadata_header
    try:
        form = await request.form(max_files=1, max_fields=1, max_part_size=MAX_METADATA_BYTES)
    except MultiPartException as e:
        raise ApiError(422, "invalid_multipart", f"malformed multipart body: {e.message}") from e
    except HTTPException as e:  # Starlette turns MultiPartException (e.g. two files) into a 400 inside an app
        raise ApiError(422, "invalid_multipart", f"malformed multipart body: {e.detail}") from e
    try:
        part = form.get("image")
        if not isinstance(part, UploadFile):
            raise ApiError(422, "missing_image", "multipart upload needs a file part named 'image'")
        declared = _media_type(part.content_type)
        data = await part.read()
        if declared in ("", "application/octet-stream"):  # untyped part (the schema's encoding allows it)
            declared = imagecheck.sniff(data) or imagecheck.JPEG  # not an image either way: 422 not_an_image
        if declared not in RAW_TYPES:
            raise ApiError(415, "unsupported_media_type",
                           f"image part has type {declared}; send image/jpeg or image/png")
        metadata = form.get("metadata")
        if metadata is not None and not isinstance(metadata, str):
            raise ApiError(422, "invalid_metadata", "the 'metadata' part must be text (ImageMetadata JSON)")
        return data, declared, metadata if metadata is not None else metadata_header
    finally:
        await form.close()


@router.post("/scenes/{scene}/images", status_code=201, response_model=ImageAccepted,
             responses=responses(401, 403, 404, 409, 413, 415, 422, 503, 507),
             openapi_extra={**UPLOAD_BODY, "parameters": UPLOAD_PARAMETERS, "security": [{"HTTPBearer": []}]},
             operation_id="uploadImage", summary="Upload one image (JPEG/PNG) to a scene's pool",
             description="Stores one image in the scene's pool for the teacher to label (client token). "
                         "Every check runs before anything is written; 201 means the bytes are fsynced and the "
                         "row committed. The same bytes twice give the same image id (`duplicate: true`); an "
                         f"`{IDEMPOTENCY_HEADER}` header makes a retry return the first answer, 409 while the "
                         "first is still in flight (a key whose server died is freed within "
                         "`idempotency_lease_s`); 507 when the server's disk is full.")
async def upload_image(request: Request):
    # no dependency to solve (UPLOAD_PARAMETERS): settings and database straight from the app state
    settings, db = request.app.state.settings, request.app.state.db
    principal = principal_of(request, Role.client)
    scene = await upload_scene(request.path_params["scene"], request)
    idempotency_key, metadata_header = upload_headers(request)
    media_type = _media_type(request.headers.get("content-type"))
    if media_type not in (*RAW_TYPES, "multipart/form-data"):
        raise ApiError(415, "unsupported_media_type",
                       f"Content-Type {media_type or 'none'}: send image/jpeg, image/png or multipart/form-data")

    writer = group_commit.group_writer(db, {"lease_s": settings.idempotency_lease_s})
    previous, held = None, False
    if idempotency_key is not None:
        previous = await _write(writer, functools.partial(
            reserve_key, principal=principal, key=idempotency_key, owner=writer.owner,
            lease_s=settings.idempotency_lease_s, stale_s=settings.idempotency_stale_s))
        if previous is not None and previous.state == IN_FLIGHT:
            raise ApiError(409, "idempotency_in_flight",
                           f"a request with Idempotency-Key {idempotency_key!r} is still being processed")
    reserved = idempotency_key is not None and previous is None
    if reserved:
        writer.hold(principal, idempotency_key)
        held = True
    try:
        data, declared, metadata_json = await _read_upload(request, media_type, metadata_header)
        meta = parse_metadata(metadata_json)
        if previous is not None:  # a retry of a request that has its answer: the same request, the same answer
            sha = hashlib.sha256(data).hexdigest()
            if previous.fingerprint != _fingerprint(scene, sha, meta):
                raise ApiError(422, "idempotency_key_reused",
                               f"Idempotency-Key {idempotency_key!r} was used for a different request")
            stored_as = imagecheck.sniff(data)  # the stored blob's type (the declared one is not fingerprinted)
            if (previous.status_code or 201) == 201 and stored_as is not None:  # a 503 below may have preceded
                await _in_thread(_ensure_blob, settings, blob_relpath(sha, stored_as), data)
            return JSONResponse(previous.response, status_code=previous.status_code or 201)
        try:
            info = imagecheck.inspect(data, declared, settings.max_image_pixels, settings.max_image_side)
        except imagecheck.InvalidImage as e:
            raise ApiError(422, e.error, str(e)) from e
        blob, answer, failed = await _in_thread(_store_upload, settings, writer, scene, data, info, meta,
                                                (principal, idempotency_key) if reserved else None)
        reserved = False  # the key row now holds the answer
        if failed is not None:
            raise failed
        logger.info("image %d for %s (%s, %dx%d, %d bytes%s)", answer.id, scene, info.content_type,
                    info.width, info.height, len(data), ", duplicate" if answer.duplicate else "")
        return JSONResponse(answer.model_dump(), status_code=201)
    finally:
        if reserved:
            try:
                await writer.run(lambda s: drop_key(s, principal, idempotency_key, writer.owner))
            except Exception as e:  # e.g. disk full: the key goes stale within the lease, the retry takes it
                logger.warning("could not free Idempotency-Key %r: %s", idempotency_key, e)
        if held:
            writer.release(principal, idempotency_key)
