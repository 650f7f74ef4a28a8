import math
import shutil
from pathlib import Path

import numpy as np
import torch
from scipy import stats

from server.data.scans import load_dataset, split
from server.training.evaluate import evaluate_model
from server.training.rounds import round_iterations, run_round, uniform_batches
from server.training.samples import Sample, samples_from_frames, trained_scans
from shared.checkpoint import load_checkpoint, read_manifest
from shared.models.apr import build_model


def test_iterations_follow_the_budget_rule():
    assert round_iterations(num_new=100, budget_b=40.0, batch_size=32) == math.ceil(100 * 40 / 32)
    assert round_iterations(num_new=100, budget_b=40.0, batch_size=32, multiplier=1 / 8) == math.ceil(500 / 32)
    assert round_iterations(num_new=1, budget_b=0.01, batch_size=32) == 1
    assert round_iterations(num_new=0, budget_b=40.0, batch_size=32) == 0


def test_batches_sample_labelled_and_teacher_pools_uniformly():
    """Each item of S ∪ Δ is drawn equally often, so a pool's share of a batch is its share of the data."""
    n = 50
    counts = np.bincount(np.concatenate(list(uniform_batches(n, 16, 2000, seed=3))), minlength=n)
    _, p = stats.chisquare(counts)
    assert p > 0.001
    labelled_share = counts[:10].sum() / counts.sum()  # 10 of 50 items are "labelled"
    assert abs(labelled_share - 0.2) < 0.02


def test_round_runs_the_budgeted_iterations_and_records_its_parent(smoke_dataset, smoke_checkpoint, tmp_path):
    dataset = load_dataset(smoke_dataset)
    labelled = samples_from_frames(split(dataset).learnable)
    parent = read_manifest(smoke_checkpoint)
    result = run_round(smoke_checkpoint, labelled, [], num_new=8, out_dir=tmp_path / "v2",
                       conf={"onnx": False})
    assert result["iterations"] == round_iterations(8, parent["budget_b"], parent["batch_size"])
    manifest = read_manifest(tmp_path / "v2")
    assert manifest["parent_sha256"] == parent["weights_sha256"]
    assert manifest["budget_b"] == parent["budget_b"]
    assert not (tmp_path / "v2.partial").exists()


def test_a_round_adds_the_scans_of_its_samples_to_its_parents_trained_scans(smoke_dataset, smoke_checkpoint,
                                                                            tmp_path):
    dataset = load_dataset(smoke_dataset)
    parts = split(dataset)
    inference = dataset.by_role("inference")[0]
    pool = samples_from_frames(parts.revealed_of(inference.name), source="teacher")[:4]
    run_round(smoke_checkpoint, samples_from_frames(parts.train), pool, num_new=1, out_dir=tmp_path / "v2",
              conf={"onnx": False})
    parent = read_manifest(smoke_checkpoint)["trained_scans"]
    assert read_manifest(tmp_path / "v2")["trained_scans"] == sorted({*parent, f"{inference.scene}/{inference.name}"})


def test_trained_scans_are_unknown_after_an_upload_or_below_a_parent_that_does_not_record_them():
    frame = Sample(Path("seq-04/frame-000000.color.png"), None, "block", "teacher", "seq-04")
    upload = Sample(Path("blobs/ab/cd.jpg"), None, "block", "teacher")  # an upload: it may be a frame of any scan
    assert trained_scans([frame]) == ["block/seq-04"]
    assert trained_scans([frame], {"trained_scans": ["block/seq-01"]}) == ["block/seq-01", "block/seq-04"]
    assert trained_scans([frame, upload]) is None
    assert trained_scans([frame], {"weights_sha256": "..."}) is None  # a manifest from before the field


def test_a_round_with_ground_truth_labels_lowers_the_error_on_the_revealed_scan(smoke_dataset, smoke_checkpoint,
                                                                                 tmp_path):
    """The gt teacher (ground truth as teacher labels) isolates the round from label noise: after one round
    the model knows the revealed images it was given."""
    dataset = load_dataset(smoke_dataset)
    labelled = samples_from_frames(split(dataset).learnable)
    revealed = split(dataset).revealed_of(dataset.by_role("inference")[0].name)
    pool = samples_from_frames(revealed, source="teacher")
    model, manifest = load_checkpoint(smoke_checkpoint)
    before = evaluate_model(model, revealed, manifest["preprocess"])
    run_round(smoke_checkpoint, labelled, pool, num_new=len(pool), out_dir=tmp_path / "v2",
              conf={"onnx": False, "budget_multiplier": 0.5})  # half the budget already shows it
    model2, _ = load_checkpoint(tmp_path / "v2")
    after = evaluate_model(model2, revealed, manifest["preprocess"])
    assert after["median_m"] < 0.8 * before["median_m"], (before, after)


def test_interrupted_round_is_rerun_to_the_same_result(smoke_dataset, smoke_checkpoint, tmp_path):
    dataset = load_dataset(smoke_dataset)
    labelled = samples_from_frames(split(dataset).learnable)[:40]
    out = tmp_path / "v2"
    (tmp_path / "v2.partial").mkdir()  # debris of a killed round
    (tmp_path / "v2.partial" / "weights.pt").write_bytes(b"half")
    a = run_round(smoke_checkpoint, labelled, [], 4, out, conf={"onnx": False})
    shutil.rmtree(out)
    b = run_round(smoke_checkpoint, labelled, [], 4, out, conf={"onnx": False})
    assert a["manifest"]["weights_sha256"] == b["manifest"]["weights_sha256"]


def test_adding_a_scene_leaves_the_other_heads_outputs_unchanged():
    torch.manual_seed(0)
    model = build_model("posetransformer", backbone="small", scenes=["a"], pretrained=False).eval()
    x = torch.randn(2, 3, 120, 160)
    with torch.no_grad():
        t0, q0 = model(x, "a")
        model.add_scene("b")
        t1, q1 = model(x, "a")
        tb, _ = model(x, "b")
        mixed_t, _ = model(x, ["a", "b"])
    assert torch.equal(t0, t1) and torch.equal(q0, q1)
    assert torch.allclose(mixed_t[0], t0[0]) and torch.allclose(mixed_t[1], tb[1])
    assert model.scenes == ["a", "b"]
