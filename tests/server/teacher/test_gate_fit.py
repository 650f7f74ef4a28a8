"""`label_quality.fit` (issue 15): the gate thresholds that accept the most while wrong-accepted stays within
the bound in every condition, on hand-made evidence whose right answer can be read off."""

from __future__ import annotations

from server.teacher import label_quality
from server.teacher.label_quality import Evidence, Sample

# Only min_inliers and max_position_std_m are fitted here; the other thresholds stay off.
GRID = {"min_inliers": (10, 20, 30, 40), "min_inlier_ratio": (0.0,), "max_position_std_m": (None, 0.1, 0.05),
        "max_reprojection_px": (None,), "max_candidate_spread_m": (None,), "max_refine_shift_m": (None,)}


def sample(condition: str, inliers: int, wrong: bool | None, std: float = 0.01) -> Sample:
    return Sample(condition, Evidence(num_keypoints=500, best_retrieval_matches=100, num_matches=200,
                                      pnp_success=wrong is not None, num_inliers=inliers, inlier_ratio=0.6,
                                      position_std_m=std), wrong)


def test_the_loosest_threshold_that_keeps_every_condition_within_the_bound_wins():
    # day: right poses with 25-90 inliers; night: right with 12-35, one wrong with 18
    day = [sample("day", n, False) for n in (25, 50, 70, 90)]
    night = [sample("night", n, False) for n in (12, 15, 25, 35)] + [sample("night", 18, True)]
    fitted = label_quality.fit(day + night, 0.01, GRID)
    assert fitted["feasible"] and fitted["conf"]["min_inliers"] == 20
    assert fitted["conf"]["max_position_std_m"] is None  # the looser value when it changes nothing
    assert fitted["accepted_rate"] == (4 / 4 + 2 / 5) / 2  # conditions weigh the same


def test_a_second_evidence_is_used_when_it_rescues_more_right_poses():
    # the wrong pose has many inliers but an uncertain position: only the covariance check can drop it
    night = [sample("night", n, False) for n in (12, 15, 25)] + [sample("night", 50, True, std=0.3)]
    fitted = label_quality.fit(night, 0.01, GRID)
    assert fitted["conf"] == {"min_inliers": 10, "min_inlier_ratio": 0.0, "max_position_std_m": 0.1,
                              "max_reprojection_px": None, "max_candidate_spread_m": None,
                              "max_refine_shift_m": None}


def test_negatives_must_all_be_rejected_even_among_many_right_poses():
    # one accepted negative is 100 % wrong in its own condition, however many right poses the rest have
    day = [sample("day", 15 + n, False) for n in range(200)]
    negatives = [sample("negatives", 14, True), sample("negatives", 3, None)]
    fitted = label_quality.fit(day + negatives, 0.01, GRID)
    assert fitted["feasible"] and fitted["conf"]["min_inliers"] == 20


def test_no_pose_is_never_accepted_and_an_impossible_bound_is_reported():
    # a wrong pose with more inliers and a tighter std than every right one: no threshold removes only it
    night = [sample("night", 12, False), sample("night", 80, True, std=0.001), sample("night", 60, None)]
    fitted = label_quality.fit(night, 0.01, GRID)
    assert not fitted["feasible"]
    conf = {**label_quality.default_conf, **fitted["conf"]}
    assert label_quality.judge(night[2].evidence, conf) == "pnp_failed"


def test_the_fit_is_deterministic():
    day = [sample("day", n, n % 7 == 0) for n in range(10, 90, 3)]
    assert label_quality.fit(day, 0.05, GRID) == label_quality.fit(list(day), 0.05, GRID)
