"""What training consumes: an image with a pose label and where the label came from."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch

from server.data.scans import Frame, scan_key
from shared.geometry import Pose
from shared.preprocess import resize_for_model


@dataclass(frozen=True)
class Sample:
    image_path: Path
    pose: Pose
    scene: str
    source: Literal["gt", "teacher"] = "gt"
    scan: str | None = None  # the dataset scan the image is a frame of; None for an upload


def samples_from_frames(frames: list[Frame], source: Literal["gt", "teacher"] = "gt") -> list[Sample]:
    return [Sample(f.image_path, f.pose, f.scene, source, f.scan) for f in frames]


def trained_scans(samples: list[Sample], parent: dict | None = None) -> list[str] | None:
    """The manifest's ``trained_scans``: every dataset scan (``scene/scan``) a model has learnt a frame of, its
    parent's included. None where nobody knows: the parent's manifest does not record them, or a sample has
    no scan (an upload, which may be a frame of any scan). `condo eval --frames all` leaves these scans out
    (their frames are not unseen) and refuses None."""
    if (parent is not None and parent.get("trained_scans") is None) or any(s.scan is None for s in samples):
        return None
    return sorted({*(parent or {}).get("trained_scans", []), *(scan_key(s.scene, s.scan) for s in samples)})


def read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return image


class ImageCache:
    """Decoded images at the network's input size (uint8), read once: a round revisits each many times.

    Each image is kept once, as h x w x 3 RGB. ``batch`` gives HxWx3 BGR arrays (evaluation, the reference
    step: a BGR view of each, stacked); ``batch_tensor`` gives the same pixels as a uint8 [B, 3, h, w] RGB
    tensor laid out channels-last (the fast step augments on it)."""

    def __init__(self, preprocess_conf: dict):
        self.conf = preprocess_conf
        self._rgb: dict[Path, np.ndarray] = {}

    def _load(self, path: Path) -> np.ndarray:
        rgb = self._rgb.get(path)
        if rgb is None:
            rgb = np.ascontiguousarray(resize_for_model(read_image(path), self.conf)[:, :, ::-1])
            self._rgb[path] = rgb
        return rgb

    def get(self, path: Path) -> np.ndarray:
        """h x w x 3 BGR, as cv2 decodes (a view of the cached RGB: do not write to it)."""
        return self._load(path)[:, :, ::-1]

    def batch(self, paths: list[Path]) -> np.ndarray:
        return np.stack([self.get(p) for p in paths])

    def batch_tensor(self, paths: list[Path]) -> torch.Tensor:
        """uint8 [B, 3, h, w] RGB (channel order of the normalised input) of ``paths``, laid out channels-last
        in memory (the cache keeps h x w x 3 RGB), the layout the fast step computes in: converting it to
        float32 is then one straight pass, not a transposing copy (6.6 of a posetransformer step's ~155 ms
        on the AVX2 VM)."""
        return torch.from_numpy(np.stack([self._load(p) for p in paths])).permute(0, 3, 1, 2)
