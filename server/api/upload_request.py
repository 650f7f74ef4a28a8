"""An upload request as `POST /v1/scenes/{scene}/images` reads it: the OpenAPI declaration of its body and
parameters, its two headers (bounded), its body (raw or multipart; whole in its first message, or
streaming) and its metadata (strict JSON, then `ImageMetadata`). Storing it: `server.api.routes.images`.
"""

from __future__ import annotations

import json

from fastapi import Request
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException
from starlette.formparsers import MultiPartException

from server.api import imagecheck
from server.api.errors import ApiError
from shared.schemas import IDEMPOTENCY_HEADER, MAX_METADATA_BYTES, METADATA_HEADER, ImageMetadata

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


def media_type_of(value: str | None) -> str:
    return (value or "").split(";", 1)[0].strip().lower()


async def read_upload(request: Request, media_type: str, metadata_header: str | None) -> tuple[bytes, str, str | None]:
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
        declared = media_type_of(part.content_type)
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


async def first_message(request: Request) -> tuple[Request, bool]:
    """Whether the request's first ASGI body message holds the whole body (uvicorn hands over every body
    byte it has parsed, so a small upload usually comes whole), and the request to read it from (that
    message first, then the rest)."""
    first = await request.receive()
    pending = [first]

    async def receive():
        return pending.pop() if pending else await request.receive()

    return Request(request.scope, receive), first["type"] == "http.request" and not first.get("more_body", False)


