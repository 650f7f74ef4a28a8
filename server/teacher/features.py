"""Local features: OpenCV SIFT described as RootSIFT, keypoints in COLMAP's pixel convention.

COLMAP (and so pycolmap's PnP and triangulation) puts pixel centres at +0.5. OpenCV's SIFT with
``enable_precise_upscale=True`` reports keypoints with pixel centres at integers, exactly 0.5 px off, so we
shift by +0.5. Without precise upscaling the offset is 0.25 px and a map and queries would disagree.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

logger = logging.getLogger(__name__)

default_conf = {
    "max_keypoints": 1024,        # strongest kept (by SIFT response); bounds matching and PnP time
    "n_octave_layers": 3,         # Lowe's value
    "contrast_threshold": 0.02,   # lower than OpenCV's 0.04: synthetic and night images are low-contrast
    "edge_threshold": 10.0,
    "sigma": 1.6,
    "root_sift": True,            # Hellinger kernel: L1-normalise then sqrt (Arandjelovic & Zisserman 2012)
}


@dataclass
class Features:
    """Keypoints [n, 2] float64 (COLMAP pixels), descriptors [n, 128] float32 (unit L2), image size."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    width: int
    height: int

    def __len__(self) -> int:
        return len(self.keypoints)


def root_sift(descriptors: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    """RootSIFT: L1-normalise, element-wise sqrt; the result has unit L2 norm."""
    d = np.asarray(descriptors, dtype=np.float32)
    d = d / (np.abs(d).sum(axis=1, keepdims=True) + eps)
    return np.sqrt(np.maximum(d, 0.0))


def _detector(conf: dict) -> cv2.SIFT:
    return cv2.SIFT_create(nfeatures=int(conf["max_keypoints"]), nOctaveLayers=int(conf["n_octave_layers"]),
                           contrastThreshold=float(conf["contrast_threshold"]),
                           edgeThreshold=float(conf["edge_threshold"]), sigma=float(conf["sigma"]),
                           enable_precise_upscale=True)


def to_gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        gray = image
    elif image.shape[2] == 1:
        gray = image[..., 0]
    else:
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if gray.dtype != np.uint8:
        gray = np.clip(gray, 0, 255).astype(np.uint8)
    return gray


def extract(image: np.ndarray, conf: dict | None = None) -> Features:
    """SIFT keypoints and (Root)SIFT descriptors of a BGR or grey uint8 image."""
    conf = {**default_conf, **(conf or {})}
    gray = to_gray(image)
    keypoints, descriptors = _detector(conf).detectAndCompute(gray, None)
    height, width = gray.shape[:2]
    if descriptors is None or len(keypoints) == 0:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32), width, height)
    # nfeatures keeps ties too, and OpenCV may duplicate a keypoint for several orientations: cap exactly.
    order = np.argsort([-k.response for k in keypoints], kind="stable")[: int(conf["max_keypoints"])]
    xy = np.array([keypoints[i].pt for i in order], dtype=np.float64) + 0.5
    desc = descriptors[order].astype(np.float32)
    desc = root_sift(desc) if conf["root_sift"] else desc / (np.linalg.norm(desc, axis=1, keepdims=True) + 1e-8)
    return Features(xy, desc, width, height)
