"""The track check: a label must agree with the same client's neighbouring labels in time.

The single-frame label gate (`label_quality`) cannot see a *confident near miss*: a pose 0.2–1.3 m off with
hundreds of inliers, a tight covariance and candidates that agree (docs/teacher.md). A camera moves
smoothly, though, and its uploads come with a client id and a capture time. So each accepted label of a
client is compared with a smooth local model of that client's *other* accepted labels around it: a
polynomial in time (``degree``), fitted by iteratively reweighted least squares (a Huber-like weight, so one
wrong neighbour does not drag the fit), over the labels within ``window_s`` on both sides. The label is off
track (`off_track`) when its position sits farther from that fit's prediction than ``max_residual`` × the
scene's extent; `complete` then gives it the track's pose (and fills refused frames between on-track
labels), or, reject-only (``complete`` false), leaves it without one, to be rejected
(``"track_inconsistent"``).

A frame without enough neighbours (fewer than ``min_neighbours``, or none on one side: the model would
extrapolate) keeps the single-frame gate's decision, and a label rejected before (by the frame gate, or by
an earlier check) is no neighbour. It reads positions only; a label off by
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
    "complete": True,       # the track completes labels (`complete`, candidate E′) instead of only rejecting
    "max_gap_s": 3.0,       # `complete`: the on-track labels around a frame at most this far apart
}

REASON = "track_inconsistent"


def fillable(reason: str | None) -> bool:
    """Whether a frame the label gate refused for ``reason`` may take the track's pose: not a blank image
    (``too_few_features``), and not one the track itself rejected."""
    return not (reason or "").startswith(("too_few_features", REASON))


class _Path:
    """The usable labels of one client, sorted by time, and the robust local fit through them."""

    def __init__(self, times: np.ndarray, positions: np.ndarray, use: np.ndarray, extent_m: float, conf: dict):
        self.t = np.asarray(times, dtype=np.float64)
        self.p = np.asarray(positions, dtype=np.float64).reshape(len(self.t), 3)
        self.usable = use & np.isfinite(self.t) & np.isfinite(self.p).all(axis=1)
        self.index = np.flatnonzero(self.usable)[np.argsort(self.t[self.usable], kind="stable")]
        self.ts = self.t[self.index]
        self.conf = conf
        self.floor = 0.1 * conf["max_residual"] * extent_m  # the robust scale never below a tenth of the threshold

    def neighbours(self, at: float, skip: int | None = None) -> np.ndarray:
        """Indices of the usable labels within ± window_s of ``at`` (by time), ``skip`` left out."""
        lo = int(np.searchsorted(self.ts, at - self.conf["window_s"], side="left"))
        hi = int(np.searchsorted(self.ts, at + self.conf["window_s"], side="right"))
        near = self.index[lo:hi]
        return near[near != skip] if skip is not None else near

    def predict(self, at: float, skip: int | None = None) -> np.ndarray | None:
        """The path's position at time ``at`` from the neighbours (None: too few, none on one side, or one at
        the very same time)."""
        near = self.neighbours(at, skip)
        dt = self.t[near] - at
        # too few, none on one side, or two at one time (also ``at``'s): a clock too coarse to order frames
        if len(near) < self.conf["min_neighbours"] or not ((dt < 0).any() and (dt > 0).any()) or \
                len(np.unique(np.append(dt, 0.0))) < len(dt) + 1:
            return None
        A = np.vander(dt, self.conf["degree"] + 1)  # highest power first: the constant term is the last column
        y, w = self.p[near], np.ones(len(dt))
        for _ in range(self.conf["iterations"]):
            try:
                coef, *_ = np.linalg.lstsq(A * w[:, None], y * w[:, None], rcond=None)
            except np.linalg.LinAlgError:
                return None
            r = np.linalg.norm(A @ coef - y, axis=1)
            sigma = max(1.4826 * float(np.median(r)), self.floor)
            w = np.sqrt(np.minimum(1.0, self.conf["huber_k"] * sigma / np.maximum(r, 1e-12)))
        return coef[-1]  # the fit at dt = 0


def off_track(residual: np.ndarray, extent_m: float, conf: dict | None = None) -> np.ndarray:
    """Which labels sit off their neighbours' path: a verdict (finite ``residual``) beyond ``max_residual``
    × extent."""
    limit = {**default_conf, **(conf or {})}["max_residual"] * extent_m
    r = np.asarray(residual, dtype=np.float64)
    return np.isfinite(r) & (r > limit)


def residuals(times: np.ndarray, positions: np.ndarray, extent_m: float, conf: dict | None = None,
              targets: np.ndarray | None = None) -> np.ndarray:
    """(N,) distance (m) of each label from the path its neighbours predict at its time; NaN where the
    label has no verdict: too few neighbours, none on one side, two labels at the very same time in its
    window (a clock that ticks in whole seconds cannot order a 2 Hz client's frames), or a non-finite
    position (which is no neighbour either).

    ``times`` (N,) seconds of one client's accepted labels (any order), ``positions`` (N, 3) camera centres
    in the scene's frame; ``targets``: the indices to judge (default: all; the others only serve as
    neighbours)."""
    conf = {**default_conf, **(conf or {})}
    path = _Path(times, positions, np.ones(len(times), bool), extent_m, conf)
    out = np.full(len(path.t), np.nan)
    for i in range(len(path.t)) if targets is None else np.asarray(targets, dtype=np.int64):
        if path.usable[i]:
            at = path.predict(path.t[i], skip=i)
            if at is not None:
                out[i] = float(np.linalg.norm(at - path.p[i]))
    return out


def complete(times: np.ndarray, positions: np.ndarray, quats: np.ndarray, accepted: np.ndarray,
             fillable: np.ndarray, extent_m: float, conf: dict | None = None) -> tuple[list, np.ndarray, np.ndarray]:
    """The track completes one client's labels (docs/teacher.md, "Candidate E"): per frame its kind —
    ``"kept"`` (an accepted label on track, or without a verdict), ``"corrected"`` (accepted, off track: it
    takes the track's pose), ``"filled"`` (not accepted but ``fillable``: it takes the track's pose) or None
    (no label) — and the (N, 3) positions and (N, 4) wxyz quaternions of the labels.

    The track's pose at a frame: the position the on-track labels' robust fit predicts at its time, the
    rotation interpolated between the nearest on-track labels before and after it (normalised linear
    interpolation), which must be at most ``max_gap_s`` apart; none where either is missing.
    ``positions``/``quats`` of rows not accepted are ignored (any values). ``conf["complete"]`` false:
    reject-only, nothing is corrected or filled (an off-track label's kind is None)."""
    conf = {**default_conf, **(conf or {})}
    t = np.asarray(times, dtype=np.float64)
    accepted, fillable = np.asarray(accepted, bool), np.asarray(fillable, bool)
    p_in = np.where(accepted[:, None], np.asarray(positions, dtype=np.float64).reshape(len(t), 3), np.nan)
    q_in = np.asarray(quats, dtype=np.float64).reshape(len(t), 4)
    r = np.full(len(t), np.nan)
    acc = np.flatnonzero(accepted)
    r[acc] = residuals(t[acc], p_in[acc], extent_m, conf)
    on = accepted & ~off_track(r, extent_m, conf)
    kinds: list[str | None] = ["kept" if x else None for x in on]
    if not conf["complete"]:
        return kinds, p_in, q_in.copy()
    path = _Path(t, p_in, on, extent_m, conf)
    p_out, q_out = p_in.copy(), q_in.copy()
    for i in range(len(t)):
        if on[i] or not (accepted[i] or fillable[i]) or not np.isfinite(t[i]):
            continue
        k = int(np.searchsorted(path.ts, t[i], side="left"))
        if k == 0 or k == len(path.ts) or path.ts[k] == t[i] or path.ts[k] - path.ts[k - 1] > conf["max_gap_s"]:
            continue
        if np.count_nonzero(t == t[i]) > 1:  # another frame at its time: which one is where is unknown
            continue
        at = path.predict(t[i])
        if at is None:
            continue
        before, after = path.index[k - 1], path.index[k]
        q0, q1 = q_in[before], q_in[after]
        q1 = q1 if np.dot(q0, q1) >= 0 else -q1
        a = (t[i] - t[before]) / (t[after] - t[before])
        q = (1 - a) * q0 + a * q1
        kinds[i] = "corrected" if accepted[i] else "filled"
        p_out[i], q_out[i] = at, q / np.linalg.norm(q)
    return kinds, p_out, q_out


def judge(times: np.ndarray, positions: np.ndarray, extent_m: float, conf: dict | None = None) -> list[str | None]:
    """Per label: None (consistent with its neighbours, or no verdict) or ``"track_inconsistent"``."""
    return [REASON if x else None for x in off_track(residuals(times, positions, extent_m, conf), extent_m, conf)]
