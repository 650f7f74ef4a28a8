"""The XFeat + SIFT teacher (issue 15): XFeat finds the pose at night, a SIFT map stored in the same file refines
it by guided matching; the map file carries both; a night frame of smoke is labelled right and more precisely
than by XFeat alone; images of other places and noise are still refused; results are deterministic."""

from __future__ import annotations

import numpy as np
from test_hloc import read

from server.teacher import hloc, load_teacher, refine
from server.teacher.label_quality import Evidence, judge
from server.teacher.scenemap import load_map, save_map
from shared.geometry import position_error, rotation_error_deg


def test_the_map_file_carries_a_sift_map_of_the_same_frames(combined_map, tmp_path):
    scene_map = load_map(combined_map)
    assert scene_map.conf["features"]["extractor"] == "xfeat" and scene_map.descriptors.shape[1] == 64
    second = scene_map.refine
    assert second is not None and second.refine is None
    assert second.conf["features"]["extractor"] == "sift" and second.descriptors.shape[1] == 128
    assert second.names == scene_map.names and len(second.points3d) > 0
    again = load_map(save_map(scene_map, tmp_path / "copy.npz"))
    assert np.array_equal(again.refine.points3d, second.points3d)
    assert np.array_equal(again.refine.descriptors, second.descriptors) and again.refine.conf == second.conf


def test_a_build_conf_naming_no_features_gets_xfeat_sift_and_sift_settings_alone_stay_sift():
    from server.teacher.mapping import DEFAULT_FEATURES, _merge, preset_conf

    assert DEFAULT_FEATURES == "xfeat+sift"
    default = _merge({})
    assert default["features"]["extractor"] == "xfeat" and default["refine_features"] == "sift"
    tuned = _merge({"features": {"max_keypoints": 256}})  # SIFT's own settings, as before the default changed
    assert tuned["features"] == {**_merge({"features": "sift"})["features"], "max_keypoints": 256}
    assert not tuned.get("refine_features")
    for conf in ({"features": "sift"}, preset_conf("sift"), preset_conf("sift", {"seed": 3})):  # bench teacher's way
        assert _merge(conf)["features"]["extractor"] == "sift" and not _merge(conf).get("refine_features")


def test_guided_matches_around_the_true_pose_reproject_onto_their_keypoints(combined_map, smoke, heldout_frames):
    scene_map = load_map(combined_map)
    frame = heldout_frames[3]
    nearest = int(np.argmin([np.linalg.norm(p.t - frame.pose.t) for p in scene_map.poses]))
    query = refine.query_features(scene_map.refine, read(frame), refine.default_conf)
    K, cam_from_world = smoke.intrinsics.K(), frame.pose.world_to_cam_matrix()
    m = refine.guided_matches(scene_map.refine, query, [scene_map.names[nearest]], cam_from_world, K, 4.0,
                              refine.default_conf)
    assert len(m.keypoints) >= 30
    assert len(np.unique(m.query_ids)) == len(m.query_ids)  # one match per query keypoint
    cam = m.points3d @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    uv = cam[:, :2] @ K[:2, :2].T / cam[:, 2:] + K[:2, 2]
    assert np.median(np.linalg.norm(uv - m.keypoints, axis=1)) < 1.0


def test_night_frames_are_labelled_and_refined_beyond_xfeat_alone(combined_map, smoke, night):
    # the whole 24-frame night scan, not `night`'s every 4th frame: on 6 frames the two medians can tie
    # (0.0743 vs 0.0742 m on one CPU; 0.047 vs 0.078 m over the scan)
    night = smoke.by_role("inference")[1].frames
    refined = load_teacher("hloc", map_path=combined_map)
    alone = load_teacher("hloc", map_path=combined_map, conf={"refine": {"enabled": False}})
    wrong_m = 0.005 * smoke.scene_extent_m[night[0].scene]
    errors, errors_alone = [], []
    for frame in night:
        result = refined.label(read(frame), smoke.intrinsics, frame)
        if result.accepted:
            errors.append(position_error(result.pose, frame.pose))
            assert rotation_error_deg(result.pose, frame.pose) < 2.0
        first = alone.label(read(frame), smoke.intrinsics, frame)
        if first.accepted:
            errors_alone.append(position_error(first.pose, frame.pose))
    assert len(errors) >= len(night) - 1, errors
    assert np.median(errors) < wrong_m and np.median(errors) < np.median(errors_alone), (errors, errors_alone)


def test_a_night_frame_is_labelled_right_and_rejected_by_no_check(combined_map, smoke, night):
    teacher = load_teacher("hloc", map_path=combined_map)
    frame = night[2]
    result = teacher.label(read(frame), smoke.intrinsics, frame)
    assert result.accepted and result.reason is None and result.covariance is not None
    evidence = hloc.query(load_map(combined_map), read(frame), smoke.intrinsics).evidence
    assert 0 < evidence.refine_position_std_m < 0.005 * smoke.scene_extent_m[frame.scene]  # the refined pose's own
    assert position_error(result.pose, frame.pose) < 0.005 * smoke.scene_extent_m[frame.scene]
    assert rotation_error_deg(result.pose, frame.pose) < 2.0


def test_a_failed_refinement_is_rejected_and_the_first_pass_evidence_is_gated():
    found = dict(num_keypoints=500, best_retrieval_matches=80, num_matches=150, pnp_success=True, num_inliers=60,
                 inlier_ratio=0.5)
    assert judge(Evidence(**found, refine_inliers=40, refine_shift_m=0.05)) is None
    assert judge(Evidence(**found, refine_inliers=3, refine_shift_m=None)) == "refinement_failed"
    assert judge(Evidence(**found, refine_inliers=3), {"refine_required": False}) is None
    assert judge(Evidence(**found, refine_inliers=40, refine_shift_m=0.4), {"max_refine_shift_m": 0.3}) \
        == "refinement_disagrees"
    # many guided "inliers" do not rescue a first pass that found too few
    assert judge(Evidence(**{**found, "num_inliers": 12}, refine_inliers=51, refine_shift_m=0.02)) \
        == "too_few_inliers"


# the first pass's evidence of a good label, refined
REFINED = dict(num_keypoints=500, best_retrieval_matches=80, num_matches=150, pnp_success=True, num_inliers=60,
               inlier_ratio=0.5, refine_inliers=40, refine_shift_m=0.05)


def test_a_refined_pose_whose_own_covariance_is_too_wide_is_rejected_when_the_gate_asks():
    found = REFINED
    assert judge(Evidence(**found, refine_position_std_m=0.2)) is None  # off by default
    assert judge(Evidence(**found, refine_position_std_m=0.2), {"max_refine_position_std_m": 0.1}) \
        == "uncertain_refined_pose"
    assert judge(Evidence(**found, refine_position_std_m=0.05), {"max_refine_position_std_m": 0.1}) is None
    # a map without a second map has no refined pose: the check does not apply
    assert judge(Evidence(**{k: v for k, v in found.items() if not k.startswith("refine")}),
                 {"max_refine_position_std_m": 0.1}) is None


# --- candidate H (docs/teacher.md): refinements from the candidates' own first passes -------------------


def test_a_label_whose_candidates_refine_elsewhere_is_rejected_when_the_gate_asks():
    found = REFINED
    assert judge(Evidence(**found, refine_candidate_spread_m=0.5)) is None  # off by default
    assert judge(Evidence(**found, refine_candidate_spread_m=0.5), {"max_refine_candidate_spread_m": 0.1}) \
        == "refinement_unstable"
    assert judge(Evidence(**found, refine_candidate_spread_m=0.05), {"max_refine_candidate_spread_m": 0.1}) is None
    # no candidate refinement succeeded: no verdict, the other checks decide
    assert judge(Evidence(**found, refine_candidate_spread_m=None), {"max_refine_candidate_spread_m": 0.1}) is None


def test_day_frames_refine_to_the_label_from_every_candidates_first_pass(combined_map, smoke):
    scene_map = load_map(combined_map)
    day = [s for s in smoke.by_role("inference") if s.conditions["time"] != "night"][0].frames[::6]
    for frame in day:
        plain = hloc.query(scene_map, read(frame), smoke.intrinsics)
        assert plain.evidence.refine_candidate_spread_m is None  # not computed unless the gate checks it
        checked = hloc.query(scene_map, read(frame), smoke.intrinsics,
                             {"gate": {"max_refine_candidate_spread_m": 0.0025 * smoke.scene_extent_m[frame.scene]}})
        assert checked.reason is None and checked.evidence.refine_candidate_spread_m is not None
        assert checked.evidence.refine_candidate_spread_m < 0.01  # the same basin: the same pose, to the cm
        assert np.allclose(checked.pose.t, plain.pose.t)  # the label itself is unchanged

