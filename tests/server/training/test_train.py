import json
import shutil

import numpy as np
import onnxruntime as ort
import torch

from server.data.scans import load_dataset, split
from server.training.evaluate import evaluate_dataset, evaluate_model
from shared.checkpoint import WEIGHTS, load_checkpoint, read_manifest
from shared.geometry import position_error
from shared.models.apr import InferenceModel
from shared.preprocess import preprocess


def test_short_training_beats_the_mean_pose_baseline_by_a_wide_margin(smoke_dataset, smoke_checkpoint):
    """On held-out chunks (8 consecutive frames of trajectory never seen), not on the frames it fitted."""
    dataset = load_dataset(smoke_dataset)
    learn = split(dataset).learnable
    held = split(dataset).heldout
    mean_centre = np.mean([f.pose.t for f in learn], axis=0)
    baseline = np.median(position_error(np.tile(mean_centre, (len(held), 1)), np.stack([f.pose.t for f in held])))
    model, manifest = load_checkpoint(smoke_checkpoint)
    trained = evaluate_model(model, held, manifest["preprocess"])
    assert trained["median_m"] < 0.6 * baseline, (trained, baseline)


def test_manifest_records_the_budget_from_the_iterations_to_converge(smoke_checkpoint):
    manifest = read_manifest(smoke_checkpoint)
    assert 0 < manifest["iterations"] <= manifest["iterations_run"] <= manifest["train_conf"]["max_iters"]
    assert manifest["budget_b"] == manifest["iterations"] * manifest["batch_size"] / manifest["num_labelled"]


def test_manifest_records_the_split_seed_it_trained_on(smoke_checkpoint):
    assert read_manifest(smoke_checkpoint)["split_seed"] == 0


def test_weights_load_as_a_plain_state_dict(smoke_checkpoint):
    state = torch.load(smoke_checkpoint / WEIGHTS, weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in state.values())


def test_onnx_export_matches_torch(smoke_dataset, smoke_checkpoint):
    model, manifest = load_checkpoint(smoke_checkpoint)
    frame = load_dataset(smoke_dataset).scans[0].frames[5]
    import cv2

    x = preprocess(cv2.imread(str(frame.image_path)), manifest["preprocess"])[None]
    session = ort.InferenceSession(str(smoke_checkpoint / "model.onnx"), providers=["CPUExecutionProvider"])
    t_onnx, q_onnx = session.run(None, {"image": x})
    with torch.no_grad():
        t, q = InferenceModel(model)(torch.from_numpy(x))
    assert np.abs(t_onnx - t.numpy()).max() < 1e-4 and np.abs(q_onnx - q.numpy()).max() < 1e-4


def test_evaluation_reports_training_and_inference_scans_separately(smoke_dataset, smoke_checkpoint):
    model, manifest = load_checkpoint(smoke_checkpoint)
    result = evaluate_dataset(model, load_dataset(smoke_dataset), manifest["preprocess"])
    assert set(result) == {"frames", "train", "inference", "scans"} and result["frames"] == "heldout"
    assert {s["role"] for s in result["scans"].values()} == {"train", "inference"}
    for key in ("median_m", "median_deg", "mean_m", "mean_deg"):
        assert np.isfinite(result["train"][key]) and np.isfinite(result["inference"][key])


def test_evaluation_over_all_frames_counts_every_frame_of_each_scan(smoke_dataset, smoke_checkpoint):
    model, manifest = load_checkpoint(smoke_checkpoint)
    dataset = load_dataset(smoke_dataset)
    held = evaluate_dataset(model, dataset, manifest["preprocess"])
    every = evaluate_dataset(model, dataset, manifest["preprocess"], frames="all")
    assert every["frames"] == "all"
    for scan in dataset.scans:
        assert every["scans"][scan.name]["n"] == len(scan.frames) > held["scans"][scan.name]["n"]


def test_a_model_records_the_scans_it_trained_on(smoke_dataset, smoke_checkpoint):
    dataset = load_dataset(smoke_dataset)
    first = dataset.scenes[0]
    assert read_manifest(smoke_checkpoint)["trained_scans"] == sorted(
        f"{first}/{s.name}" for s in dataset.by_role("train") if s.scene == first)


def test_eval_over_all_frames_leaves_out_the_scans_the_model_trained_on(smoke_dataset, smoke_checkpoint):
    from typer.testing import CliRunner

    from condo.cli import app

    result = CliRunner().invoke(app, ["eval", str(smoke_checkpoint), str(smoke_dataset), "--frames", "all",
                                      "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    dataset = load_dataset(smoke_dataset)
    trained = read_manifest(smoke_checkpoint)["trained_scans"]
    scene = dataset.scenes[0]
    assert [f"{scene}/{name}" for name in out["excluded"]] == trained
    assert not {f"{scene}/{name}" for name in out["scans"]} & set(trained)
    unseen = [s for s in dataset.scans if s.scene == scene and f"{scene}/{s.name}" not in trained]
    assert unseen and {s.name: out["scans"][s.name]["n"] for s in unseen} == {s.name: len(s.frames) for s in unseen}


def test_eval_over_all_frames_refuses_a_model_that_does_not_record_its_scans(smoke_checkpoint, smoke_dataset,
                                                                             tmp_path):
    from typer.testing import CliRunner

    from condo.cli import app

    old = tmp_path / "old"
    shutil.copytree(smoke_checkpoint, old)
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest["trained_scans"]
    (old / "manifest.json").write_text(json.dumps(manifest))
    result = CliRunner().invoke(app, ["eval", str(old), str(smoke_dataset), "--frames", "all"])
    assert result.exit_code == 2 and "does not record the scans it trained on" in result.output


def test_eval_refuses_an_unknown_frame_set_before_loading_anything(tmp_path):
    from typer.testing import CliRunner

    from condo.cli import app

    result = CliRunner().invoke(app, ["eval", str(tmp_path / "no-ckpt"), str(tmp_path), "--frames", "some"])
    assert result.exit_code == 2 and "--frames 'some'" in result.output
