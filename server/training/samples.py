"""What training consumes: an image with a pose label and where the label came from."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from server.data.scans import Frame
from shared.geometry import Pose
from shared.preprocess import resize_for_model


@dataclass(frozen=True)
class Sample:
    image_path: Path
    pose: Pose
    scene: str
    source: Literal["gt", "teacher"] = "gt"


def samples_from_frames(frames: list[Frame], source: Literal["gt", "teacher"] = "gt") -> list[Sample]:
    return [Sample(f.image_path, f.pose, f.scene, source) for f in frames]


def read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return image


class ImageCache:
    """Decoded images at the network's input size (uint8), read once: a round revisits each many times."""

    def __init__(self, preprocess_conf: dict):
        self.conf = preprocess_conf
        self._images: dict[Path, np.ndarray] = {}

    def get(self, path: Path) -> np.ndarray:
        image = self._images.get(path)
        if image is None:
            image = resize_for_model(read_image(path), self.conf)
            self._images[path] = image
        return image

    def batch(self, paths: list[Path]) -> np.ndarray:
        return np.stack([self.get(p) for p in paths])
