"""Guided refinement: a pose found with one map (XFeat: robust at night, keypoints ~2 px loose) re-estimated
from a second map of the same scene (SIFT: sub-pixel keypoints), matched only near where the first pose
projects the second map's 3D points.

At night SIFT's descriptors alone retrieve and match poorly (`no_retrieval_match`, `too_few_inliers`), but
around a prior that is centimetres and about a degree off, a query keypoint has only a few map points within
``radius_px`` of it, and the most similar of those is usually the right one. PnP on these matches alone keeps
SIFT's precision; how far the refined pose moved from the prior (``refine_shift_m``) is evidence for the gate.
Guided matches are biased towards the prior (anything near a projection is a candidate), so their inlier count
says little about the place: an image of another street got 51 "inliers" on office-loop. The gate therefore
reads the first pass's evidence (XFeat inliers, ratio, std) and only the shift and the refinement's own inlier
count (``refine_inliers``) from here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import features
from .scenemap import SceneMap

default_conf = {
    "enabled": True,         # refine when the map carries a second map (`build-map --features xfeat+sift`)
    "num_candidates": 5,     # the first pass's best re-ranked map images whose 3D points are projected
    "radius_px": (8.0, 4.0, 2.0),  # search radius around each projection per pass, px per 320 px of image
                             # width; each pass starts from the pose of the one before. Office-loop: 3 passes
                             # and 5 candidates vs 1 pass (8 px), 3 candidates: wrong-accepted day + snow 2 -> 0
    "ratio": 0.9,            # Lowe's ratio between the two most similar distinct 3D points in the radius
    "min_inliers": 12,       # fewer (in a pass): the pose so far stays; none passed: ``refine_shift_m`` None
    "max_keypoints": 1024,   # query keypoints of the second map's extractor
}


@dataclass
class Refined:
    """Correspondences found by guided matching: query keypoints [m, 2] (COLMAP px), their 3D points [m, 3],
    the query keypoint index of each (for counting distinct inliers)."""

    keypoints: np.ndarray
    points3d: np.ndarray
    query_ids: np.ndarray


def query_features(second: SceneMap, image, conf: dict) -> features.Features:
    """The query's features of the second map's extractor."""
    return features.extract(image, {**second.conf.get("features", {}), "max_keypoints": conf["max_keypoints"]})


def guided_matches(second: SceneMap, query: features.Features, candidate_names: list[str],
                   cam_from_world: np.ndarray, K: np.ndarray, radius_px: float, conf: dict) -> Refined:
    """Match ``query`` to the 3D points of the candidates' images in ``second`` that ``cam_from_world`` [3, 4]
    projects within ``radius_px`` (px per 320 px) of them; one match per query keypoint and per 3D point (the most
    similar), kept when it passes the ratio test against the next distinct 3D point in the radius."""
    width, height = query.width, query.height
    px = max(width, height) / 320.0
    empty = Refined(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64))
    index_of = {name: i for i, name in enumerate(second.names)}
    images = [index_of[n] for n in candidate_names[: conf["num_candidates"]] if n in index_of]
    if not images or len(query) == 0:
        return empty
    rows = np.concatenate([np.arange(second.image_offsets[i], second.image_offsets[i + 1]) for i in images])
    point_ids = second.point_ids[rows].astype(np.int64)
    cam = second.points3d[point_ids] @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    front = cam[:, 2] > 1e-3
    uv = cam[:, :2] @ K[:2, :2].T / np.where(front, cam[:, 2], 1.0)[:, None] + K[:2, 2]
    inside = front & (uv[:, 0] > -5) & (uv[:, 0] < width + 5) & (uv[:, 1] > -5) & (uv[:, 1] < height + 5)
    rows, point_ids, uv = rows[inside], point_ids[inside], uv[inside]
    if len(rows) == 0:
        return empty
    near = cKDTree(query.keypoints).sparse_distance_matrix(cKDTree(uv), radius_px * px, output_type="ndarray")
    if len(near) == 0:
        return empty
    qi, oj = near["i"].astype(np.int64), near["j"].astype(np.int64)
    sim = np.einsum("ij,ij->i", query.descriptors[qi], second.descriptors[rows[oj]].astype(np.float32))
    pid = point_ids[oj]
    # best observation per (query keypoint, 3D point), then the best two points per query keypoint
    order = np.lexsort((-sim, pid, qi))
    qi, pid, sim = qi[order], pid[order], sim[order]
    first = np.r_[True, (qi[1:] != qi[:-1]) | (pid[1:] != pid[:-1])]
    qi, pid, sim = qi[first], pid[first], sim[first]
    order = np.lexsort((pid, -sim, qi))
    qi, pid, sim = qi[order], pid[order], sim[order]
    starts = np.flatnonzero(np.r_[True, qi[1:] != qi[:-1]])
    has_second = np.r_[starts[1:], len(qi)] - starts > 1
    s_best = sim[starts]
    s_second = np.where(has_second, sim[np.minimum(starts + 1, len(sim) - 1)], -1.0)
    d_best = np.sqrt(np.maximum(2 - 2 * s_best, 0))
    d_second = np.sqrt(np.maximum(2 - 2 * s_second, 0))
    keep = d_best < conf["ratio"] * d_second
    qi, pid, sim = qi[starts][keep], pid[starts][keep], s_best[keep]
    if len(qi) == 0:
        return empty
    # one query keypoint per 3D point: the most similar (ties: lowest keypoint index)
    order = np.lexsort((qi, -sim, pid))
    qi, pid = qi[order], pid[order]
    unique = np.r_[True, pid[1:] != pid[:-1]]
    qi, pid = qi[unique], pid[unique]
    return Refined(query.keypoints[qi], second.points3d[pid], qi)
