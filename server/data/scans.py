"""Reading datasets, and the paper's held-out protocol: one `split` of a dataset, from one seed.

A dataset is a list of **scans** (one trajectory each, with its own conditions) of one or more scenes;
each scan has a **role**: ``train`` (labelled, S) or ``inference`` (revealed later, unlabelled to ConDo).
`load_dataset` reads a directory in the 7-Scenes layout; a ``condo.json`` beside it (written by
``condo synth``) adds intrinsics, scan roles and conditions, and several scenes. Cambridge Landmarks, COLMAP
models and 4Seasons recordings are detected and read by `server.data.loaders`. The types are in
`server.data.types` (re-exported here).
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.data.types import (  # noqa: F401  (re-exported: the types of a dataset)
    ROLES,
    Dataset,
    DatasetError,
    Frame,
    Intrinsics,
    Scan,
    read_scan_frames,
    scan_key,
    scene_extent,
)

CHUNK = 16  # the paper holds out contiguous 16-frame trajectory chunks
HELDOUT_FRACTION = 1 / 8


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


def _partition(frames: list[Frame], mask: np.ndarray) -> tuple[list[Frame], list[Frame]]:
    """(frames where mask is False, frames where it is True), each in order."""
    return ([f for f, m in zip(frames, mask, strict=True) if not m],
            [f for f, m in zip(frames, mask, strict=True) if m])


@dataclass(frozen=True)
class Split:
    """Which frames each stage may see, from one seed (`split`). Every list is in scan and frame order.

    Of each scan 1/8 is held out (16-frame chunks; evaluation only, never the teacher's map, S, Δ or a
    label); of what is left of each scan, the same chunk rule carves a validation set (early stopping, the
    publish gate, never trained on).
    """

    seed: int
    train: list[Frame]                # S: the training scans' learnable frames, validation chunks removed
    validation: list[Frame]           # the training scans' validation chunks
    heldout: list[Frame]              # the training scans' held-out chunks
    revealed: list[Frame]             # the inference scans' learnable frames (what clients upload)
    revealed_validation: list[Frame]  # their validation chunks (a Re-train from scratch on S ∪ Δ stops on these)
    inference_heldout: list[Frame]    # the inference scans' held-out chunks

    @property
    def learnable(self) -> list[Frame]:
        """S and the validation set: every training-scan frame that is not held out (the teacher's map)."""
        frames = self.train + self.validation
        scans = {name: i for i, name in enumerate(dict.fromkeys(f.scan for f in frames))}
        return sorted(frames, key=lambda f: (scans[f.scan], f.index))

    def heldout_of(self, scan: str) -> list[Frame]:
        return [f for f in self.heldout + self.inference_heldout if f.scan == scan]

    def revealed_of(self, scan: str) -> list[Frame]:
        return [f for f in self.revealed if f.scan == scan]


def split(dataset: Dataset, scene: str | list[str] | None = None, seed: int = 0) -> Split:
    """The one split of a dataset's scans (of one scene, several, or all when None) for a seed.

    Seeded by (seed, scan name), so every component that trains, labels or evaluates picks the same
    frames; the seed is recorded in every checkpoint manifest (``split_seed``) and on the scene row.
    """
    scenes = None if scene is None else ([scene] if isinstance(scene, str) else list(scene))
    parts: dict[str, list[Frame]] = {k: [] for k in ("train", "validation", "heldout", "revealed",
                                                      "revealed_validation", "inference_heldout")}
    for scan in dataset.scans:
        if scenes is not None and scan.scene not in scenes:
            continue
        learn, held = _partition(scan.frames, heldout_mask(len(scan.frames), scan.name, seed))
        fit, val = _partition(learn, heldout_mask(len(learn), scan.name, seed, salt="validation"))
        if scan.role == "train":
            parts["train"] += fit
            parts["validation"] += val
            parts["heldout"] += held
        else:
            parts["revealed"] += learn
            parts["revealed_validation"] += val
            parts["inference_heldout"] += held
    return Split(seed=seed, **parts)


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
