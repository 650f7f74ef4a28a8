"""Datasets as scans of frames with known poses, and the paper's held-out protocol.

A dataset is a list of **scans** (one trajectory each, with its own conditions) of one or more scenes;
each scan has a **role**: ``train`` (labelled, S) or ``inference`` (revealed later, unlabelled to ConDo).
`load_dataset` reads a directory in the 7-Scenes layout; a ``condo.json`` beside it (written by
``condo synth``) adds intrinsics, scan roles and conditions, and several scenes. Cambridge Landmarks, COLMAP
models and 4Seasons recordings are detected and read by `server.data.loaders`.
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.geometry import Pose

ROLES = ("train", "inference")
CHUNK = 16  # the paper holds out contiguous 16-frame trajectory chunks
HELDOUT_FRACTION = 1 / 8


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


# --- the held-out protocol ---------------------------------------------------------------------------

def _rng(seed: int, *names: str) -> np.random.Generator:
    return np.random.default_rng([seed, *(zlib.crc32(n.encode()) for n in names)])


def heldout_mask(num_frames: int, scan_name: str, seed: int = 0, salt: str = "heldout") -> np.ndarray:
    """True for frames held out: 1/8 of the scan as contiguous chunks of 16 frames (shorter scans: n/8).

    Seeded by (seed, scan name, salt), so every component that evaluates picks the same frames.
    """
    if num_frames == 0:
        return np.zeros(0, dtype=bool)
    chunk = max(1, min(CHUNK, num_frames // 8))
    num_chunks = math.ceil(num_frames / chunk)
    held = max(1, round(num_chunks * HELDOUT_FRACTION))
    chosen = _rng(seed, scan_name, salt).choice(num_chunks, size=held, replace=False)
    mask = np.zeros(num_frames, dtype=bool)
    for c in chosen:
        mask[c * chunk: (c + 1) * chunk] = True
    return mask


def split_scan(scan: Scan, seed: int = 0) -> tuple[list[Frame], list[Frame]]:
    """(frames to learn from, held-out frames to evaluate on)."""
    mask = heldout_mask(len(scan.frames), scan.name, seed)
    return ([f for f, m in zip(scan.frames, mask, strict=True) if not m],
            [f for f, m in zip(scan.frames, mask, strict=True) if m])


def split_validation(frames: list[Frame], seed: int = 0) -> tuple[list[Frame], list[Frame]]:
    """Carve a validation set (same chunk rule) out of each scan's learnable frames, for early stopping
    and the server's publish gate."""
    by_scan: dict[str, list[Frame]] = {}
    for f in frames:
        by_scan.setdefault(f.scan, []).append(f)
    train, val = [], []
    for name, fs in by_scan.items():
        mask = heldout_mask(len(fs), name, seed, salt="validation")
        train += [f for f, m in zip(fs, mask, strict=True) if not m]
        val += [f for f, m in zip(fs, mask, strict=True) if m]
    return train, val


# --- reading ---------------------------------------------------------------------------------------

def detect_format(root: Path) -> str:
    """Which reader a directory needs: condo, 7scenes, cambridge, colmap or 4seasons."""
    root = Path(root)
    if (root / "condo.json").is_file():
        return "condo"
    if (root / "TrainSplit.txt").is_file():
        return "7scenes"
    if (root / "dataset_train.txt").is_file():
        return "cambridge"
    from server.data.loaders.colmap import find_model_dir
    from server.data.loaders.fourseasons import find_recordings

    if find_model_dir(root) is not None:
        return "colmap"
    if find_recordings(root):
        return "4seasons"
    raise DatasetError(f"{root}: not a known dataset: no condo.json, TrainSplit.txt (7-Scenes), "
                       "dataset_train.txt (Cambridge), COLMAP cameras.*+images.* (also under sparse/0) "
                       "or GNSSPoses.txt (4Seasons)")


def load_dataset(root: Path, sevenscenes_focal: float = 525.0, conf: dict[str, Any] | None = None) -> Dataset:
    """A dataset directory in any format `detect_format` knows; conf goes to that format's loader."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root} is not a directory")
    fmt = detect_format(root)
    if fmt == "condo":
        return _load_condo(root, json.loads((root / "condo.json").read_text()))
    if fmt == "7scenes":
        from server.data.loaders.sevenscenes import load_sevenscenes

        return load_sevenscenes(root, focal=sevenscenes_focal)
    if fmt == "cambridge":
        from server.data.loaders.cambridge import load_cambridge

        return load_cambridge(root, conf)
    if fmt == "colmap":
        from server.data.loaders.colmap import load_colmap

        return load_colmap(root, conf)
    from server.data.loaders.fourseasons import load_fourseasons

    return load_fourseasons(root, conf)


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


def _load_condo(root: Path, meta: dict[str, Any]) -> Dataset:
    if meta.get("format") != "condo/1":
        raise DatasetError(f"{root}/condo.json: unknown format {meta.get('format')!r}")
    intrinsics = Intrinsics(**{k: meta["intrinsics"][k] for k in ("width", "height", "fx", "fy", "cx", "cy")})
    scans = []
    for s in meta["scans"]:
        if s["role"] not in ROLES:
            raise DatasetError(f"scan {s['name']}: role {s['role']!r} is not one of {ROLES}")
        frames = read_scan_frames(root / s["path"], s["name"], s["scene"])
        scans.append(Scan(s["name"], s["scene"], s["role"], frames, s.get("conditions", {}),
                          s.get("description", "")))
    extents = {}
    for scene in dict.fromkeys(s.scene for s in scans):
        given = meta.get("scenes", {}).get(scene, {}).get("extent_m")
        extents[scene] = float(given) if given else scene_extent([f for s in scans if s.scene == scene
                                                                   for f in s.frames])
    return Dataset(root, intrinsics, scans, extents)
