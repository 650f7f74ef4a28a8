"""The measuring stages of `condo bench teacher`: queries with the gate wide open (their evidence and
errors), negative images, and the outcome of a gate over measured rows; shared by the per-condition table
(`bench/teacher.py`) and the gate calibration (`bench/teacher_calibrate.py`).
"""

from __future__ import annotations

import ctypes
import glob
import os
import time
from pathlib import Path

import numpy as np

DEFAULT_DATA = Path("runs/bench/data/office-loop-seed0")  # shared with `condo bench condo`
OPEN_GATE = {"min_keypoints": 1, "min_retrieval_matches": 0, "min_matches": 4, "min_inliers": 0,
             "min_inlier_ratio": 0.0, "max_position_std_m": None, "refine_required": False}
SWEEP_MIN_INLIERS = (0, 10, 15, 20, 25, 30, 40, 60)
SWEEP_MIN_RATIO = (0.0, 0.1, 0.2, 0.3, 0.4)


def one_thread() -> None:
    """Pin OpenCV and numpy's OpenBLAS to one thread, even when numpy is already imported."""
    import cv2

    cv2.setNumThreads(1)
    import numpy

    for lib in glob.glob(os.path.join(os.path.dirname(numpy.__file__), "..", "numpy.libs", "*openblas*.so*")):
        handle = ctypes.CDLL(lib)
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                     "openblas_set_num_threads"):
            if hasattr(handle, name):
                getattr(handle, name)(1)
                break


def measure(scene_map, frames, intrinsics, width: int, height: int, progress=None,
            gate: dict = OPEN_GATE, conf: dict | None = None) -> list[dict]:
    """Localize every frame at width x height with the gate open; one row of evidence and error each.
    ``conf``: overrides of the hloc query conf (`server.teacher.hloc.default_conf`), e.g. more keypoints."""
    import cv2

    from server.teacher import hloc
    from shared.geometry import position_error, rotation_error_deg

    conf = {"resize_max": max(width, height), **(conf or {}), "gate": gate}
    rows = []
    for n, frame in enumerate(frames):
        image = cv2.imread(str(frame.image_path), cv2.IMREAD_COLOR)
        if image.shape[:2] != (height, width):
            image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        loc = hloc.query(scene_map, image, intrinsics, conf)
        cpu_ms, wall_ms = 1e3 * (time.process_time() - cpu0), 1e3 * (time.perf_counter() - wall0)
        ev = loc.evidence
        row = {"scan": frame.scan, "frame": frame.index, "cpu_ms": cpu_ms, "wall_ms": wall_ms, **loc.timings_ms,
               **{k: getattr(ev, k) for k in ev.__dataclass_fields__}, "error_m": None, "error_deg": None}
        if loc.pose is not None:
            row["error_m"] = float(position_error(loc.pose, frame.pose))
            row["error_deg"] = float(rotation_error_deg(loc.pose, frame.pose))
        rows.append(row)
        if progress:
            progress(n + 1, len(frames))
    return rows


def negative_images(count: int, seed: int = 1000) -> list[np.ndarray]:
    """Images of places that are not in the map: other city blocks, an indoor room, random noise."""
    from server.data.synth.conditions import make as make_conditions
    from server.data.synth.pipeline import build_world, render_frame
    from server.data.synth.presets import INTRINSICS, PRESETS
    from server.data.synth.trajectory import poses as trajectory_poses
    from server.data.synth.world import scene_rng

    specs = [("block", PRESETS["office-loop"]["scenes"]["office-loop"]),
             ("room", PRESETS["pose-change"]["scenes"]["room"])]
    images = []
    for name, spec in specs:
        w = build_world(name, spec, seed)
        c2ws = trajectory_poses(w, count, scene_rng(seed, name, 3, 0), {})
        images += [render_frame(w, make_conditions(weather="sunny"), c2w, INTRINSICS, seed, 0, i)
                   for i, c2w in enumerate(c2ws)]
    rng = np.random.default_rng(seed)
    images += [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(count)]
    return images


def measure_negatives(scene_map, images, intrinsics, progress=None, gate: dict = OPEN_GATE,
                      conf: dict | None = None) -> list[dict]:
    """Open-gate evidence for images that must all be rejected: any pose found is wrong."""
    from server.teacher import hloc

    rows = []
    for n, image in enumerate(images):
        loc = hloc.query(scene_map, image, intrinsics, {**(conf or {}), "gate": gate})
        ev = loc.evidence
        rows.append({**{k: getattr(ev, k) for k in ev.__dataclass_fields__},
                     "error_m": float("inf") if loc.pose is not None else None, "error_deg": float("inf")})
        if progress:
            progress(n + 1, len(images))
    return rows


def outcome(rows: list[dict], gate_conf: dict, wrong_m: float, wrong_deg: float) -> dict:
    from server.teacher import label_quality

    keys = label_quality.Evidence.__dataclass_fields__
    accepted = [r for r in rows if r["error_m"] is not None and label_quality.judge(
        label_quality.Evidence(**{k: r.get(k) for k in keys}), gate_conf) is None]
    wrong = [r for r in accepted if r["error_m"] > wrong_m or r["error_deg"] > wrong_deg]
    err_m = [r["error_m"] for r in accepted]
    err_deg = [r["error_deg"] for r in accepted]
    return {"n": len(rows), "accepted_rate": len(accepted) / max(1, len(rows)),
            "wrong_accepted_rate": len(wrong) / max(1, len(accepted)),
            "median_m": float(np.median(err_m)) if err_m else None,
            "median_deg": float(np.median(err_deg)) if err_deg else None,
            "mean_m": float(np.mean(err_m)) if err_m else None,
            "max_inliers_of_wrong": max((r["num_inliers"] for r in rows if r["error_m"] is not None and (
                r["error_m"] > wrong_m or r["error_deg"] > wrong_deg)), default=0)}
