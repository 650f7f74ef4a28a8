"""Real checkpoints (posenet, small backbone, ONNX export) and real JPEG images for the client tests."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from shared.checkpoint import save_checkpoint
from shared.models.apr import build_model
from shared.preprocess import default_conf

SCENE = "s"


def make_checkpoint(out_dir: Path, seed: int, arch: str = "posenet", onnx: bool = True, **fields) -> Path:
    torch.manual_seed(seed)
    model = build_model(arch, backbone="small", scenes=[SCENE], pretrained=False)
    with torch.no_grad():  # distinct, non-trivial outputs per seed
        model.set_position_normalization(SCENE, [float(seed), 2.0, -1.0], 5.0)
    save_checkpoint(model, out_dir, default_conf, onnx=onnx, **fields)
    return out_dir


@pytest.fixture(scope="session")
def checkpoint_factory(tmp_path_factory):
    """make(seed, arch="posenet", onnx=True) -> a fresh checkpoint directory."""
    root = tmp_path_factory.mktemp("ckpt-factory")
    counter = iter(range(1_000_000))

    def make(seed: int, arch: str = "posenet", onnx: bool = True, **fields) -> Path:
        return make_checkpoint(root / f"c{next(counter)}", seed, arch, onnx, **fields)

    return make


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory) -> list[Path]:
    """Two posenet checkpoints with different weights (versions 'a' and 'b' of one scene)."""
    root = tmp_path_factory.mktemp("ckpts")
    return [make_checkpoint(root / f"ckpt{seed}", seed) for seed in (0, 1)]


@pytest.fixture(scope="session")
def image_bgr() -> np.ndarray:
    """A 320x240 textured frame (smoothed noise, so JPEG and resizing behave like on a photo)."""
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    return cv2.resize(noise, (320, 240), interpolation=cv2.INTER_CUBIC)


@pytest.fixture(scope="session")
def jpeg_bytes(image_bgr) -> bytes:
    ok, buffer = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buffer.tobytes()
