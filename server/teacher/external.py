"""Pose files written by other systems, for the ``external`` teacher.

* TUM (``timestamp tx ty tz qx qy qz qw``, camera-to-world, ``#`` comments): looked up by the image file's
  stem read as a timestamp (TUM RGB-D names images by their timestamp), nearest within a tolerance.
* Cambridge Landmarks (3 header lines, then ``seqN/frameXXXXX.png X Y Z W P Q R``: centre + world-to-camera
  wxyz): looked up by image name, matched as a path suffix. Absurd translations (one GreatCourt line holds
  ~3e9) are skipped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from shared.geometry import Pose

logger = logging.getLogger(__name__)

MAX_ABS_TRANSLATION_M = 1e5


class PoseFileError(ValueError):
    """A pose file that is neither TUM nor Cambridge, or holds a malformed line."""


@dataclass
class PoseTable:
    by_name: dict[str, list[tuple[tuple[str, ...], Pose]]] = field(default_factory=dict)
    timestamps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    timed_poses: list[Pose] = field(default_factory=list)

    def __len__(self) -> int:
        return sum(len(v) for v in self.by_name.values()) + len(self.timed_poses)

    def lookup(self, image_path: str | Path, max_time_difference_s: float = 0.02) -> Pose | None:
        parts = PurePosixPath(str(image_path).replace("\\", "/")).parts
        for name_parts, pose in self.by_name.get(parts[-1] if parts else "", []):
            if parts[-len(name_parts):] == name_parts:
                return pose
        if len(self.timestamps):
            try:
                stamp = float(PurePosixPath(parts[-1]).stem)
            except (ValueError, IndexError):
                return None
            i = int(np.argmin(np.abs(self.timestamps - stamp)))
            if abs(self.timestamps[i] - stamp) <= max_time_difference_s:
                return self.timed_poses[i]
        return None


def _floats(tokens: list[str], where: str) -> np.ndarray:
    try:
        values = np.array([float(t) for t in tokens])
    except ValueError as e:
        raise PoseFileError(f"{where}: expected numbers ({e})") from e
    if not np.all(np.isfinite(values)):
        raise PoseFileError(f"{where}: non-finite value")
    return values


def _is_number(token: str) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


def detect_format(lines: list[str]) -> str:
    for line in lines:
        tokens = line.split()
        if not tokens or line.lstrip().startswith("#"):
            continue
        if len(tokens) == 8 and all(_is_number(t) for t in tokens):
            return "tum"
        if len(tokens) == 8 and all(_is_number(t) for t in tokens[1:]):
            return "cambridge"
    raise PoseFileError("neither TUM (timestamp tx ty tz qx qy qz qw) nor Cambridge (name X Y Z W P Q R)")


def parse_tum(lines: list[str], source: str = "<tum>") -> PoseTable:
    stamps, poses = [], []
    for n, line in enumerate(lines, 1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        if len(tokens) != 8:
            raise PoseFileError(f"{source}:{n}: TUM lines have 8 values, this one has {len(tokens)}")
        v = _floats(tokens, f"{source}:{n}")
        if np.linalg.norm(v[4:8]) < 1e-9:
            raise PoseFileError(f"{source}:{n}: zero quaternion")
        stamps.append(v[0])
        poses.append(Pose.from_tum(v[1:4], v[4:8]))
    return PoseTable(timestamps=np.array(stamps), timed_poses=poses)


def parse_cambridge(lines: list[str], source: str = "<cambridge>") -> PoseTable:
    table = PoseTable()
    skipped = 0
    for n, line in enumerate(lines, 1):
        tokens = line.split()
        # Header lines (3 in the dataset's files) are any line that is not "name + 7 numbers".
        if len(tokens) != 8 or not all(_is_number(t) for t in tokens[1:]):
            if n > 3 and tokens:
                raise PoseFileError(f"{source}:{n}: expected 'name X Y Z W P Q R'")
            continue
        v = _floats(tokens[1:], f"{source}:{n}")
        if np.any(np.abs(v[:3]) > MAX_ABS_TRANSLATION_M) or np.linalg.norm(v[3:]) < 1e-9:
            skipped += 1
            continue
        parts = PurePosixPath(tokens[0].replace("\\", "/")).parts
        table.by_name.setdefault(parts[-1], []).append((parts, Pose.from_cambridge(v[:3], v[3:])))
    if skipped:
        logger.warning("%s: skipped %d lines with absurd poses", source, skipped)
    return table


def read_pose_file(path: Path, fmt: str = "auto") -> PoseTable:
    path = Path(path)
    if not path.is_file():
        raise PoseFileError(f"{path}: no such pose file")
    lines = path.read_text().splitlines()
    fmt = detect_format(lines) if fmt == "auto" else fmt
    if fmt == "tum":
        return parse_tum(lines, str(path))
    if fmt == "cambridge":
        return parse_cambridge(lines, str(path))
    raise PoseFileError(f"unknown pose file format {fmt!r}; use tum, cambridge or auto")
