"""Helpers of the API tests (imported by name: pytest puts this directory on sys.path)."""

from __future__ import annotations

import cv2
import numpy as np

from condo.demo.services import free_port  # noqa: F401  (re-exported for the tests)

CLIENT, ADMIN = "client-token-1", "admin-token-1"


def client_auth(token: str = CLIENT) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def encode(ext: str, width: int = 64, height: int = 48, seed: int = 0) -> bytes:
    image = np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(ext, image)
    assert ok
    return buf.tobytes()
