"""`POST /v1/scenes/{scene}/images`: accept one image into a scene's pool (reading the request:
`server.api.upload_request`).

Order of checks: auth (401/403, `AuthMiddleware`, before the body) -> scene (404) -> media type (415)
-> idempotency key in flight (409) -> body (413, bounded while it streams) -> metadata and image (422)
-> blob (`server.store.blobs.put_blob`: written and renamed, then made durable by a syncfs shared with
the concurrent uploads, `shared.durable.GroupSync`) -> image row + label job
(`server.store.images.create_upload`, through the process's group-commit writer,
`server.store.group_commit`: committed with synchronous=FULL before the 201) -> 201. Nothing is
written before every check passed (but below: a key found in use by the unit of a whole body). A full
disk (blob or database) is 507 `insufficient_storage`.

A keyed upload whose body came whole with its first message (most small uploads) is not reserved
first: its key is reserved and answered in the row's own unit (`create_keyed_upload`), one commit
instead of two (docs/input.md, "Eighth pass"). If that unit finds the key in use (in flight: 409;
answered: replayed, or 422 for another payload), the blob it wrote before is left unreferenced for
`condo admin gc` (a replay's blob is its first request's own). So for such a request the body's and the
metadata's checks (413, 415, 422) come before 409, and a retry meeting a key in flight costs a whole
upload's work before its 409. A refused image (422) is answered by the reserving path, so a retry of an
answered request is still replayed before its image is judged.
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
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute

from server.api import imagecheck
from server.api.deps import existing_scene, principal_of
from server.api.errors import ApiError, responses
from server.api.upload_request import (
    RAW_TYPES,
    UPLOAD_BODY,
    UPLOAD_PARAMETERS,
    first_message,
    media_type_of,
    parse_metadata,
    read_upload,
    upload_headers,
)
from server.core.config import Settings
from server.core.db import Database
from server.core.security import Role
from server.store import group_commit
from server.store.blobs import blob_relpath, ensure_blob, put_blob
from server.store.idempotency import IN_FLIGHT, IdempotentRequest, KeyTakenOver, drop_key, reserve_key
from server.store.images import StoredBlob, create_keyed_upload, create_upload
from server.store.objects import blob_store
from server.store.tables import IdempotencyKey
from shared.durable import is_disk_full
from shared.schemas import IDEMPOTENCY_HEADER, ImageAccepted, ImageMetadata

logger = logging.getLogger(__name__)


class _RequestRoute(APIRoute):
    """A route whose endpoint takes the `Request` alone and returns its `Response`: FastAPI's request
    handler (dependency solving, body parsing, response validation: about 0.1 ms of the event loop per
    upload, docs/input.md, "Eighth pass") is not run. Its OpenAPI comes from the route's arguments as for
    any route (`UPLOAD_PARAMETERS`, `UPLOAD_BODY`); errors still reach the app's exception handlers."""

    def get_route_handler(self):
        endpoint = self.endpoint

        async def handler(request: Request) -> Response:
            return await endpoint(request)

        return handler


router = APIRouter(route_class=_RequestRoute)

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


def _inspect(settings: Settings, data: bytes, declared: str) -> imagecheck.ImageInfo:
    try:
        return imagecheck.inspect(data, declared, settings.max_image_pixels, settings.max_image_side)
    except imagecheck.InvalidImage as e:
        raise ApiError(422, e.error, str(e)) from e


def _store_upload(settings: Settings, writer: group_commit.GroupWriter, scene: str, data: bytes,
                  info: imagecheck.ImageInfo, meta: ImageMetadata, key: tuple[str, str] | None,
                  reserve: bool = False) -> tuple[StoredBlob, ImageAccepted | IdempotencyKey, ApiError | None]:
    """On an upload thread: the blob (`_check_and_write_blob`), then its row and label job through the
    group-commit writer, this thread waiting for the commit, then `_ensure_blob` (one hop from the event
    loop for all three: the loop does not wake in between). ``key``: (principal, Idempotency-Key), reserved
    for this request already, or with ``reserve`` in the row's own unit (`create_keyed_upload`: the second
    value is then the key's row if a request with that key came first). The third value: `_ensure_blob`'s
    failure, returned, not raised, because the row (and the key's answer) committed: the route must not
    free the key."""
    blob = _check_and_write_blob(settings, data, info)
    idem = (IdempotentRequest(key[0], key[1], _fingerprint(scene, blob.sha256, meta), writer.owner)
            if key is not None else None)
    if reserve:
        unit = functools.partial(create_keyed_upload, scene=scene, blob=blob, meta=meta, idempotency=idem,
                                 lease_s=settings.idempotency_lease_s, stale_s=settings.idempotency_stale_s)
    else:  # a concurrent upload of the same bytes on another backend is a duplicate (ON CONFLICT DO NOTHING)
        unit = functools.partial(create_upload, scene=scene, blob=blob, meta=meta, idempotency=idem)
    with _write_errors():
        answer = writer.submit(unit).result()
    if isinstance(answer, IdempotencyKey):  # nothing recorded: the key's first request answers
        return blob, answer, None
    # a deleter of another row with these bytes may have raced our commit (a duplicate checks too: it
    # repairs a row whose earlier answer failed here)
    try:
        _ensure_blob(settings, blob.blob_path, data)
    except ApiError as e:
        return blob, answer, e
    return blob, answer, None


def _store_whole(settings: Settings, writer: group_commit.GroupWriter, scene: str, data: bytes, declared: str,
                 meta: ImageMetadata, key: tuple[str, str]):
    """On an upload thread, for a keyed upload whose body came whole: the image checked and stored with
    its key reserved and answered in the row's own unit, as `_store_upload` returns it (the key's row
    instead of an answer if the key was in use). None if the image is refused (422): the reserving path
    answers it (`_upload`), so that a retry of an answered request is replayed before its image is judged."""
    try:
        info = _inspect(settings, data, declared)
        return _store_upload(settings, writer, scene, data, info, meta, key, reserve=True)
    except ApiError as e:
        if e.status == 422:  # raised before anything was written: inspect and the decode check
            return None
        raise


def _fingerprint(scene: str, sha256_hex: str, meta: ImageMetadata) -> str:
    digest = hashlib.sha256(scene.encode() + b"\0" + bytes.fromhex(sha256_hex) + b"\0")
    digest.update(json.dumps(meta.model_dump(mode="json", exclude_none=True), sort_keys=True).encode())
    return digest.hexdigest()


@router.post("/scenes/{scene}/images", status_code=201, response_model=ImageAccepted,
             responses=responses(401, 403, 404, 409, 413, 415, 422, 503, 507),
             openapi_extra={**UPLOAD_BODY, "parameters": UPLOAD_PARAMETERS, "security": [{"HTTPBearer": []}]},
             operation_id="uploadImage", summary="Upload one image (JPEG/PNG) to a scene's pool",
             description="Stores one image in the scene's pool for the teacher to label (client token). "
                         "Every check runs before anything is written (a retry whose key turns out to be in use may "
                         "leave its bytes for garbage collection); 201 means the bytes are fsynced and the "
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
    media_type = media_type_of(request.headers.get("content-type"))
    if media_type not in (*RAW_TYPES, "multipart/form-data"):
        raise ApiError(415, "unsupported_media_type",
                       f"Content-Type {media_type or 'none'}: send image/jpeg, image/png or multipart/form-data")
    writer = group_commit.group_writer(db, {"lease_s": settings.idempotency_lease_s})
    if idempotency_key is None:
        return await _upload(request, settings, writer, scene, principal, None, media_type, metadata_header)
    request, whole = await first_message(request)
    if not whole:  # the body streams: reserve the key first, so a retry meanwhile gets 409
        return await _upload(request, settings, writer, scene, principal, idempotency_key, media_type,
                             metadata_header)
    # the whole body is here: its key is reserved with its row, in one commit (docs/input.md, "Eighth pass")
    data, declared, metadata_json = await read_upload(request, media_type, metadata_header)
    meta = parse_metadata(metadata_json)
    stored = await _in_thread(_store_whole, settings, writer, scene, data, declared, meta,
                              (principal, idempotency_key))
    if stored is None:  # a refused image: answered as with the key reserved first (a replay, or its 422)
        return await _upload(request, settings, writer, scene, principal, idempotency_key, media_type,
                             metadata_header, read=(data, declared, meta))
    blob, answer, failed = stored
    if isinstance(answer, IdempotencyKey):  # the key was in use: its request answers (the blob is left to gc)
        _check_retry(answer, scene, blob.sha256, meta, idempotency_key)
        return _replay(answer)
    return _accepted(scene, blob, answer, failed)


def _refuse_in_flight(previous: IdempotencyKey, key: str) -> None:
    """409 while the request that holds the key is in flight."""
    if previous.state == IN_FLIGHT:
        raise ApiError(409, "idempotency_in_flight", f"a request with Idempotency-Key {key!r} is still being processed")


def _replay(previous: IdempotencyKey) -> JSONResponse:
    """The answer stored on an answered key, for a retry of its request."""
    return JSONResponse(previous.response, status_code=previous.status_code or 201)


def _check_retry(previous: IdempotencyKey, scene: str, sha256_hex: str, meta: ImageMetadata, key: str) -> None:
    """A request whose key has a row: 409 while that request is in flight, 422 if the row answered another
    request; otherwise its answer is this request's answer."""
    _refuse_in_flight(previous, key)
    if previous.fingerprint != _fingerprint(scene, sha256_hex, meta):
        raise ApiError(422, "idempotency_key_reused", f"Idempotency-Key {key!r} was used for a different request")


def _accepted(scene: str, blob: StoredBlob, answer: ImageAccepted, failed: ApiError | None) -> JSONResponse:
    if failed is not None:
        raise failed
    logger.info("image %d for %s (%s, %dx%d, %d bytes%s)", answer.id, scene, blob.content_type,
                blob.width, blob.height, blob.size, ", duplicate" if answer.duplicate else "")
    return JSONResponse(answer.model_dump(), status_code=201)


async def _upload(request: Request, settings: Settings, writer: group_commit.GroupWriter, scene: str,
                  principal: str, idempotency_key: str | None, media_type: str, metadata_header: str | None,
                  read: tuple[bytes, str, ImageMetadata] | None = None) -> JSONResponse:
    """An upload whose key (if any) is reserved before its body is read (``read``: the body, already read,
    of a request whose key has a row): 409 while another request holds it, the earlier answer replayed."""
    previous, held = None, False
    if idempotency_key is not None:
        previous = await _write(writer, functools.partial(
            reserve_key, principal=principal, key=idempotency_key, owner=writer.owner,
            lease_s=settings.idempotency_lease_s, stale_s=settings.idempotency_stale_s))
        if previous is not None:
            _refuse_in_flight(previous, idempotency_key)
    reserved = idempotency_key is not None and previous is None
    if reserved:
        writer.hold(principal, idempotency_key)
        held = True
    try:
        if read is None:
            data, declared, metadata_json = await read_upload(request, media_type, metadata_header)
            meta = parse_metadata(metadata_json)
        else:
            data, declared, meta = read
        if previous is not None:  # a retry of a request that has its answer: the same request, the same answer
            sha = hashlib.sha256(data).hexdigest()
            _check_retry(previous, scene, sha, meta, idempotency_key)
            stored_as = imagecheck.sniff(data)  # the stored blob's type (the declared one is not fingerprinted)
            if (previous.status_code or 201) == 201 and stored_as is not None:  # a 503 below may have preceded
                await _in_thread(_ensure_blob, settings, blob_relpath(sha, stored_as), data)
            return _replay(previous)
        info = _inspect(settings, data, declared)
        blob, answer, failed = await _in_thread(_store_upload, settings, writer, scene, data, info, meta,
                                                (principal, idempotency_key) if reserved else None)
        reserved = False  # the key row now holds the answer
        return _accepted(scene, blob, answer, failed)
    finally:
        if reserved:
            try:
                await writer.run(lambda s: drop_key(s, principal, idempotency_key, writer.owner))
            except Exception as e:  # e.g. disk full: the key goes stale within the lease, the retry takes it
                logger.warning("could not free Idempotency-Key %r: %s", idempotency_key, e)
        if held:
            writer.release(principal, idempotency_key)
