"""Published model versions: metadata with an ETag (the weights' sha256), weights and ONNX downloads.

The metadata carries the version's manifest signature (``signature``) and ``GET /v1/signing-key`` the
public key that verifies it (shared.signing; docs/client.md, "Trust").

Clients poll ``latest`` with ``If-None-Match``; a 304 costs one indexed lookup and no body.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header
from fastapi.concurrency import iterate_in_threadpool, run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse

from server.api.deps import ClientAuth, DatabaseDep, SceneDep, SettingsDep, VersionPath
from server.api.errors import ApiError, responses
from server.core.config import Settings
from server.core.db import Database
from server.store import integrity, registry
from server.store.objects import model_store
from server.store.tables import ModelVersionRow
from shared import signing
from shared.checkpoint import ONNX, WEIGHTS
from shared.schemas import ModelVersion, SigningKey

router = APIRouter()


def etag_of(sha256: str) -> str:
    return f'"{sha256}"'


def matches(if_none_match: str | None, sha256: str) -> bool:
    """RFC 9110 weak comparison; accepts tags with or without quotes, lists, and ``*``."""
    if not if_none_match:
        return False
    for tag in if_none_match.split(","):
        tag = tag.strip()
        if tag == "*":
            return True
        if tag.startswith("W/"):
            tag = tag[2:]
        if tag.strip('"') == sha256:
            return True
    return False


def _find(db: Database, scene: str, version: int | None) -> ModelVersionRow | None:
    with db.session() as s:
        return registry.latest(s, scene) if version is None else registry.get_version(s, scene, version)


async def _version_or_404(db: Database, scene: str, version: int | None) -> ModelVersionRow:
    row = await run_in_threadpool(_find, db, scene, version)
    if row is None:
        what = "no published model" if version is None else f"no version {version}"
        raise ApiError(404, "unknown_version", f"scene {scene!r} has {what}")
    return row


def signature_of(settings: Settings, row: ModelVersionRow) -> str | None:
    """The version's detached ``manifest.sig`` (written at publish); None for a version published unsigned."""
    try:
        return model_store(settings).get(registry.file_key(row, signing.SIGNATURE_FILE)).decode().strip()
    except FileNotFoundError:
        return None


def _metadata_response(settings: Settings, row: ModelVersionRow, if_none_match: str | None) -> Response:
    headers = {"ETag": etag_of(row.sha256), "Cache-Control": "no-cache"}
    if matches(if_none_match, row.sha256):
        return Response(status_code=304, headers=headers)
    wire = registry.to_wire(row).model_copy(update={"signature": signature_of(settings, row)})
    return JSONResponse(wire.model_dump(), headers=headers)


def public_signing_key(settings: Settings) -> SigningKey:
    """The public half of the key publish signs with (created in the data dir on first use)."""
    try:
        key = signing.load_or_create_private_key(settings.signing_key_path, create=settings.signing_key is None)
    except signing.SigningKeyError as e:
        raise ApiError(503, "no_signing_key", str(e)) from e
    return SigningKey(algorithm=signing.ALGORITHM, public_key=signing.public_key_text(key),
                      key_id=signing.key_id(key))


async def _file_response(settings: Settings, row: ModelVersionRow, name: str, media_type: str,
                         if_none_match: str | None) -> Response:
    """The file, after `integrity.verified_object` (hashed once per change in the store): a tampered or
    damaged file is refused with 503 ``integrity`` (and a log line), never served under its original ETag.
    From a local store the file itself is sent; from an object store it is streamed, pinned to the
    object version (ETag) that was checked."""
    info = row.files.get(name)
    store, key = model_store(settings), registry.file_key(row, name)
    if info is None or not await run_in_threadpool(store.exists, key):
        raise ApiError(404, "no_such_file", f"{row.scene} v{row.version} has no {name}")
    headers = {"ETag": etag_of(info["sha256"]), "Cache-Control": "public, max-age=31536000, immutable"}
    if matches(if_none_match, info["sha256"]):
        return Response(status_code=304, headers=headers)
    try:
        checked = await run_in_threadpool(integrity.verified_object, store, key, info["sha256"])
    except integrity.IntegrityError:
        raise ApiError(503, "integrity", f"{row.scene} v{row.version} {name} does not match its sha256 on the "
                                         "server; it is not served (see the server log, `condo admin verify`)",
                       {"Retry-After": "60"}) from None
    filename = f"{row.scene}-v{row.version}-{name}"
    path = store.local_path(key)
    if path is not None:
        return FileResponse(path, media_type=media_type, headers=headers, filename=filename)
    headers.update({"Content-Length": str(info["bytes"]), "Content-Disposition": f'attachment; filename="{filename}"'})
    return StreamingResponse(iterate_in_threadpool(store.iter_bytes(key, etag=checked)), media_type=media_type,
                             headers=headers)


IfNoneMatch = Annotated[str | None, Header(alias="If-None-Match", description="an ETag this client holds")]
OK_304 = {200: {"description": "the model"}, 304: {"description": "If-None-Match matched"}}
FILE_304 = {304: {"description": "If-None-Match matched"}, **responses(401, 403, 404, 422)}


@router.get("/scenes/{scene}/models/latest", response_model=ModelVersion,
            responses={**OK_304, **responses(401, 403, 404)}, operation_id="getLatestModel",
            summary="The published version (poll with ETag)",
            description="Metadata of the version the scene's `latest` alias points at (client token). The ETag "
                        "is the weights' sha256: poll with `If-None-Match` and get 304 with no body until a new "
                        "version is published or an admin promotes another one.")
async def latest_model(_: ClientAuth, scene: SceneDep, db: DatabaseDep, settings: SettingsDep,
                       if_none_match: IfNoneMatch = None):
    return _metadata_response(settings, await _version_or_404(db, scene.name, None), if_none_match)


@router.get("/scenes/{scene}/models/{version}", response_model=ModelVersion,
            responses={**OK_304, **responses(401, 403, 404, 422)}, operation_id="getModelVersion",
            summary="One version's metadata",
            description="Manifest, metrics, parent and the sha256 and size of each file of one published "
                        "version (client token); ETag and 304 as for `latest`.")
async def model_version(version: VersionPath, _: ClientAuth, scene: SceneDep, db: DatabaseDep, settings: SettingsDep,
                        if_none_match: IfNoneMatch = None):
    return _metadata_response(settings, await _version_or_404(db, scene.name, version), if_none_match)


@router.get("/scenes/{scene}/models/{version}/weights", response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}}, "description": "weights.pt"},
                       **FILE_304, **responses(503)},
            operation_id="downloadModelWeights",
            summary="The state dict (torch.load(weights_only=True)); ETag = its sha256",
            description="`weights.pt` of one version (client token), for the client's torch runtime. Verify "
                        "its sha256 against the version's metadata before loading; the file never changes, so "
                        "it is cacheable forever.")
async def model_weights(version: VersionPath, _: ClientAuth, scene: SceneDep, db: DatabaseDep, settings: SettingsDep,
                        if_none_match: IfNoneMatch = None):
    row = await _version_or_404(db, scene.name, version)
    return await _file_response(settings, row, WEIGHTS, "application/octet-stream", if_none_match)


@router.get("/scenes/{scene}/models/{version}/onnx", response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}}, "description": "model.onnx"},
                       **FILE_304, **responses(503)},
            operation_id="downloadModelOnnx", summary="The ONNX export; ETag = its sha256",
            description="`model.onnx` of one version (client token), what the client runs with ONNX Runtime; "
                        "404 `no_such_file` for a version published without an ONNX export.")
async def model_onnx(version: VersionPath, _: ClientAuth, scene: SceneDep, db: DatabaseDep, settings: SettingsDep,
                     if_none_match: IfNoneMatch = None):
    row = await _version_or_404(db, scene.name, version)
    return await _file_response(settings, row, ONNX, "application/octet-stream", if_none_match)


@router.get("/signing-key", response_model=SigningKey, responses=responses(401, 403, 503),
            operation_id="getSigningKey",
            summary="The Ed25519 public key that verifies every published model (docs/client.md, Trust)",
            description="The public key (client token) whose signature (`signature` in every version's metadata) "
                        "covers the manifest and with it every file's sha256. Pin it in the client "
                        "(`Localizer(signing_key=...)`); trust on first use only if you opt in.")
async def signing_key(_: ClientAuth, settings: SettingsDep):
    return await run_in_threadpool(public_signing_key, settings)
