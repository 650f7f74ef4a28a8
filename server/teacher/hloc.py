"""The hloc pipeline: one query against a scene map by retrieval, 2D-3D matching, PnP, then the label gate.

Pipeline: RootSIFT on the query (resized to the map's resolution at most) -> VLAD top-k -> match against
each candidate's triangulated keypoints, re-rank by match count, keep the best few -> 2D-3D
correspondences -> ``pycolmap.estimate_and_refine_absolute_pose`` (LO-RANSAC, threshold scaled to the image
size, seeded) -> [a map with a second map (`xfeat+sift`): the pose re-estimated from that map's features,
matched near the first pose's projections, `server.teacher.refine`] -> `server.teacher.label_quality.judge`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import pycolmap

from server.data.scans import Intrinsics
from shared.geometry import Pose

from . import features, label_quality, matching, refine, retrieval
from .mapping import QUERY_FEATURES
from .scenemap import SceneMap

default_conf = {
    "retrieval_top_k": 5,        # VLAD candidates matched with local features (10: same results, +20 ms)
    "num_covisible": 3,          # candidates kept after re-ranking by match count
    "min_candidate_matches": 8,  # a candidate with fewer matches adds nothing but outliers
    "ransac_max_px": 3.0,        # PnP inlier threshold, px per 320 px of image width
    "resize_max": None,          # working size (longest side); None: the map images' longest side
    "seed": 0,
    "features": {},              # overrides of the query's feature conf: the map's features conf, then its
                                 # "query_features" (default QUERY_FEATURES), then these
    "matching": {},              # overrides of the map's matching conf
    "gate": label_quality.default_conf,  # the label gate's thresholds
    "refine": refine.default_conf,  # guided re-estimation from the map's second map, where it has one
}


@dataclass
class Localization:
    """The pose (None unless the gate accepted it), the rejection reason, and what was found."""

    pose: Pose | None
    reason: str | None
    evidence: label_quality.Evidence
    covariance: np.ndarray | None = None
    candidates: list[int] = field(default_factory=list)  # map image indices, re-ranked, best first
    timings_ms: dict = field(default_factory=dict)


def merge_conf(conf: dict | None) -> dict:
    conf = conf or {}
    return {**default_conf, **conf, "gate": {**label_quality.default_conf, **conf.get("gate", {})},
            "features": dict(conf.get("features", {})),
            "refine": {**refine.default_conf, **conf.get("refine", {})}}


def working_image(image: np.ndarray, intrinsics: Intrinsics, resize_max: int) -> tuple[np.ndarray, Intrinsics]:
    """The image at most `resize_max` on its longest side, and intrinsics that match its pixels.

    Intrinsics given for another resolution than the image's are first scaled to the image."""
    h, w = image.shape[:2]
    if (intrinsics.width, intrinsics.height) != (w, h):
        intrinsics = intrinsics.scaled(w, h)
    scale = resize_max / max(w, h)
    if scale < 1.0:
        nw, nh = round(w * scale), round(h * scale)
        image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        intrinsics = intrinsics.scaled(nw, nh)
    return image, intrinsics


def retrieve_and_match(scene_map: SceneMap, query: features.Features, conf: dict,
                       timings: dict) -> tuple[list[int], list[int], np.ndarray]:
    """VLAD top-k, local matches per candidate; returns (all ranked candidates, their match counts,
    2D-3D pairs [m, 2] of (query keypoint, 3D point id) from the best few, deduplicated)."""
    t0 = time.perf_counter()
    global_desc = retrieval.vlad(query.descriptors, scene_map.codebook)
    idx, _ = retrieval.top_k(global_desc, scene_map.global_descriptors, conf["retrieval_top_k"])
    timings["retrieval"] = 1e3 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    match_conf = {**matching.default_conf, **scene_map.conf.get("matching", {}), **conf["matching"]}
    per_candidate = []
    for i in idx:
        rows = scene_map.image_rows(int(i))
        m = matching.match(query.descriptors, scene_map.descriptors[rows].astype(np.float32), match_conf)
        per_candidate.append((int(i), np.stack([m[:, 0], scene_map.point_ids[rows][m[:, 1]]], axis=1)))
    # Re-rank by match count (stable: ties keep the VLAD order).
    per_candidate.sort(key=lambda c: -len(c[1]))
    ranked = [i for i, _ in per_candidate]
    counts = [len(m) for _, m in per_candidate]
    kept = [m for _, m in per_candidate[: conf["num_covisible"]] if len(m) >= conf["min_candidate_matches"]]
    pairs = np.unique(np.concatenate(kept), axis=0) if kept else np.zeros((0, 2), np.int64)
    timings["matching"] = 1e3 * (time.perf_counter() - t0)
    return ranked, counts, pairs, kept


def _pnp(keypoints: np.ndarray, points3d: np.ndarray, camera, conf: dict, px: float, covariance: bool):
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = float(conf["ransac_max_px"] * px)
    estimation.ransac.random_seed = int(conf["seed"])
    return pycolmap.estimate_and_refine_absolute_pose(keypoints, points3d, camera,
                                                      estimation_options=estimation, return_covariance=covariance)


def candidate_spread(scene_map: SceneMap, query: features.Features, kept: list[np.ndarray], camera, conf: dict,
                     px: float, centre: np.ndarray) -> float | None:
    """Largest distance (m) between the pose and the poses PnP finds from each kept candidate's matches alone:
    independent views of one place agree; a pose held up by one wrong candidate does not."""
    poses = candidate_first_passes(scene_map, query, kept, camera, conf, px)
    distances = [float(np.linalg.norm(Pose.from_colmap(p).t - centre)) for p in poses]
    return max(distances) if distances else None


def candidate_first_passes(scene_map: SceneMap, query: features.Features, kept: list[np.ndarray], camera,
                           conf: dict, px: float, count: int | None = None) -> list:
    """PnP poses (cam_from_world) from the matches of each kept candidate alone (the first ``count`` found;
    None: all), skipping candidates with fewer than ``min_candidate_matches``."""
    poses = []
    for m in kept:
        if count is not None and len(poses) == count:
            break
        if len(m) < conf["min_candidate_matches"]:
            continue
        r = _pnp(query.keypoints[m[:, 0]], scene_map.points3d[m[:, 1]], camera, conf, px, False)
        if r is not None:
            poses.append(r["cam_from_world"])
    return poses


def _fill(evidence: label_quality.Evidence, result: dict, keypoints: np.ndarray, points3d: np.ndarray,
          query_ids: np.ndarray, intrinsics: Intrinsics, px: float):
    """Evidence of a PnP result over correspondences (keypoints [m, 2], points3d [m, 3], the query keypoint of
    each); returns (cam_from_world, covariance or None)."""
    mask = np.asarray(result["inlier_mask"], bool)
    # A query keypoint matched to two 3D points (two tracks of one physical point) counts once.
    evidence.pnp_success = True
    evidence.num_inliers = int(len(np.unique(query_ids[mask])))
    evidence.inlier_ratio = evidence.num_inliers / max(1, len(np.unique(query_ids)))
    cam_from_world = result["cam_from_world"]
    covariance = np.asarray(result["covariance"]) if result.get("covariance") is not None else None
    evidence.position_std_m = label_quality.position_std(covariance, cam_from_world.rotation.matrix())
    evidence.reprojection_px = label_quality.reprojection_spread(keypoints[mask], points3d[mask],
                                                                 cam_from_world.matrix(), intrinsics.K()) / px
    return cam_from_world, covariance


def _guided_passes(second: SceneMap, query: features.Features, names: list[str], cam_from_world, camera,
                   intrinsics: Intrinsics, px: float, conf: dict):
    """The refinement's passes of guided matching, each from the pose so far; a pass with fewer than
    ``min_inliers`` distinct inliers ends them. Returns (cam_from_world, covariance, inliers of the last pass
    that reached ``min_inliers``; None when none did: the pose and covariance are then the ones given)."""
    rconf = conf["refine"]
    radii = rconf["radius_px"] if isinstance(rconf["radius_px"], list | tuple) else [rconf["radius_px"]]
    covariance, found = None, None
    for radius in radii:
        m = refine.guided_matches(second, query, names, cam_from_world.matrix(), intrinsics.K(), radius, rconf)
        result = _pnp(m.keypoints, m.points3d, camera, conf, px, True) if len(m.keypoints) >= 4 else None
        if result is None:
            break
        inliers = len(np.unique(m.query_ids[np.asarray(result["inlier_mask"], bool)]))
        if inliers < rconf["min_inliers"]:
            break
        found, cam_from_world = int(inliers), result["cam_from_world"]
        covariance = np.asarray(result["covariance"]) if result.get("covariance") is not None else None
    return cam_from_world, covariance, found


def _refine(scene_map: SceneMap, image: np.ndarray, ranked: list[int], cam_from_world, covariance, camera,
            intrinsics: Intrinsics, px: float, conf: dict, evidence: label_quality.Evidence,
            first_passes=()):
    """Guided passes against ``scene_map.refine`` from the first-pass pose (`_guided_passes`); sets
    ``refine_inliers``, ``refine_shift_m`` and ``refine_position_std_m``. ``first_passes``: other first-pass
    poses (one candidate's matches each), refined the same way for ``refine_candidate_spread_m`` (candidate
    H, docs/teacher.md)."""
    rconf, second = conf["refine"], scene_map.refine
    query = refine.query_features(second, image, rconf)
    names = [scene_map.names[i] for i in ranked]
    start = Pose.from_colmap(cam_from_world).t
    refined, refined_covariance, inliers = _guided_passes(second, query, names, cam_from_world, camera, intrinsics,
                                                          px, conf)
    evidence.refine_inliers = inliers or 0
    if inliers is None:
        return cam_from_world, covariance
    centre = Pose.from_colmap(refined).t
    evidence.refine_shift_m = float(np.linalg.norm(centre - start))
    evidence.refine_position_std_m = label_quality.position_std(refined_covariance, refined.rotation.matrix())
    for other in first_passes:
        again, _, found = _guided_passes(second, query, names, other, camera, intrinsics, px, conf)
        if found is not None:
            d = float(np.linalg.norm(Pose.from_colmap(again).t - centre))
            evidence.refine_candidate_spread_m = max(d, evidence.refine_candidate_spread_m or 0.0)
    return refined, refined_covariance


def query(scene_map: SceneMap, image_bgr: np.ndarray, intrinsics: Intrinsics,
             conf: dict | None = None) -> Localization:
    conf = merge_conf(conf)
    timings: dict[str, float] = {}
    evidence = label_quality.Evidence()
    resize_max = conf["resize_max"] or max(scene_map.intrinsics.width, scene_map.intrinsics.height)
    image, intrinsics = working_image(image_bgr, intrinsics, resize_max)

    t0 = time.perf_counter()
    query = features.extract(image, {**scene_map.conf.get("features", {}),
                                     **scene_map.conf.get("query_features", QUERY_FEATURES), **conf["features"]})
    timings["features"] = 1e3 * (time.perf_counter() - t0)
    evidence.num_keypoints = len(query)

    def finish(pose=None, covariance=None, candidates=()):
        reason = label_quality.judge(evidence, conf["gate"])
        return Localization(pose if reason is None else None, reason, evidence,
                            covariance if reason is None else None, list(candidates), timings)

    if len(query) < conf["gate"]["min_keypoints"]:
        return finish()
    ranked, counts, pairs, kept = retrieve_and_match(scene_map, query, conf, timings)
    evidence.best_retrieval_matches = counts[0] if counts else 0
    evidence.num_matches = len(pairs)
    if evidence.best_retrieval_matches < conf["gate"]["min_retrieval_matches"] or len(pairs) < 4:
        return finish(candidates=ranked)

    t0 = time.perf_counter()
    px = max(intrinsics.width, intrinsics.height) / 320.0
    camera = pycolmap.Camera(model="PINHOLE", width=intrinsics.width, height=intrinsics.height,
                             params=[intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy])
    result = _pnp(query.keypoints[pairs[:, 0]], scene_map.points3d[pairs[:, 1]], camera, conf, px, True)
    timings["pnp"] = 1e3 * (time.perf_counter() - t0)
    if result is None:
        return finish(candidates=ranked)
    cam_from_world, covariance = _fill(evidence, result, query.keypoints[pairs[:, 0]],
                                       scene_map.points3d[pairs[:, 1]], pairs[:, 0], intrinsics, px)
    if conf["refine"]["enabled"] and scene_map.refine is not None:
        t0 = time.perf_counter()
        others = (candidate_first_passes(scene_map, query, kept, camera, conf, px, count=2)
                  if conf["gate"]["max_refine_candidate_spread_m"] is not None else [])
        cam_from_world, covariance = _refine(scene_map, image, ranked, cam_from_world, covariance, camera,
                                             intrinsics, px, conf, evidence, others)
        timings["refine"] = 1e3 * (time.perf_counter() - t0)
    pose = Pose.from_colmap(cam_from_world)
    if conf["gate"]["max_candidate_spread_m"] is not None:
        t0 = time.perf_counter()
        evidence.candidate_spread_m = candidate_spread(scene_map, query, kept, camera, conf, px, pose.t)
        timings["agreement"] = 1e3 * (time.perf_counter() - t0)
    return finish(pose, covariance, ranked)
