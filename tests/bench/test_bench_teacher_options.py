"""`condo bench teacher --conf / --map-conf / --start / --gate` (issue 15): overrides are JSON objects, the
first frame is not negative; anything else exits 2 with a message before a map is built or a query is run."""

import pytest
from typer.testing import CliRunner

from condo.cli import app


@pytest.mark.parametrize("args, message", [
    (["--conf", "{features: 1024}"], "--conf: not JSON"),
    (["--conf", "[1, 2]"], "--conf: expected a JSON object"),
    (["--map-conf", "512"], "--map-conf: expected a JSON object"),
    (["--start", "-1"], "--start must be at least 0"),
    (["--gate", '{"min_inliers": 30}'], "--gate is read only with --calibrate"),
])
def test_bad_overrides_exit_2_with_a_message(smoke_dataset, args, message):
    before = sorted(p.name for p in smoke_dataset.iterdir())
    result = CliRunner().invoke(app, ["bench", "teacher", "--data", str(smoke_dataset), "--features", "sift",
                                      "--every", "8", *args])
    assert result.exit_code == 2 and message in result.output
    assert sorted(p.name for p in smoke_dataset.iterdir()) == before  # no map built, nothing cached


def test_map_overrides_name_their_own_map_file():
    from bench.teacher import digest_tag
    from server.teacher.mapping import preset_conf

    assert digest_tag({}) == ""
    assert digest_tag({"features": {"max_keypoints": 2048}}) != digest_tag({"features": {"max_keypoints": 1024}})
    conf = preset_conf("xfeat+sift", {"features": {"max_keypoints": 2048}})
    assert conf["features"] == {"extractor": "xfeat", "max_keypoints": 2048}
    assert conf["refine_features"] == "sift" and conf["matching"]["min_similarity"] == 0.82
