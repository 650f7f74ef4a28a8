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
one side: the model would extrapolate) keeps the single-frame gate's decision, and a label rejected before
(by the frame gate, or by an earlier check) is no neighbour. It reads positions only; a label off by
rotation alone is the single-frame gate's to judge. It assumes uploads dense in time relative to the
motion (the presets' scans stand for 2 Hz at a slow walk, frames ≈ 0.15 m apart); a client that uploads
one frame a minute gets no verdict, not a wrong one.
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


def residuals(times: np.ndarray, positions: np.ndarray, extent_m: float, conf: dict | None = None,
              targets: np.ndarray | None = None) -> np.ndarray:
    """(N,) distance (m) of each label from the path its neighbours predict at its time; NaN where the
    label has no verdict: too few neighbours, none on one side, a neighbour at the very same time (a clock
    that ticks in whole seconds cannot order a 2 Hz client's frames), or a non-finite position (which is
    no neighbour either).

    ``times`` (N,) seconds of one client's accepted labels (any order), ``positions`` (N, 3) camera centres
    in the scene's frame; ``targets``: the indices to judge (default: all; the others only serve as
    neighbours)."""
    conf = {**default_conf, **(conf or {})}
    t = np.asarray(times, dtype=np.float64)
    p = np.asarray(positions, dtype=np.float64).reshape(len(t), 3)
    out = np.full(len(t), np.nan)
    usable = np.isfinite(t) & np.isfinite(p).all(axis=1)
    index = np.flatnonzero(usable)[np.argsort(t[usable], kind="stable")]  # usable labels by time
    ts = t[index]
    floor = 0.1 * conf["max_residual"] * extent_m  # the robust scale never below a tenth of the threshold
    for i in range(len(t)) if targets is None else np.asarray(targets, dtype=np.int64):
        if not usable[i]:
            continue
        lo = int(np.searchsorted(ts, t[i] - conf["window_s"], side="left"))
        hi = int(np.searchsorted(ts, t[i] + conf["window_s"], side="right"))
        near = index[lo:hi]
        near = near[near != i]
        dt = t[near] - t[i]
        if len(near) < conf["min_neighbours"] or not ((dt < 0).any() and (dt > 0).any()) or (dt == 0).any():
            continue
        out[i] = _fit_residual(dt, p[near], p[i], conf, floor)
    return out


def _fit_residual(dt: np.ndarray, y: np.ndarray, at: np.ndarray, conf: dict, floor: float) -> float:
    """Distance of ``at`` from the robust polynomial fit of ``y`` (K, 3) over ``dt`` (K,), evaluated at 0."""
    A = np.vander(dt, conf["degree"] + 1)  # highest power first: the constant term is the last column
    w = np.ones(len(dt))
    for _ in range(conf["iterations"]):
        try:
            coef, *_ = np.linalg.lstsq(A * w[:, None], y * w[:, None], rcond=None)
        except np.linalg.LinAlgError:
            return float("nan")
        r = np.linalg.norm(A @ coef - y, axis=1)
        sigma = max(1.4826 * float(np.median(r)), floor)
        w = np.sqrt(np.minimum(1.0, conf["huber_k"] * sigma / np.maximum(r, 1e-12)))
    return float(np.linalg.norm(coef[-1] - at))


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
