"""What a dataset is: scans of frames with known poses, and the camera intrinsics.

These types live apart from `server.data.scans` (which reads datasets and splits them) so that the
format readers in `server.data.loaders` can build them without importing the module that imports them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.geometry import Pose

ROLES = ("train", "inference")


class DatasetError(ValueError):
    """A dataset directory or file that cannot be read as what it claims to be."""


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)

    def to_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Frame:
    image_path: Path
    pose: Pose
    scan: str
    scene: str
    index: int

    @property
    def key(self) -> str:
        """Stable id of a frame within its dataset."""
        return f"{self.scan}/{self.index:06d}"


def scan_key(scene: str, scan: str) -> str:
    """A scan's id across the scenes of a dataset (7-Scenes names its scans seq-01, ... in every scene)."""
    return f"{scene}/{scan}"


@dataclass
class Scan:
    name: str
    scene: str
    role: str
    frames: list[Frame]
    conditions: dict[str, Any] = field(default_factory=dict)
    description: str = ""


@dataclass
class Dataset:
    root: Path
    intrinsics: Intrinsics
    scans: list[Scan]
    scene_extent_m: dict[str, float]

    def scan(self, name: str) -> Scan:
        for s in self.scans:
            if s.name == name:
                return s
        raise KeyError(f"no scan {name!r}; scans are {[s.name for s in self.scans]}")

    def by_role(self, role: str, scene: str | None = None) -> list[Scan]:
        return [s for s in self.scans if s.role == role and (scene is None or s.scene == scene)]

    @property
    def scenes(self) -> list[str]:
        return list(dict.fromkeys(s.scene for s in self.scans))


def scene_extent(frames: list[Frame]) -> float:
    """Diagonal of the bounding box of the camera centres (m): the yardstick for relative errors."""
    centres = np.stack([f.pose.t for f in frames])
    return float(np.linalg.norm(centres.max(0) - centres.min(0)))


def read_scan_frames(scan_dir: Path, scan: str, scene: str) -> list[Frame]:
    """``frame-XXXXXX.color.png`` + ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world), in frame order."""
    frames = []
    pose_files = sorted(scan_dir.glob("frame-*.pose.txt"))
    if not pose_files:
        raise DatasetError(f"{scan_dir}: no frame-*.pose.txt files")
    for i, pose_file in enumerate(pose_files):
        stem = pose_file.name[: -len(".pose.txt")]
        image = scan_dir / f"{stem}.color.png"
        try:
            T = np.loadtxt(pose_file)
        except ValueError as e:
            raise DatasetError(f"{pose_file}: not a 4x4 matrix ({e})") from e
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DatasetError(f"{pose_file}: not a finite 4x4 matrix")
        frames.append(Frame(image, Pose.from_cam_to_world(T), scan, scene, i))
    return frames
