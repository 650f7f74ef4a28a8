"""Map building from images with known poses: features, pairs, epipolar-filtered matches, tracks,
triangulation (``pycolmap.estimate_triangulation``), and the retrieval index.

No structure-from-motion and no rendered depth: the training scans' poses are trusted (they are the labels
ConDo starts from), so every 3D point comes from triangulating matches between posed images. The map is
one versioned ``.npz`` file (see `server.teacher.scenemap`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from server.data.scans import Frame, Intrinsics
from shared.geometry import Pose

from . import features, matching, pairs, retrieval
from .scenemap import SceneMap

logger = logging.getLogger(__name__)

# How queries of a map are described (over its "features"), recorded in the map; also the rule for maps from
# before "query_features". SIFT: the 512 strongest keypoints halve matching time, same accuracy on office-loop.
QUERY_FEATURES = {"max_keypoints": 512}

default_conf = {
    "features": features.default_conf,
    "query_features": QUERY_FEATURES,
    "pairs": pairs.default_conf,
    "matching": matching.default_conf,
    "retrieval": retrieval.default_conf,
    "epipolar_max_px": 1.5,      # symmetric point-to-epipolar-line distance, px per 320 px of image width
    "triangulation_max_px": 1.5,  # RANSAC reprojection threshold (converted to an angle), px per 320 px
    "min_tri_angle_deg": 1.5,    # below this a point's depth is too uncertain to be useful
    "min_track_length": 2,
    "seed": 0,
    "num_threads": 1,            # OpenCV threads; 1 was 1.5x faster in wall time on the shared 2-core box
}

Progress = Callable[[int, int, dict], None]

# ``conf["features"] = NAME`` picks one of these: the map records the expanded conf, queries follow it.
FEATURES = {
    "sift": {"features": {"extractor": "sift"}},  # explicit: a conf naming no features gets DEFAULT_FEATURES
    # XFeat descriptors are not SIFT's: no ratio test (a learned descriptor's second neighbour says little);
    # mutual NN with upstream's cosine floor 0.82 instead (its `match(min_cossim=0.82)`)
    "xfeat": {"features": {"extractor": "xfeat"}, "matching": {"ratio": None, "min_similarity": 0.82}},
    # XFeat finds the pose (robust at night), a SIFT map of the same frames, stored in the same file, refines
    # it (sub-pixel keypoints matched near the XFeat pose's projections; `server.teacher.refine`)
    # and 1024 XFeat query keypoints: a closer first pose (office-loop night accepted 72 -> 92 %, docs/teacher.md)
    "xfeat+sift": {"features": {"extractor": "xfeat"}, "matching": {"ratio": None, "min_similarity": 0.82},
                   "query_features": {"max_keypoints": 1024}, "refine_features": "sift"},
}

# The features of a map whose build conf names none (`condo scene init`, `condo teacher build-map`, the bench).
# xfeat+sift is the one that labels night and heavy snow within the gate (office-loop: night 92 %, heavy snow
# 93 % accepted, <= 1 % wrong; SIFT: night 36 %), at twice SIFT's CPU per label (docs/teacher.md, "Default").
DEFAULT_FEATURES = "xfeat+sift"


def feature_conf(name: str) -> dict:
    if name not in FEATURES:
        raise ValueError(f"unknown features {name!r}; choose from {sorted(FEATURES)}")
    return FEATURES[name]


def features_name(name: str | None) -> str:
    """``name``, or `DEFAULT_FEATURES` when None; ValueError if no preset has that name."""
    name = name or DEFAULT_FEATURES
    feature_conf(name)
    return name


def preset_conf(name: str, overrides: dict | None = None) -> dict:
    """The build conf of features preset ``name`` with ``overrides`` merged per section, e.g.
    ``preset_conf("xfeat", {"features": {"max_keypoints": 2048}})``."""
    conf = {k: dict(v) if isinstance(v, dict) else v for k, v in feature_conf(name).items()}
    for key, value in (overrides or {}).items():
        conf[key] = {**conf.get(key, {}), **value} if isinstance(value, dict) else value
    return conf


def _merge(conf: dict | None) -> dict:
    conf = dict(conf or {})
    conf.setdefault("features", DEFAULT_FEATURES)  # a features dict alone overrides SIFT's settings
    if isinstance(conf.get("features"), str):
        conf = preset_conf(conf["features"], {k: v for k, v in conf.items() if k != "features"})
    merged = {**default_conf, **conf}
    for key in ("features", "query_features", "pairs", "matching", "retrieval"):
        merged[key] = {**default_conf[key], **conf.get(key, {})}
    return merged


def read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return image


def fundamental_matrix(pose0: Pose, pose1: Pose, K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """F with x1^T F x0 = 0 for pixels x0 in image 0 and x1 in image 1 (COLMAP pixel convention)."""
    P0, P1 = pose0.world_to_cam_matrix(), pose1.world_to_cam_matrix()
    R = P1[:, :3] @ P0[:, :3].T
    t = P1[:, 3] - R @ P0[:, 3]
    t_cross = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(K1).T @ t_cross @ R @ np.linalg.inv(K0)


def epipolar_distances(F: np.ndarray, xy0: np.ndarray, xy1: np.ndarray) -> np.ndarray:
    """Larger of the two point-to-epipolar-line distances (px) for each correspondence."""
    h0 = np.hstack([xy0, np.ones((len(xy0), 1))])
    h1 = np.hstack([xy1, np.ones((len(xy1), 1))])
    l1 = h0 @ F.T  # lines in image 1
    l0 = h1 @ F    # lines in image 0
    algebraic = np.abs(np.sum(h1 * l1, axis=1))
    d1 = algebraic / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    d0 = algebraic / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return np.maximum(d0, d1)


def _tracks(offsets: np.ndarray, edges: np.ndarray) -> list[np.ndarray]:
    """Connected components of the match graph over all keypoints, one keypoint per image at most."""
    n = int(offsets[-1])
    if len(edges) == 0:
        return []
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    image_of = np.searchsorted(offsets, np.arange(n), side="right") - 1
    degree = np.bincount(edges.ravel(), minlength=n)
    used = degree > 0
    order = np.lexsort((np.arange(n)[used], labels[used]))
    nodes = np.arange(n)[used][order]
    splits = np.flatnonzero(np.diff(labels[nodes])) + 1
    tracks = []
    for track in np.split(nodes, splits):
        # A track that visits an image twice holds a wrong match: keep the first keypoint per image and
        # let triangulation RANSAC sort out the rest.
        _, first = np.unique(image_of[track], return_index=True)
        if len(first) >= 2:
            tracks.append(track[np.sort(first)])
    return tracks


def build_scene_map(frames: list[Frame], intrinsics: Intrinsics, scene: str, conf: dict | None = None,
                    progress: Progress | None = None) -> SceneMap:
    """Triangulate a sparse map of `frames` (ground-truth poses) and index it for retrieval."""
    conf = _merge(conf)
    cv2.setRNGSeed(int(conf["seed"]))
    cv2.setNumThreads(int(conf["num_threads"]))
    if len(frames) < 2:
        raise ValueError(f"scene {scene!r}: a map needs at least 2 posed images, got {len(frames)}")

    feats: list[features.Features] = []
    cameras_K = []
    for i, frame in enumerate(frames):
        image = read_image(frame.image_path)
        feats.append(features.extract(image, conf["features"]))
        h, w = image.shape[:2]
        cameras_K.append(intrinsics if (intrinsics.width, intrinsics.height) == (w, h)
                          else intrinsics.scaled(w, h))
        if progress:
            progress(i + 1, len(frames), {"stage": "features"})
    width, height = feats[0].width, feats[0].height
    if any((f.width, f.height) != (width, height) for f in feats):
        raise ValueError(f"scene {scene!r}: map images must share one size")
    K = cameras_K[0].K()
    px = max(width, height) / 320.0

    poses = [f.pose for f in frames]
    image_pairs = pairs.pairs_from_poses(poses, conf["pairs"])
    offsets = np.concatenate([[0], np.cumsum([len(f) for f in feats])])
    edges = []
    for n, (i, j) in enumerate(image_pairs):
        m = matching.match(feats[i].descriptors, feats[j].descriptors, conf["matching"])
        if len(m):
            F = fundamental_matrix(poses[i], poses[j], K, K)
            d = epipolar_distances(F, feats[i].keypoints[m[:, 0]], feats[j].keypoints[m[:, 1]])
            m = m[d <= conf["epipolar_max_px"] * px]
            edges.append(np.stack([m[:, 0] + offsets[i], m[:, 1] + offsets[j]], axis=1))
        if progress and (n % 50 == 0 or n + 1 == len(image_pairs)):
            progress(n + 1, len(image_pairs), {"stage": "matching"})
    edges = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)

    tracks = _tracks(offsets, edges)
    camera = pycolmap.Camera(model="PINHOLE", width=width, height=height,
                             params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    cams_from_world = [p.to_colmap() for p in poses]
    options = pycolmap.EstimateTriangulationOptions()
    options.min_tri_angle = float(np.radians(conf["min_tri_angle_deg"]))
    options.ransac.max_error = float(conf["triangulation_max_px"] * px / K[0, 0])  # angular, radians
    options.ransac.random_seed = int(conf["seed"])
    image_of = np.searchsorted(offsets, np.arange(offsets[-1]), side="right") - 1
    point_of = np.full(int(offsets[-1]), -1, dtype=np.int64)
    points = []
    for n, track in enumerate(tracks):
        images = image_of[track]
        xy = np.stack([feats[im].keypoints[k - offsets[im]] for im, k in zip(images, track, strict=True)])
        result = pycolmap.estimate_triangulation(xy, [cams_from_world[im] for im in images],
                                                 [camera] * len(track), options)
        if result is not None and int(np.sum(result["inliers"])) >= conf["min_track_length"]:
            point_of[track[np.asarray(result["inliers"], bool)]] = len(points)
            points.append(result["xyz"])
        if progress and (n % 2000 == 0 or n + 1 == len(tracks)):
            progress(n + 1, len(tracks), {"stage": "triangulation"})
    points3d = np.array(points, dtype=np.float64).reshape(-1, 3)
    logger.info("scene %s: %d images, %d pairs, %d tracks, %d points (%.0f%% of keypoints)", scene,
                len(frames), len(image_pairs), len(tracks), len(points3d),
                100 * np.mean(point_of >= 0) if len(point_of) else 0)

    codebook = retrieval.learn_codebook([f.descriptors for f in feats], conf["retrieval"])
    global_descriptors = np.stack([retrieval.vlad(f.descriptors, codebook) for f in feats])

    keep = point_of >= 0
    kept_counts = [int(keep[offsets[i]: offsets[i + 1]].sum()) for i in range(len(frames))]
    refine = None
    if conf.get("refine_features"):
        def second(done, total, info):
            progress(done, total, {**info, "stage": f"refine map: {info.get('stage', '')}"})

        refine = build_scene_map(frames, intrinsics, scene, {"features": conf["refine_features"],
                                                             "seed": conf["seed"]}, second if progress else None)
    return SceneMap(
        scene=scene,
        intrinsics=Intrinsics(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
        names=[f.key for f in frames],
        poses=poses,
        keypoints=np.concatenate([f.keypoints for f in feats])[keep].astype(np.float32),
        descriptors=np.concatenate([f.descriptors for f in feats])[keep].astype(np.float16),
        point_ids=point_of[keep].astype(np.int32),
        image_offsets=np.concatenate([[0], np.cumsum(kept_counts)]).astype(np.int64),
        points3d=points3d,
        codebook=codebook,
        global_descriptors=global_descriptors,
        conf=conf,
        refine=refine,
    )
