"""What a caller may hand the client as an image: a numpy array (BGR or RGB), encoded bytes, or a path."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from shared.preprocess import decode_image

ImageInput = np.ndarray | bytes | bytearray | memoryview | str | os.PathLike
COLORS = ("bgr", "rgb")
JPEG_MAGIC = b"\xff\xd8\xff"


def is_jpeg(data: bytes) -> bool:
    return bytes(data[:3]) == JPEG_MAGIC


def load_image(image: ImageInput, color: str = "bgr") -> tuple[np.ndarray, bytes | None]:
    """(uint8 HxWx3 BGR, the encoded bytes when the input was encoded). ValueError on anything else.

    `color` says how a numpy input is ordered; encoded inputs and files are always decoded to BGR.
    """
    if color not in COLORS:
        raise ValueError(f"color must be one of {COLORS}, got {color!r}")
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8:
            raise ValueError(f"expected a uint8 image, got dtype {image.dtype}")
        if image.ndim == 2:
            return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), None
        if image.ndim != 3 or image.shape[2] not in (3, 4):
            raise ValueError(f"expected an HxW, HxWx3 or HxWx4 image, got shape {image.shape}")
        if image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_RGBA2BGR if color == "rgb" else cv2.COLOR_BGRA2BGR)
        elif color == "rgb":
            image = image[:, :, ::-1]
        return image, None
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        return decode_image(data), data
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise ValueError(f"cannot read image {path}: {e.strerror or e}") from e
        try:
            return decode_image(data), data
        except ValueError as e:
            raise ValueError(f"{path}: not a decodable image") from e
    raise ValueError(f"unsupported image type {type(image).__name__}: pass a numpy array, bytes or a path")


def to_jpeg(image_bgr: np.ndarray | None, encoded: bytes | None = None, quality: int = 95) -> bytes:
    """JPEG bytes for upload: the caller's own JPEG untouched, anything else encoded at `quality`."""
    if encoded is not None and is_jpeg(encoded):
        return encoded
    if image_bgr is None:
        image_bgr = decode_image(encoded)
    ok, buffer = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("image could not be encoded as JPEG")
    return buffer.tobytes()
