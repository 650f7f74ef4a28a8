"""The track check (`server.teacher.track`): a label must sit on the path the same client's other labels
trace around it in time; it only ever rejects, and only with neighbours on both sides."""

from __future__ import annotations

import numpy as np

from server.teacher.track import REASON, complete, default_conf, judge, residuals

EXTENT = 45.0  # m: the threshold is 0.004 x this = 0.18 m
LIMIT = default_conf["max_residual"] * EXTENT


def _walk(n: int = 25, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A client walking a gentle curve at 0.4 m/s, one frame every 0.5 s, labels 2 cm noisy."""
    t = np.arange(n) * 0.5
    path = np.stack([0.4 * t, 0.02 * t**2, np.full(n, 1.6)], 1)
    return t, path + np.random.default_rng(seed).normal(0, 0.02, (n, 3))


def test_right_labels_along_a_smooth_path_all_pass():
    t, p = _walk()
    assert judge(t, p, EXTENT) == [None] * len(t)


def test_a_near_miss_label_is_rejected_though_its_neighbours_are_right():
    t, p = _walk()
    p[12] += [0.0, 0.35, 0.0]  # 0.35 m sideways: the kind of confident near miss the frame gate accepts
    verdict = judge(t, p, EXTENT)
    assert verdict[12] == REASON
    assert verdict.count(REASON) == 1


def test_one_wrong_neighbour_does_not_reject_the_right_labels_beside_it():
    t, p = _walk()
    p[12] += [0.0, 1.2, 0.0]
    r = residuals(t, p, EXTENT)
    assert r[11] < LIMIT and r[13] < LIMIT  # the robust fit down-weights frame 12 when judging its neighbours
    assert r[12] > LIMIT


def test_a_label_without_neighbours_on_both_sides_gets_no_verdict():
    t, p = _walk()
    p[0] += [0.0, 2.0, 0.0]  # the first frame: the model would have to extrapolate
    r = residuals(t, p, EXTENT)
    assert np.isnan(r[0])
    assert judge(t, p, EXTENT)[0] is None


def test_a_label_with_too_few_neighbours_in_its_window_gets_no_verdict():
    t = np.array([0.0, 10.0, 20.0, 30.0])  # one upload every 10 s: farther apart than the 4 s window
    p = np.array([[0, 0, 1.6], [4, 0, 1.6], [9, 3, 1.6], [12, 0, 1.6]], float)
    assert np.isnan(residuals(t, p, EXTENT)).all()


def test_the_verdict_does_not_depend_on_the_order_labels_are_given_in():
    t, p = _walk()
    p[7] += [0.3, 0.0, 0.0]
    order = np.random.default_rng(1).permutation(len(t))
    assert np.allclose(residuals(t[order], p[order], EXTENT), residuals(t, p, EXTENT)[order], equal_nan=True)


def test_reject_only_keeps_on_track_labels_and_gives_an_off_track_one_no_pose():
    t, p = _walk()
    p[12] += [0.0, 0.5, 0.0]
    accepted = np.ones(len(t), bool)
    accepted[5] = False  # refused by the frame gate: no neighbour, and not filled without completion
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    kinds, positions, _ = complete(t, p, quats, accepted, ~accepted, EXTENT, {"complete": False})
    assert kinds[12] is None and kinds[5] is None  # the caller rejects 12; 5 stays refused
    assert [k for i, k in enumerate(kinds) if i not in (5, 12)] == ["kept"] * (len(t) - 2)
    assert np.allclose(positions[accepted], p[accepted])  # nothing moved


def test_labels_whose_clock_ticks_in_whole_seconds_get_no_verdict():
    t, p = _walk()
    p[12] += [0.0, 0.5, 0.0]
    r = residuals(np.floor(t), p, EXTENT)  # a 2 Hz client stamping whole seconds: pairs share a time
    assert np.isnan(r).all()  # the frames cannot be ordered, so nothing is judged (and nothing right lost)


def test_a_label_without_a_finite_position_is_neither_judged_nor_a_neighbour():
    t, p = _walk()
    p[12] = np.nan
    r = residuals(t, p, EXTENT)
    assert np.isnan(r[12]) and np.isfinite(np.delete(r, 12)[2:-2]).all()
    assert (np.delete(r, 12)[2:-2] < LIMIT).all()


def test_only_the_targets_are_judged_and_the_others_serve_as_neighbours():
    t, p = _walk()
    p[12] += [0.0, 0.5, 0.0]
    r = residuals(t, p, EXTENT, targets=np.array([12, 13]))
    assert r[12] > LIMIT and r[13] < LIMIT
    assert np.isnan(np.delete(r, [12, 13])).all()


def _quats(n: int) -> np.ndarray:
    """wxyz: a slow turn about z, 1 degree per frame."""
    yaw = np.radians(np.arange(n) * 1.0)
    return np.stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)], 1)


def test_complete_fills_a_rejected_frame_and_corrects_an_off_track_label_from_the_path():

    t, p = _walk()
    truth, q = p.copy(), _quats(len(t))
    accepted = np.ones(len(t), bool)
    accepted[8] = False  # the frame gate found no pose
    p[14] += [0.0, 0.6, 0.0]  # a confident near miss
    kinds, p_out, q_out = complete(t, p, q, accepted, ~accepted, EXTENT)
    assert kinds[8] == "filled" and kinds[14] == "corrected"
    assert kinds.count("kept") == len(t) - 2 and np.array_equal(p_out[0], p[0])
    for i in (8, 14):
        assert np.linalg.norm(p_out[i] - truth[i]) < 0.06  # back on the path (labels are 2 cm noisy)
        assert abs(np.dot(q_out[i], q[i])) > np.cos(np.radians(0.25) / 2)  # within a quarter degree


def test_complete_leaves_a_frame_unlabelled_when_the_path_has_a_gap_around_it_or_it_is_blank():

    t, p = _walk(40)
    accepted = np.ones(len(t), bool)
    accepted[10:18] = False  # 4.5 s between the on-track labels around these frames: over max_gap_s
    accepted[30] = False
    fillable = ~accepted
    fillable[30] = False  # blank (too_few_features): no pose for it
    kinds, _, _ = complete(t, p, _quats(len(t)), accepted, fillable, EXTENT)
    assert kinds[10:18] == [None] * 8 and kinds[30] is None
    assert kinds[9] == "kept" and kinds[18] == "kept"


def test_complete_fills_and_corrects_nothing_when_the_clock_ticks_in_whole_seconds():

    t, p = _walk()
    accepted = np.ones(len(t), bool)
    accepted[8] = False
    p[14] += [0.0, 0.6, 0.0]
    kinds, p_out, _ = complete(np.floor(t), p, _quats(len(t)), accepted, ~accepted, EXTENT)
    assert kinds[8] is None  # not filled: its time is shared, so where it was is unknown
    assert "corrected" not in kinds and "filled" not in kinds and np.array_equal(p_out[14], p[14])


def test_complete_interpolates_rotations_given_with_either_sign():

    t, p = _walk()
    q = _quats(len(t))
    q[::2] *= -1  # the same rotations, every other one written as -q
    accepted = np.ones(len(t), bool)
    accepted[9] = False
    kinds, _, q_out = complete(t, p, q, accepted, ~accepted, EXTENT)
    assert kinds[9] == "filled"
    assert abs(np.dot(q_out[9], _quats(len(t))[9])) > np.cos(np.radians(0.25) / 2)
