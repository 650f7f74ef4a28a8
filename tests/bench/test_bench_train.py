"""`condo bench train`: the product step (default backbone, fast step) timed against the reference
(``small`` with the reference eager step) in the same run; bad options exit 2 before any work."""

import json

import pytest
from typer.testing import CliRunner

from condo.cli import app


def test_bench_train_times_the_product_step_against_the_reference_in_one_run():
    result = CliRunner().invoke(app, ["bench", "train", "--archs", "posenet", "--threads", "1", "--batch", "4",
                                      "--blocks", "1", "--per-block", "1", "--json"])
    assert result.exit_code == 0, result.output
    r = json.loads(result.output)["posenet 1 thread(s)"]
    assert (r["reference"]["backbone"], r["reference"]["step"]) == ("small", "reference")
    assert (r["fast"]["backbone"], r["fast"]["step"]) == ("resnet-lean", "fast")
    assert r["reference"]["ms"] > 0 and r["fast"]["ms"] > 0
    assert r["speedup"] == pytest.approx(r["reference"]["ms"] / r["fast"]["ms"])
    assert r["reference"]["gflop_per_step"] > 0 and r["fast"]["gflop_per_step"] > 0


@pytest.mark.parametrize("args, message", [
    (["--backbone", "resnet50"], "unknown backbone"),
    (["--archs", "posenet,resnet"], "unknown arch"),
    (["--threads", "1,two"], "expected integers"),
    (["--threads", "0"], "at least 1"),
])
def test_bench_train_refuses_bad_options_with_exit_2(args, message):
    result = CliRunner().invoke(app, ["bench", "train", *args])
    assert result.exit_code == 2 and message in result.output
