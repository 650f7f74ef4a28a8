"""Upload validation: is it a whole JPEG/PNG of a sane size? Read from the header before decoding.

The pixel limit is checked on the dimensions the header declares, so a decompression bomb (a tiny file
that claims 50 000 x 50 000 pixels) is refused without allocating anything. A JPEG must reach its EOI
marker after the scan data and a PNG its IEND chunk: libjpeg decodes truncated files with grey fill.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

JPEG, PNG = "image/jpeg", "image/png"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


class InvalidImage(ValueError):
    def __init__(self, error: str, detail: str):
        super().__init__(detail)
        self.error = error


@dataclass(frozen=True)
class ImageInfo:
    content_type: str
    width: int
    height: int


def sniff(data: bytes) -> str | None:
    if data.startswith(b"\xff\xd8\xff"):
        return JPEG
    if data.startswith(PNG_SIGNATURE):
        return PNG
    return None


def _jpeg_info(data: bytes) -> tuple[int, int]:
    pos, size = 2, None
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise InvalidImage("invalid_image", f"corrupt JPEG: no marker at byte {pos}")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2: pos + 4])
        if length < 2 or pos + 2 + length > len(data):
            raise InvalidImage("truncated_image", "truncated JPEG: a segment runs past the end")
        if marker in SOF_MARKERS:
            height, width = struct.unpack(">HH", data[pos + 5: pos + 9])
            size = (width, height)
        if marker == 0xDA:  # start of scan: entropy-coded data follows, then EOI
            if size is None:
                raise InvalidImage("invalid_image", "corrupt JPEG: scan data before any frame header")
            if data.find(b"\xff\xd9", pos + 2 + length) < 0:
                raise InvalidImage("truncated_image", "truncated JPEG: no end-of-image marker")
            return size
        pos += 2 + length
    raise InvalidImage("truncated_image", "truncated JPEG: ends before the scan data")


def _png_info(data: bytes) -> tuple[int, int]:
    pos, size = len(PNG_SIGNATURE), None
    while pos + 12 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos: pos + 8])
        end = pos + 12 + length
        if end > len(data):
            break
        if zlib.crc32(data[pos + 4: pos + 8 + length]) != struct.unpack(">I", data[end - 4: end])[0]:
            raise InvalidImage("invalid_image", f"corrupt PNG: bad CRC in chunk {kind!r}")
        if kind == b"IHDR":
            size = struct.unpack(">II", data[pos + 8: pos + 16])
        if kind == b"IEND":
            if size is None:
                raise InvalidImage("invalid_image", "corrupt PNG: no IHDR chunk")
            return size
        pos = end
    raise InvalidImage("truncated_image", "truncated PNG: no IEND chunk")


def inspect(data: bytes, declared: str, max_pixels: int, max_side: int) -> ImageInfo:
    """Format and size from the header; raises InvalidImage (-> 422) with a clear reason."""
    kind = sniff(data)
    if kind is None:
        raise InvalidImage("not_an_image", "the body is neither a JPEG nor a PNG")
    if kind != declared:
        raise InvalidImage("content_type_mismatch", f"declared {declared} but the bytes are {kind}")
    width, height = _jpeg_info(data) if kind == JPEG else _png_info(data)
    if width <= 0 or height <= 0:
        raise InvalidImage("invalid_image", f"image declares {width}x{height} pixels")
    if width * height > max_pixels or max(width, height) > max_side:
        raise InvalidImage("image_too_large", f"{width}x{height} pixels is over the limit "
                           f"({max_pixels} pixels, {max_side} per side)")
    return ImageInfo(kind, width, height)


def decode_check(data: bytes, info: ImageInfo) -> None:
    """Decode fully (the header may lie about the data); raises InvalidImage."""
    import cv2
    import numpy as np

    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as e:
        raise InvalidImage("invalid_image", f"cannot decode the image: {e.msg if hasattr(e, 'msg') else e}") from e
    if image is None:
        raise InvalidImage("invalid_image", "cannot decode the image")
    if image.shape[1] != info.width or image.shape[0] != info.height:
        raise InvalidImage("invalid_image", "decoded size differs from the header's")
