"""Both learned-feature maps (`xfeat`, `xfeat+sift`): images of other places and noise are still refused, and
results are deterministic."""

from __future__ import annotations

import numpy as np
import pytest
from test_hloc import _other_block_image, _room_image, read

from server.teacher import load_teacher


@pytest.fixture(params=["xfeat_map", "combined_map"])
def learned_map(request):
    return request.getfixturevalue(request.param)


@pytest.mark.parametrize("make_image", [
    lambda: np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8),
    _room_image,
    _other_block_image,
], ids=["random-noise", "indoor-room", "other-city-block"])
def test_images_of_other_places_are_rejected(learned_map, smoke, make_image):
    result = load_teacher("hloc", map_path=learned_map).label(make_image(), smoke.intrinsics)
    assert not result.accepted and result.pose is None and result.reason is not None


def test_results_are_deterministic(learned_map, smoke, night):
    image = read(night[1])
    first = load_teacher("hloc", map_path=learned_map).label(image, smoke.intrinsics)
    second = load_teacher("hloc", map_path=learned_map).label(image, smoke.intrinsics)
    assert first.accepted and second.accepted
    assert np.array_equal(first.pose.to_vector(), second.pose.to_vector())
    assert first.covariance == second.covariance
