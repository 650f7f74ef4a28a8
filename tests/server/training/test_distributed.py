"""Data-parallel rounds: 2 CPU processes (gloo on loopback) run the budgeted round of the 1-process one."""

import pytest

from server.data.scans import load_dataset, split
from server.training.evaluate import evaluate_model
from server.training.rounds import run_round
from server.training.samples import samples_from_frames
from shared.checkpoint import load_checkpoint, read_manifest

# Held-out tolerance: the two runs see the same global batches but different augmentation draws and per-rank
# BatchNorm statistics (8 images instead of 16), so the models differ; after the same iterations (a quarter
# of the budget) their held-out median may differ by 25 % plus 5 cm.
TOLERANCE, SLACK_M = 0.25, 0.05


def test_a_two_process_round_runs_the_same_iterations_to_a_comparable_model(smoke_dataset, smoke_checkpoint,
                                                                             tmp_path):
    dataset = load_dataset(smoke_dataset)
    parts = split(dataset)
    labelled = samples_from_frames(parts.learnable)
    revealed = parts.revealed_of(dataset.by_role("inference")[0].name)
    pool = samples_from_frames(revealed, source="teacher")
    conf = {"onnx": False, "budget_multiplier": 0.25}
    one = run_round(smoke_checkpoint, labelled, pool, len(pool), tmp_path / "one", {**conf, "processes": 1})
    two = run_round(smoke_checkpoint, labelled, pool, len(pool), tmp_path / "two", {**conf, "processes": 2})
    assert two["iterations"] == one["iterations"]
    manifest = read_manifest(tmp_path / "two")
    assert manifest["round"]["processes"] == 2
    assert manifest["batch_size"] == read_manifest(tmp_path / "one")["batch_size"]
    heldout = [f for scan in dataset.scans for f in parts.heldout_of(scan.name)]
    errors = {}
    for name in ("one", "two"):
        model, m = load_checkpoint(tmp_path / name)
        errors[name] = evaluate_model(model, heldout, m["preprocess"])["median_m"]
    print(f"\nheld-out median m after {one['iterations']} iterations: 1 process {errors['one']:.3f}, "
          f"2 processes {errors['two']:.3f}")  # docs/training.md quotes this line (pytest -s)
    assert errors["two"] <= errors["one"] * (1 + TOLERANCE) + SLACK_M, errors
    assert errors["one"] <= errors["two"] * (1 + TOLERANCE) + SLACK_M, errors


def test_a_batch_that_does_not_split_evenly_over_the_processes_is_refused(smoke_checkpoint, smoke_dataset, tmp_path):
    labelled = samples_from_frames(split(load_dataset(smoke_dataset)).learnable)
    with pytest.raises(ValueError, match="does not divide"):
        run_round(smoke_checkpoint, labelled, [], 4, tmp_path / "v2", {"onnx": False, "processes": 3})
