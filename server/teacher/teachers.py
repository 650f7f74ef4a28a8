"""Teachers: whatever turns an unlabelled image into a pose label (or a reasoned refusal).

One interface for the paper's teacher study: ``hloc`` (map + retrieval + PnP, the default), ``retrieval``
(the top retrieved map image's pose: the NetVLAD row), ``gt`` (ground truth, benchmarks only, refused unless
``allow_ground_truth``), ``noisy-gt`` (ground truth plus seeded noise) and ``external`` (poses computed
elsewhere, e.g. by SLAM, read from a TUM or Cambridge file). Every teacher is deterministic for a seed.
"""

from __future__ import annotations

import logging
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from server.data.scans import Dataset, Frame, Intrinsics
from shared.geometry import Pose

from . import external as external_poses
from . import features, hloc, retrieval
from .scenemap import SceneMap, load_map, save_map

logger = logging.getLogger(__name__)


class TeacherError(ValueError):
    """A teacher that cannot be built as asked (unknown kind, missing map, ground truth not allowed)."""


@dataclass
class TeacherResult:
    accepted: bool
    pose: Pose | None          # None when rejected, ALWAYS
    reason: str | None         # rejection reason code, e.g. "too_few_inliers", "no_retrieval_match"
    inliers: int = 0
    inlier_ratio: float = 0.0
    ms: float = 0.0
    covariance: list | None = None  # 6x6 of cam_from_world, tangent order [rotation (rad), translation (m)]


class Teacher(Protocol):
    name: str

    def label(self, image_bgr: np.ndarray, intrinsics: Intrinsics,
                 frame: Frame | None = None) -> TeacherResult: ...


def rejected(reason: str, ms: float = 0.0, inliers: int = 0, inlier_ratio: float = 0.0) -> TeacherResult:
    return TeacherResult(False, None, reason, inliers, inlier_ratio, ms)


def _single_thread(seed: int) -> None:
    """Fixed seed and one OpenCV thread: a teacher's label must not depend on the machine's load."""
    cv2.setRNGSeed(int(seed))
    cv2.setNumThreads(1)


# --- hloc ------------------------------------------------------------------------------------------

class HlocTeacher:
    """Scene-independent structure-based localization: the paper's default teacher."""

    name = "hloc"

    def __init__(self, scene_map: SceneMap, conf: dict | None = None):
        self.map = scene_map
        self.conf = effective_conf(self.name, conf)
        _single_thread(self.conf["seed"])

    def label(self, image_bgr: np.ndarray, intrinsics: Intrinsics, frame: Frame | None = None) -> TeacherResult:
        t0 = time.perf_counter()
        loc = hloc.query(self.map, image_bgr, intrinsics, self.conf)
        ms = 1e3 * (time.perf_counter() - t0)
        ev = loc.evidence
        if loc.pose is None:
            return rejected(loc.reason or "pnp_failed", ms, ev.num_inliers, ev.inlier_ratio)
        cov = loc.covariance.tolist() if loc.covariance is not None else None
        return TeacherResult(True, loc.pose, None, ev.num_inliers, ev.inlier_ratio, ms, cov)


class RetrievalTeacher:
    """The pose of the most similar map image by VLAD (no geometry): a weak baseline teacher."""

    name = "retrieval"
    default_conf = {"min_keypoints": 30, "min_similarity": 0.0, "resize_max": None}

    def __init__(self, scene_map: SceneMap, conf: dict | None = None):
        self.map = scene_map
        self.conf = effective_conf(self.name, conf)

    def label(self, image_bgr: np.ndarray, intrinsics: Intrinsics, frame: Frame | None = None) -> TeacherResult:
        t0 = time.perf_counter()
        resize_max = self.conf["resize_max"] or max(self.map.intrinsics.width, self.map.intrinsics.height)
        image, _ = hloc.working_image(image_bgr, intrinsics, resize_max)
        query = features.extract(image, self.map.conf.get("features"))
        if len(query) < self.conf["min_keypoints"]:
            return rejected("too_few_features", 1e3 * (time.perf_counter() - t0))
        idx, sims = retrieval.top_k(retrieval.vlad(query.descriptors, self.map.codebook),
                                    self.map.global_descriptors, 1)
        ms = 1e3 * (time.perf_counter() - t0)
        if len(idx) == 0 or sims[0] < self.conf["min_similarity"]:
            return rejected("no_retrieval_match", ms)
        return TeacherResult(True, self.map.poses[int(idx[0])], None, 0, float(sims[0]), ms)


# --- ground truth ----------------------------------------------------------------------------------

class GroundTruthTeacher:
    """The frame's ground-truth pose. Only for benchmarks (upper bound of label quality)."""

    name = "gt"

    def label(self, image_bgr: np.ndarray, intrinsics: Intrinsics, frame: Frame | None = None) -> TeacherResult:
        if frame is None or frame.pose is None:
            return rejected("no_ground_truth")
        return TeacherResult(True, frame.pose, None)


def perturb_pose(pose: Pose, rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> Pose:
    """Centre + N(0, sigma_m^2 I3); rotation composed with a rotation vector ~ N(0, sigma_deg^2 I3)."""
    t = pose.t + rng.normal(0.0, sigma_m, 3)
    delta = Rotation.from_rotvec(np.radians(rng.normal(0.0, sigma_deg, 3)))
    R = delta * Rotation.from_matrix(pose.R_wc)
    return Pose(t, R.as_quat()[[3, 0, 1, 2]])


class NoisyGroundTruthTeacher:
    """Ground truth plus seeded Gaussian noise, per axis (sigma_m in metres, sigma_deg as a rotation vector).

    The noise of a frame depends on (seed, frame key) only, so relabelling gives the same label."""

    name = "noisy-gt"
    default_conf = {"sigma_m": 0.1, "sigma_deg": 1.0, "seed": 0}

    def __init__(self, conf: dict | None = None):
        self.conf = effective_conf(self.name, conf)

    def label(self, image_bgr: np.ndarray, intrinsics: Intrinsics, frame: Frame | None = None) -> TeacherResult:
        if frame is None or frame.pose is None:
            return rejected("no_ground_truth")
        key = f"{frame.scene}/{frame.key}"
        rng = np.random.default_rng([int(self.conf["seed"]), zlib.crc32(key.encode())])
        return TeacherResult(True, perturb_pose(frame.pose, rng, self.conf["sigma_m"], self.conf["sigma_deg"]),
                             None)


# --- external --------------------------------------------------------------------------------------

class ExternalTeacher:
    """Poses produced elsewhere (SLAM, another localizer), looked up by image name or timestamp."""

    name = "external"
    default_conf = {"path": None, "format": "auto", "max_time_difference_s": 0.02}

    def __init__(self, conf: dict | None = None):
        self.conf = effective_conf(self.name, conf)
        if not self.conf["path"]:
            raise TeacherError("external teacher needs conf['path'], a TUM or Cambridge pose file")
        self.poses = external_poses.read_pose_file(Path(self.conf["path"]), self.conf["format"])

    def label(self, image_bgr: np.ndarray, intrinsics: Intrinsics, frame: Frame | None = None) -> TeacherResult:
        if frame is None:
            return rejected("no_image_identity")
        pose = self.poses.lookup(frame.image_path, self.conf["max_time_difference_s"])
        if pose is None:
            return rejected("not_in_pose_file")
        return TeacherResult(True, pose, None)


# --- registry --------------------------------------------------------------------------------------

def _need_map(kind: str, map_path: Path | None) -> SceneMap:
    if map_path is None:
        raise TeacherError(f"teacher {kind!r} needs a map file (build one with `condo teacher build-map`)")
    return load_map(map_path)


def _gt(map_path, dataset, conf):
    if not conf.get("allow_ground_truth", False):
        raise TeacherError("the gt teacher reads ground truth and is for benchmarks only; "
                           "set allow_ground_truth to enable it")
    return GroundTruthTeacher()


def _noisy_gt(map_path, dataset, conf):
    if not conf.get("allow_ground_truth", False):
        raise TeacherError("the noisy-gt teacher reads ground truth and is for benchmarks only; "
                           "set allow_ground_truth to enable it")
    return NoisyGroundTruthTeacher({k: v for k, v in conf.items() if k != "allow_ground_truth"})


MAP_TEACHERS = ("hloc", "retrieval")  # the teachers that need a map of the scene (`build_map`)

TEACHERS: dict[str, Callable[[Path | None, Dataset | None, dict], Teacher]] = {
    "hloc": lambda map_path, dataset, conf: HlocTeacher(_need_map("hloc", map_path), conf),
    "retrieval": lambda map_path, dataset, conf: RetrievalTeacher(_need_map("retrieval", map_path), conf),
    "gt": _gt,
    "noisy-gt": _noisy_gt,
    "external": lambda map_path, dataset, conf: ExternalTeacher(conf),
}


def effective_conf(kind: str, conf: dict | None = None) -> dict:
    """The conf a teacher of ``kind`` runs with, its class's defaults under ``conf`` (each class takes its conf
    from here), also without building it (no map is loaded): what a cache of its labels depends on (`condo
    bench condo`)."""
    conf = dict(conf or {})
    if kind == "hloc":
        return hloc.merge_conf(conf)
    defaults = {"retrieval": RetrievalTeacher.default_conf, "noisy-gt": NoisyGroundTruthTeacher.default_conf,
                "external": ExternalTeacher.default_conf}.get(kind, {})
    return {**defaults, **conf}


def load_teacher(kind: str, *, map_path: Path | None = None, dataset: Dataset | None = None,
                 conf: dict | None = None) -> Teacher:
    """Build a teacher by name; `conf` is the teacher's own settings (see each class's default_conf)."""
    if kind not in TEACHERS:
        raise TeacherError(f"unknown teacher {kind!r}; choose from {sorted(TEACHERS)}")
    return TEACHERS[kind](Path(map_path) if map_path is not None else None, dataset, dict(conf or {}))


def build_map(dataset: Dataset, out_path: Path, scene: str | None = None, conf: dict | None = None,
              progress=None, split_seed: int = 0) -> Path:
    """Map of one scene from the learnable frames of its training scans (ground-truth poses; no rendered
    depth). Held-out frames never enter it (`server.data.scans.split` of ``split_seed``): whatever reports
    held-out error must not have seen them, not even through the teacher. ``conf["include_heldout"]``
    maps every frame, for teacher experiments that report no held-out APR error."""
    from server.data.scans import split

    from .mapping import build_scene_map

    conf = dict(conf or {})
    if scene is None:
        if len(dataset.scenes) != 1:
            raise ValueError(f"dataset has scenes {dataset.scenes}: say which one to map")
        scene = dataset.scenes[0]
    scans = dataset.by_role("train", scene)
    if not scans:
        raise ValueError(f"scene {scene!r} has no training scans to build a map from")
    include = conf.pop("include_heldout", False)
    frames = [f for s in scans for f in s.frames] if include else split(dataset, scene, split_seed).learnable
    scene_map = build_scene_map(frames, dataset.intrinsics, scene, conf, progress)
    if len(scene_map.points3d) == 0:
        raise ValueError(f"scene {scene!r}: no 3D point could be triangulated")
    return save_map(scene_map, Path(out_path))
