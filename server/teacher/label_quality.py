"""The label-quality gate: accept a pose with its evidence, or reject it with a reason. Never a fallback.

hloc, when PnP fails, returns the nearest database image's pose as if it were a result; for a teacher that
is the worst outcome (a wrong label that looks right). Here a failed or weak localization is a rejection
with a reason code the server stores, so the image is simply not used. Defaults are justified by the
measurements in docs/teacher.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

default_conf = {
    "min_keypoints": 30,          # fewer: blank, black or blurred image ("too_few_features")
    "min_retrieval_matches": 12,  # best candidate's match count ("no_retrieval_match")
    "min_matches": 20,            # 2D-3D correspondences before PnP ("too_few_matches")
    "min_inliers": 25,            # distinct query keypoints consistent with the pose ("too_few_inliers")
    "min_inlier_ratio": 0.2,      # inliers / correspondences ("low_inlier_ratio")
    "max_position_std_m": None,   # from the PnP covariance; None: not checked ("uncertain_pose")
    "max_reprojection_px": None,  # p90 inlier reprojection error, px per 320 px ("loose_fit")
    "max_candidate_spread_m": None,  # disagreement of the per-candidate PnP poses ("candidates_disagree")
    "refine_required": True,      # a map with a second map: its refinement must succeed ("refinement_failed")
    "max_refine_shift_m": None,   # the refinement moved the pose farther ("refinement_disagrees")
    "max_refine_position_std_m": None,  # the refined pose's own PnP covariance, as max_position_std_m for the
                                  # first pass; None: not checked ("uncertain_refined_pose")
    "max_refine_candidate_spread_m": None,  # refinements from single candidates' first passes land farther
                                  # from the label (candidate H, docs/teacher.md); None: not computed
                                  # ("refinement_unstable")
}

@dataclass
class Evidence:
    """What localization found, whatever the outcome; the gate reads only this."""

    num_keypoints: int = 0
    best_retrieval_matches: int = 0
    num_matches: int = 0
    pnp_success: bool = False
    num_inliers: int = 0
    inlier_ratio: float = 0.0
    position_std_m: float | None = None
    reprojection_px: float | None = None     # p90 reprojection error of the inliers, px per 320 px
    candidate_spread_m: float | None = None  # largest distance of a single-candidate pose from the pose
    refine_inliers: int | None = None        # distinct inliers of the last guided pass that reached the
                                             # refinement's min_inliers (0: none did; None: no second map)
    refine_shift_m: float | None = None      # distance between the first-pass and the refined pose (None: no
                                             # pass reached the refinement's min_inliers)
    refine_position_std_m: float | None = None  # `position_std` of the refined pose (None: not refined)
    refine_candidate_spread_m: float | None = None  # largest distance of a refinement from one candidate's own
                                                    # first pass to the label (None: not computed, or none)


def position_std(covariance: np.ndarray | None, cam_from_world_rotation: np.ndarray) -> float | None:
    """Largest standard deviation (m) of the camera centre, from pycolmap's 6x6 covariance.

    pycolmap orders the tangent space as [rotation (3), translation (3)] of cam_from_world; with the
    rotation held fixed the centre c = -R^T t has covariance R^T Sigma_t R (first-order, the rotation
    part is ignored, which is enough for a gate)."""
    if covariance is None:
        return None
    cov_t = np.asarray(covariance)[3:, 3:]
    R = np.asarray(cam_from_world_rotation)
    cov_c = R.T @ cov_t @ R
    return float(np.sqrt(max(np.linalg.eigvalsh(cov_c).max(), 0.0)))


def reprojection_spread(xy: np.ndarray, xyz: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray) -> float:
    """90th percentile (px) of the inliers' reprojection errors: a tight fit vs one stretched to its limit."""
    if len(xy) == 0:
        return float("inf")
    cam = xyz @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    uv = cam @ K.T
    uv = uv[:, :2] / np.maximum(uv[:, 2:], 1e-9)
    return float(np.percentile(np.linalg.norm(uv - xy, axis=1), 90))


def judge(evidence: Evidence, conf: dict | None = None) -> str | None:
    """None when the result is good enough to be a label, else the first failed check's reason code."""
    conf = {**default_conf, **(conf or {})}
    if evidence.num_keypoints < conf["min_keypoints"]:
        return "too_few_features"
    if evidence.best_retrieval_matches < conf["min_retrieval_matches"]:
        return "no_retrieval_match"
    if evidence.num_matches < conf["min_matches"]:
        return "too_few_matches"
    if not evidence.pnp_success:
        return "pnp_failed"
    if evidence.num_inliers < conf["min_inliers"]:
        return "too_few_inliers"
    if evidence.inlier_ratio < conf["min_inlier_ratio"]:
        return "low_inlier_ratio"
    limit = conf["max_position_std_m"]
    if limit is not None and (evidence.position_std_m is None or evidence.position_std_m > limit):
        return "uncertain_pose"
    limit = conf["max_reprojection_px"]
    if limit is not None and (evidence.reprojection_px is None or evidence.reprojection_px > limit):
        return "loose_fit"
    limit = conf["max_candidate_spread_m"]
    if limit is not None and evidence.candidate_spread_m is not None and evidence.candidate_spread_m > limit:
        return "candidates_disagree"
    if evidence.refine_inliers is not None and evidence.refine_shift_m is None and conf["refine_required"]:
        return "refinement_failed"
    limit = conf["max_refine_shift_m"]
    if limit is not None and evidence.refine_shift_m is not None and evidence.refine_shift_m > limit:
        return "refinement_disagrees"
    limit = conf["max_refine_position_std_m"]
    if limit is not None and evidence.refine_position_std_m is not None and evidence.refine_position_std_m > limit:
        return "uncertain_refined_pose"
    limit = conf["max_refine_candidate_spread_m"]
    if (limit is not None and evidence.refine_candidate_spread_m is not None
            and evidence.refine_candidate_spread_m > limit):
        return "refinement_unstable"
    return None


# Calibration (issue 15): thresholds fitted on some conditions, reported on others (bench/teacher_calibrate.py).
# Each fitted threshold's values, loosest first; None: the check is off. The other checks keep their defaults.
default_grid = {
    "min_inliers": (10, 12, 15, 20, 25, 30, 40, 60),
    "min_inlier_ratio": (0.0, 0.1, 0.2, 0.3, 0.4, 0.5),
    "max_position_std_m": (None, 0.5, 0.3, 0.2, 0.15, 0.1, 0.07, 0.05, 0.03, 0.02),
    "max_reprojection_px": (None, 3.0, 2.5, 2.0, 1.5, 1.0),
    "max_candidate_spread_m": (None, 2.0, 1.0, 0.5, 0.3, 0.2, 0.1),
    "max_refine_shift_m": (None, 0.5, 0.3, 0.2, 0.1, 0.05),  # fitted only where samples were refined
}  # max_refine_position_std_m is not fitted (each threshold multiplies the exhaustive grid): a PR score and a
   # `--gate` candidate of `condo bench teacher --calibrate`
OPEN = {"min_inliers": 0, "min_inlier_ratio": 0.0, "max_position_std_m": None, "max_reprojection_px": None,
        "max_candidate_spread_m": None, "max_refine_shift_m": None}


@dataclass
class Sample:
    """One localization for calibration: its condition, the gate's evidence, and whether its pose is wrong
    (None: no pose was found, so no gate can accept it)."""

    condition: str
    evidence: Evidence
    wrong: bool | None


def fit(samples: list[Sample], max_wrong_rate: float = 0.01, grid: dict | None = None,
        base: dict | None = None) -> dict:
    """The gate (``base`` with the ``grid`` thresholds chosen) that accepts the most, averaged over the
    conditions of ``samples`` (each condition weighs the same), while wrong-accepted stays <= ``max_wrong_rate``
    of the accepted in *every* condition (a condition of negatives, all wrong, may then accept none).

    Exhaustive over the grid; ties go to the loosest thresholds (grid order), so the result is deterministic.
    When no gate meets the bound, the one with the fewest wrong labels over the bound wins (``feasible`` False).
    Returns ``{"conf": thresholds, "feasible": bool, "accepted_rate": mean over conditions}``."""
    from itertools import product

    grid = {**default_grid, **(grid or {})}
    if all(s.evidence.refine_shift_m is None for s in samples):  # not refined: the check can only reject
        grid["max_refine_shift_m"] = (None,)
    base = {**default_conf, **(base or {})}
    names = list(grid)
    conditions = sorted({s.condition for s in samples})
    cond_of = np.array([conditions.index(s.condition) for s in samples], dtype=np.int64)
    has_pose = np.array([s.wrong is not None for s in samples], bool)
    wrong = np.array([bool(s.wrong) for s in samples], bool)
    # The gate is an AND of independent checks: what each fitted value passes, and what the rest pass.
    rest = np.array([judge(s.evidence, {**base, **OPEN}) is None for s in samples], bool) & has_pose
    passes = {n: [np.array([judge(s.evidence, {**base, **OPEN, n: v}) is None for s in samples], bool)
                  for v in grid[n]] for n in names}
    sizes = np.bincount(cond_of, minlength=len(conditions)).astype(float)
    best, best_key = None, None
    for choice in product(*(range(len(grid[n])) for n in names)):
        accept = rest.copy()
        for n, k in zip(names, choice, strict=True):
            accept &= passes[n][k]
        acc = np.bincount(cond_of, weights=accept, minlength=len(conditions))
        bad = np.bincount(cond_of, weights=accept & wrong, minlength=len(conditions))
        excess = float(np.maximum(bad - max_wrong_rate * acc, 0.0).sum())
        key = (-excess, float(np.mean(acc / sizes)))
        if best_key is None or key > best_key:
            best, best_key = choice, key
    conf = {n: grid[n][k] for n, k in zip(names, best, strict=True)}
    return {"conf": conf, "feasible": best_key[0] == 0.0, "accepted_rate": best_key[1]}
