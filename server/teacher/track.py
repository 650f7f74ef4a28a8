"""The track check: a label must agree with the same client's neighbouring labels in time.

The single-frame label gate (`label_quality`) cannot see a *confident near miss*: a pose 0.2–1.3 m off with
hundreds of inliers, a tight covariance and candidates that agree (docs/teacher.md). A camera moves
smoothly, though, and its uploads come with a client id and a capture time. So each accepted label of a
client is compared with a smooth local model of that client's *other* accepted labels around it: a
polynomial in time (``degree``), fitted by iteratively reweighted least squares (a Huber-like weight, so one
wrong neighbour does not drag the fit), over the labels within ``window_s`` on both sides. The label is
rejected (``"track_inconsistent"``) when its position sits farther from that fit's prediction than
``max_residual`` × the scene's extent.

The check only ever rejects: a frame without enough neighbours (fewer than ``min_neighbours``, or none on
one side: the model would extrapolate) keeps the single-frame gate's decision, and a rejected label never
becomes a neighbour. It reads positions only; a label off by rotation alone is the single-frame gate's to
judge. It assumes uploads dense in time relative to the motion (the presets' scans are 2 Hz at walking
pace, frames ≈ 0.2 m apart); a client that uploads one frame a minute gets no verdict, not a wrong one.
"""

from __future__ import annotations

import numpy as np

default_conf = {
    "window_s": 4.0,        # neighbours within ± this many seconds of the label's capture time
    "degree": 2,            # the local model of the camera's path: a polynomial in time
    "min_neighbours": 4,    # accepted labels of the same client in the window, at least one on each side
    "max_residual": 0.004,  # × scene extent: how far the label may sit from its neighbours' path (the
                            # benchmark calls a label wrong beyond 0.005 × extent)
    "iterations": 5,        # reweighting passes of the robust fit
    "huber_k": 2.5,         # residuals beyond k robust sigmas are down-weighted
}

REASON = "track_inconsistent"


def residuals(times: np.ndarray, positions: np.ndarray, extent_m: float, conf: dict | None = None) -> np.ndarray:
    """(N,) distance (m) of each label from the path its neighbours predict at its time; NaN where the
    label has no verdict (too few neighbours, or none on one side).

    ``times`` (N,) seconds of one client's accepted labels (any order, distinct), ``positions`` (N, 3)
    camera centres in the scene's frame."""
    conf = {**default_conf, **(conf or {})}
    t = np.asarray(times, dtype=np.float64)
    p = np.asarray(positions, dtype=np.float64).reshape(len(t), 3)
    floor = 0.1 * conf["max_residual"] * extent_m  # the robust scale never below a tenth of the threshold
    out = np.full(len(t), np.nan)
    for i in range(len(t)):
        dt = t - t[i]
        near = (np.abs(dt) <= conf["window_s"]) & (np.arange(len(t)) != i)
        if near.sum() < conf["min_neighbours"] or not ((dt[near] < 0).any() and (dt[near] > 0).any()):
            continue
        x, y = dt[near], p[near]
        A = np.vander(x, conf["degree"] + 1)  # highest power first: the constant term is the last column
        w = np.ones(len(x))
        for _ in range(conf["iterations"]):
            coef, *_ = np.linalg.lstsq(A * w[:, None], y * w[:, None], rcond=None)
            r = np.linalg.norm(A @ coef - y, axis=1)
            sigma = max(1.4826 * float(np.median(r)), floor)
            w = np.sqrt(np.minimum(1.0, conf["huber_k"] * sigma / np.maximum(r, 1e-12)))
        out[i] = float(np.linalg.norm(coef[-1] - p[i]))  # the fit at dt = 0
    return out


def judge(times: np.ndarray, positions: np.ndarray, extent_m: float, conf: dict | None = None) -> list[str | None]:
    """Per label: None (consistent with its neighbours, or no verdict) or ``"track_inconsistent"``."""
    conf = {**default_conf, **(conf or {})}
    r = residuals(times, positions, extent_m, conf)
    limit = conf["max_residual"] * extent_m
    return [REASON if np.isfinite(x) and x > limit else None for x in r]


def judge_rows(rows: list[dict], extent_m: float, frame_interval_s: float, conf: dict | None = None) -> list[dict]:
    """`accuracy.evaluate_teacher` rows of one scan (one client), frames captured every ``frame_interval_s``:
    the same rows, each accepted one that fails the check turned into a rejection with its reason (and
    ``"track_residual_m"`` on every row that got a verdict). Rejected rows are passed through."""
    index = [k for k, r in enumerate(rows) if r["accepted"]]
    out = [dict(r) for r in rows]
    if not index:
        return out
    times = np.array([rows[k]["frame"] * frame_interval_s for k in index])
    res = residuals(times, np.array([rows[k]["t"] for k in index]), extent_m, conf)
    limit = {**default_conf, **(conf or {})}["max_residual"] * extent_m
    for k, x in zip(index, res, strict=True):
        if np.isfinite(x):
            out[k]["track_residual_m"] = float(x)
            if x > limit:
                out[k]["accepted"], out[k]["reason"] = False, REASON
    return out
