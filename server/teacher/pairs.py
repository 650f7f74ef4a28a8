"""Image pairs for triangulation, chosen from known poses: nearby centres, similar viewing direction.

No retrieval is needed at mapping time: the training scans come with poses, so covisible images are the
ones that stand close together and look the same way.
"""

from __future__ import annotations

import numpy as np

from shared.geometry import Pose

default_conf = {
    "num_pairs": 8,              # partners per image (the nearest that pass the filters below)
    "max_distance_m": None,      # None: 15 % of the spread of the camera centres
    "max_angle_deg": 45.0,       # angle between optical axes
    "min_distance_m": 0.0,       # skip near-duplicates (no baseline, no triangulation angle)
}


def pairs_from_poses(poses: list[Pose], conf: dict | None = None) -> list[tuple[int, int]]:
    """Sorted unique (i, j), i < j, of images that likely see the same points."""
    conf = {**default_conf, **(conf or {})}
    if len(poses) < 2:
        return []
    centres = np.stack([p.t for p in poses])
    axes = np.stack([p.R_wc[:, 2] for p in poses])  # optical axis (camera +z) in world
    max_distance = conf["max_distance_m"]
    if max_distance is None:
        max_distance = 0.15 * float(np.linalg.norm(centres.max(0) - centres.min(0))) or np.inf
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    cos_angle = axes @ axes.T
    ok = (dist <= max_distance) & (dist >= conf["min_distance_m"])
    ok &= cos_angle >= np.cos(np.radians(conf["max_angle_deg"]))
    np.fill_diagonal(ok, False)
    # Rank partners by distance and turn, each relative to its limit: prefer close and similar views.
    angle = np.arccos(np.clip(cos_angle, -1, 1)) / np.radians(conf["max_angle_deg"])
    score = np.where(ok, dist / max(max_distance, 1e-9) + angle, np.inf)
    pairs = set()
    for i in range(len(poses)):
        order = np.argsort(score[i], kind="stable")[: conf["num_pairs"]]
        pairs.update((min(i, j), max(i, j)) for j in order if np.isfinite(score[i, j]))
    return sorted(pairs)
