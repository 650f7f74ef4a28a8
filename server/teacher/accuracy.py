"""How good are a teacher's labels: accepted rate, wrong-but-accepted rate, errors of accepted labels.

A label is *wrong* when it is off by more than 0.5 % of the scene extent or 2 degrees: at that size an
APR trained on it would learn a visibly wrong place. Errors are over accepted frames only (rejected frames
cost coverage, not accuracy).
"""

from __future__ import annotations

import time
from collections import Counter

import cv2
import numpy as np

from server.data.scans import Frame, Intrinsics
from shared.geometry import position_error, rotation_error_deg

from .teachers import Teacher

default_conf = {
    "wrong_fraction_of_extent": 0.005,
    "wrong_deg": 2.0,
}


def _stat(values: list[float], fn) -> float | None:
    return float(fn(values)) if values else None


def evaluate_teacher(teacher: Teacher, frames: list[Frame], intrinsics: Intrinsics, scene_extent_m: float,
                     conf: dict | None = None, progress=None) -> dict:
    """Summary over `frames` (keys of `condo teacher eval --json`) plus per-scan summaries and one row per
    frame (with the accepted pose, so the benchmark labels its pool from these rows)."""
    conf = {**default_conf, **(conf or {})}
    wrong_m = conf["wrong_fraction_of_extent"] * scene_extent_m
    rows = []
    for n, frame in enumerate(frames):
        image = cv2.imread(str(frame.image_path), cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"cannot read image {frame.image_path}")
        cpu0 = time.thread_time()
        result = teacher.label(image, intrinsics, frame)
        cpu_ms = 1e3 * (time.thread_time() - cpu0)
        row = {"scan": frame.scan, "frame": frame.index, "accepted": result.accepted, "reason": result.reason,
               "ms": result.ms, "cpu_ms": cpu_ms, "inliers": result.inliers, "inlier_ratio": result.inlier_ratio}
        if result.accepted:
            row |= pose_quality(result.pose, frame.pose, scene_extent_m, conf)
        rows.append(row)
        if progress:
            progress(n + 1, len(frames), {"stage": "localize"})
    summary = summarize_labels(rows)
    summary["wrong_threshold_m"] = wrong_m
    summary["wrong_threshold_deg"] = conf["wrong_deg"]
    summary["per_scan"] = {scan: summarize_labels([r for r in rows if r["scan"] == scan])
                           for scan in dict.fromkeys(r["scan"] for r in rows)}
    summary["rows"] = rows
    return summary


def pose_quality(pose, truth, scene_extent_m: float, conf: dict | None = None) -> dict:
    """A label's row fields against ground truth: ``t``, ``q``, ``error_m``, ``error_deg`` and ``wrong``
    (off by more than ``wrong_fraction_of_extent`` × extent or ``wrong_deg``)."""
    conf = {**default_conf, **(conf or {})}
    error_m, error_deg = float(position_error(pose, truth)), float(rotation_error_deg(pose, truth))
    return {"t": pose.t.tolist(), "q": pose.q.tolist(), "error_m": error_m, "error_deg": error_deg,
            "wrong": error_m > conf["wrong_fraction_of_extent"] * scene_extent_m or error_deg > conf["wrong_deg"]}


def summarize_labels(rows: list[dict]) -> dict:
    """Accepted and wrong-but-accepted rates, errors of accepted labels, timings, rejection reasons."""
    accepted = [r for r in rows if r["accepted"]]
    err_m = [r["error_m"] for r in accepted]
    err_deg = [r["error_deg"] for r in accepted]
    return {
        "accepted_rate": len(accepted) / len(rows) if rows else 0.0,
        "wrong_accepted_rate": (sum(r["wrong"] for r in accepted) / len(accepted)) if accepted else 0.0,
        "median_m": _stat(err_m, np.median), "median_deg": _stat(err_deg, np.median),
        "mean_m": _stat(err_m, np.mean), "mean_deg": _stat(err_deg, np.mean),
        "ms_per_query": _stat([r["ms"] for r in rows], np.mean),
        "cpu_ms_per_query": _stat([r["cpu_ms"] for r in rows], np.mean),
        "n": len(rows),
        "reasons": dict(Counter(r["reason"] for r in rows if not r["accepted"])),
    }
