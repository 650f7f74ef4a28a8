"""`condo bench condo` end to end on the smoke preset: the JSON the issue specifies, from real stages.

The ground-truth teacher keeps labelling instant; twenty iterations of batch 8 keep training cheap (the
budget rule's iteration counts do not depend on the batch: b is measured in samples). The run
(with the optional Re-train with teacher labels) is shared by this module's tests, one property each.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from condo.cli import app
from shared.checkpoint import read_manifest

REPO = Path(__file__).resolve().parents[2]
ERRORS = {"median_m", "median_deg", "mean_m", "mean_deg"}
BATCH, CAP = 8, 20  # batch and Train-only iteration cap of every run here


@pytest.fixture(scope="module")
def bench_run(smoke_dataset, tmp_path_factory):
    work = tmp_path_factory.mktemp("bench")
    args = ["bench", "condo", "--data", str(smoke_dataset), "--teacher", "gt", "--max-iters", str(CAP),
            "--batch-size", str(BATCH), "--sweep", "replay", "--retrain-teacher", "--work", str(work), "--json"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout), work, args, result.stderr


def test_result_has_the_three_methods_on_train_and_inference_scans(bench_run):
    result, _, _, _ = bench_run
    for method in ("train_only", "condo", "retrain_gt", "retrain_teacher"):
        assert set(result[method]) == {"train", "inference"}
        assert all(set(result[method][role]) == ERRORS for role in ("train", "inference"))
    assert set(result["iterations"]) >= {"condo", "retrain_gt", "retrain_teacher"}


def test_each_reveal_gets_one_round_of_the_budgeted_iterations(bench_run, smoke_dataset):
    from server.data.scans import load_dataset, split

    result, work, _, _ = bench_run
    rounds = result["rounds"][1:]
    parts = split(load_dataset(smoke_dataset), None, 0)
    # N is every image the scan revealed (the teacher's rejections too), not only the accepted labels
    assert [(r["scan"], r["num_new"]) for r in rounds] == [(s, len(parts.revealed_of(s)))
                                                           for s in result["teacher_accepted"]]
    assert [r["num_labels"] for r in rounds] == list(result["teacher_accepted"].values())
    (train_only,) = work.glob("*/posenet-small-cap*/train_only")
    batch = read_manifest(train_only)["batch_size"]  # a round keeps its parent's batch size
    for r in rounds:
        assert r["iterations"] == math.ceil(r["num_new"] * result["budget_b"] / batch)
    assert result["iterations"]["condo"] == sum(r["iterations"] for r in rounds)


def test_label_quality_is_measured_against_ground_truth(bench_run):
    labels = bench_run[0]["teacher_labels"]
    assert labels["accepted_rate"] == 1.0 and labels["wrong_accepted_rate"] == 0.0
    assert labels["median_m"] == pytest.approx(0.0, abs=1e-6)
    scans = labels["scans"]  # and per inference scan, whose counts add up to the pooled one
    assert set(scans) == set(bench_run[0]["teacher_accepted"]) and sum(v["n"] for v in scans.values()) == labels["n"]


def test_label_quality_reports_the_track_check_beside_the_frame_gate(bench_run):
    labels = bench_run[0]["teacher_labels"]
    track = labels["track"]  # the same frames, judged again: the check can only reject
    assert set(track["scans"]) == set(labels["scans"]) == set(labels["track_complete"]["scans"])
    for scan, frame_gate in labels["scans"].items():
        assert track["scans"][scan]["n"] == labels["track_complete"]["scans"][scan]["n"] == frame_gate["n"]
        assert track["scans"][scan]["accepted_rate"] <= frame_gate["accepted_rate"]


def test_with_track_the_rounds_learn_from_the_labels_the_track_completes(smoke_dataset, tmp_path):
    import numpy as np

    from bench.condo import Bench
    from bench.condo_labels import track_rows

    def bench(track: bool) -> Bench:
        return Bench(smoke_dataset, tmp_path, "posenet", 0, {"max_iters": CAP, "backbone": "small"}, quiet=True,
                     track=track)

    cache = tmp_path / "labels-gt.json"
    bench(False).teacher_rows("gt")  # ground-truth labels, cached; then a near miss and a refused frame
    rows = json.loads(cache.read_text())
    scan = sorted(rows)[0]
    near_miss, refused = rows[scan][20], rows[scan][30]
    near_miss["t"] = (np.array(near_miss["t"]) + [0.0, 0.5, 0.0]).tolist()
    refused.update(accepted=False, reason="too_few_inliers: 9")
    cache.write_text(json.dumps(rows))
    plain, tracked = bench(False), bench(True)
    done = {r["frame"]: r for r in track_rows(tracked, "gt")[scan]}
    assert done[near_miss["frame"]]["track"] == "corrected" and done[refused["frame"]]["track"] == "filled"
    assert not done[near_miss["frame"]]["wrong"] and not done[refused["frame"]]["wrong"]  # back on the path
    learnt = [s.pose.t.tolist() for s in tracked.teacher_labels("gt")[scan]]
    assert learnt == [r["t"] for r in done.values() if r["accepted"]]  # what --track's rounds learn from
    assert len(learnt) == len(plain.teacher_labels("gt")[scan]) + 1  # the refused frame joins them
    assert (plain.label_key("gt"), tracked.label_key("gt")) == ("gt", "gt-track")


def test_replay_sweep_reports_every_fraction_and_the_full_buffer_is_the_main_run(bench_run):
    result, _, _, _ = bench_run
    assert list(result["replay_sweep"]) == ["0.1", "0.25", "0.5", "1"]
    assert result["replay_sweep"]["1"] == result["condo"]
    assert result["replay_sweep"]["0.1"] != result["condo"]  # a smaller buffer is a different run


def test_progress_goes_to_stderr_also_with_json(bench_run):
    _, _, _, stderr = bench_run
    assert "Train-only posenet" in stderr and "ConDo condo-gt round 1" in stderr


def test_plots_are_written(bench_run):
    result, _, _, _ = bench_run
    assert all(Path(p).stat().st_size > 0 and p.endswith(".png") for p in result["plots"])


def test_a_rerun_reads_every_stage_from_the_cache(bench_run):
    result, work, args, _ = bench_run
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0, again.output
    rerun = json.loads(again.stdout)
    assert rerun["condo"] == result["condo"] and rerun["replay_sweep"] == result["replay_sweep"]
    assert "train_only" not in rerun["seconds"] and "condo-gt" not in rerun["seconds"]  # nothing trained again


def test_a_different_iteration_cap_or_backbone_gets_its_own_model_stages(smoke_dataset, tmp_path):
    from bench.condo import Bench

    def models(**conf):
        return Bench(smoke_dataset, tmp_path, "posenet", 0, {"max_iters": CAP, "backbone": "small", **conf},
                     quiet=True).models

    assert len({models(), models(max_iters=80), models(backbone="lite0"), models(batch_size=8)}) == 4
    assert models().parent == tmp_path  # the map and the labels, one level up, stay shared


def test_the_map_teachers_features_name_their_caches_apart_and_sift_keeps_the_old_names(smoke_dataset, tmp_path):
    from bench.condo import Bench

    def key(teacher, features):
        return Bench(smoke_dataset, tmp_path, "posenet", 0, {"max_iters": CAP, "backbone": "small"},
                     quiet=True, teacher_features=features).teacher_key(teacher)

    assert [key("hloc", "sift"), key("gt", "xfeat+sift")] == ["hloc", "gt"]
    assert [key("hloc", "xfeat+sift"), key("retrieval", "xfeat")] == ["hloc-xfeat+sift", "retrieval-xfeat"]
    with pytest.raises(ValueError, match="unknown features"):
        key("hloc", "surf")


def test_early_stopping_never_ends_train_only_before_its_learning_rate_has_annealed(smoke_dataset, tmp_path):
    from bench.condo import Bench
    from server.training.trainer import lr_at

    # validating every iteration with patience 1, early stopping alone would end it at the first dip
    bench = Bench(smoke_dataset, tmp_path, "posenet", 0, {"max_iters": 60, "backbone": "small", "batch_size": BATCH,
                                                          "eval_every": 1, "patience": 1, "warmup_iters": 5},
                  quiet=True)
    manifest = read_manifest(bench.train_only())
    floor = manifest["train_conf"]["min_iters"]
    assert lr_at(floor, 60, 1.0, 5) <= 0.2 < lr_at(floor - 1, 60, 1.0, 5)  # the first annealed iteration
    assert manifest["iterations_run"] >= floor > 30


@pytest.mark.parametrize("total, warmup, fraction", [(6000, 50, 0.2), (13334, 50, 0.2), (60, 5, 0.5), (100, 0, 0.05)])
def test_annealed_at_is_the_first_iteration_at_or_below_the_fraction(total, warmup, fraction):
    from server.training.trainer import annealed_at, lr_at

    k = annealed_at(total, warmup, fraction)
    assert lr_at(k, total, 1.0, warmup) <= fraction + 1e-12 < lr_at(k - 1, total, 1.0, warmup)


@pytest.mark.parametrize("min_iters, run, early_stop, floor_now, reused", [
    (4450, 5400, True, 4450, True),    # trained under today's floor
    (3000, 5400, True, 4450, True),    # an older floor, but it ran past today's: the same run
    (6133, 7400, True, 9078, False),   # stopped before today's floor: another run
    (9078, 9800, True, 4450, False),   # a higher older floor: today's rule might have stopped it sooner
    (6133, 569, False, 9078, True)])   # no early stopping (the budget sweep's equal-iteration Re-train): its cap
def test_which_cached_from_scratch_models_today_s_floor_reuses(min_iters, run, early_stop, floor_now, reused):
    from bench.condo_compute import reusable

    manifest = {"iterations_run": run, "train_conf": {"min_iters": min_iters, "early_stop": early_stop}}
    assert reusable(manifest, floor_now) is reused


def test_a_model_cached_under_an_older_floor_is_reused_only_where_it_ran_past_todays(smoke_dataset, tmp_path):
    from bench.condo import Bench
    from server.training.train import train_model

    conf = {"max_iters": 60, "backbone": "small", "batch_size": BATCH, "eval_every": 1, "warmup_iters": 5}
    bench = Bench(smoke_dataset, tmp_path, "posenet", 0, {**conf, "patience": 1}, quiet=True)
    out = bench.models / "train_only"
    # under an older floor of 0, patience 1 stops it at its first validation dip, before today's floor
    train_model(bench.dataset, "posenet", out, {**bench.train_conf, "min_iters": 0, "scene": bench.scenes()[0]})
    older = read_manifest(out)
    assert older["iterations_run"] < 40  # what makes it a different run from today's rule
    manifest = read_manifest(bench.train_only())
    assert manifest["train_conf"]["min_iters"] > older["iterations_run"] and manifest["iterations_run"] >= 40
    assert read_manifest(out.with_name("train_only.floor0")) == older  # kept for the record, not reused

    # the same older floor with a patience that never stops it: it ran past today's floor, so it is reused
    bench = Bench(smoke_dataset, tmp_path / "b", "posenet", 0, {**conf, "patience": 1000}, quiet=True)
    out = bench.models / "train_only"
    train_model(bench.dataset, "posenet", out, {**bench.train_conf, "min_iters": 0, "scene": bench.scenes()[0]})
    older = read_manifest(out)
    assert read_manifest(bench.train_only()) == older and not out.with_name("train_only.floor0").exists()


def test_early_stopping_ends_a_retrain_neither_before_train_only_converged_nor_before_half_its_cap(
        bench_run, smoke_dataset):
    from bench.condo import Bench, setting_dir

    _, work, _, _ = bench_run
    bench = Bench(smoke_dataset, setting_dir(work, smoke_dataset.name, 0), "posenet", 0,
                  {"max_iters": CAP, "backbone": "small", "batch_size": BATCH}, quiet=True)
    floor = read_manifest(bench.train_only())["iterations"]
    # validating every iteration with patience 1, early stopping alone would end it at the first dip
    run = bench.retrain("retrain-floor", bench.labelled(), {"max_iters": 60, "eval_every": 1, "patience": 1})
    # and not before its learning rate has annealed (warm-up 50 of a 60 cap: 58)
    assert read_manifest(run)["iterations_run"] >= max(floor, 58) and floor > 1


def test_every_round_reports_the_pooled_errors_after_it(bench_run, smoke_dataset):
    result, work, _, _ = bench_run
    for r in result["rounds"]:
        assert all(set(r[role]) == ERRORS for role in ("train", "inference"))
    assert result["rounds"][0]["inference"] == result["train_only"]["inference"]
    assert result["rounds"][-1]["inference"] == result["condo"]["inference"]
    # the same numbers as `condo eval` of each round's checkpoint (docs/results.md quotes them as such)
    (models,) = work.glob("*/posenet-small-cap*")
    checkpoints = [models / "train_only"] + [models / "condo-gt" / f"round-{r['round']}" for r in result["rounds"][1:]]
    for r, ckpt in zip(result["rounds"], checkpoints, strict=True):
        evaluated = CliRunner().invoke(app, ["eval", str(ckpt), str(smoke_dataset), "--json"])
        assert evaluated.exit_code == 0, evaluated.output
        pooled = json.loads(evaluated.stdout)
        for role in ("train", "inference"):
            assert r[role] == pytest.approx({k: pooled[role][k] for k in ERRORS})


def test_every_from_scratch_model_carries_a_converged_flag_by_its_best_checkpoint(bench_run):
    result, _, _, _ = bench_run
    it = result["iterations"]
    assert set(result["converged"]) == {"train_only", "retrain_gt", "retrain_teacher"}
    for name, flag in result["converged"].items():
        assert flag == (it["best"][name] < 0.9 * it["cap"][name])
    assert result["converged"]["train_only"] is False  # 20 iterations: its best is at (or near) the cap


def test_every_from_scratch_model_reports_the_learning_rate_at_its_best_checkpoint(bench_run):
    from server.training.trainer import lr_at

    result, work, _, _ = bench_run
    for name in ("train_only", "retrain_gt", "retrain_teacher"):
        manifest = read_manifest(next(work.glob(f"*/*/{name}*/manifest.json")).parent)
        conf = manifest["train_conf"]
        expected = lr_at(manifest["iterations"], conf["max_iters"], conf["lr"], conf["warmup_iters"]) / conf["lr"]
        assert result["lr_at_best"][name] == pytest.approx(expected, abs=1e-3) and 0.05 <= expected <= 1
    # independently of the schedule's code: Train-only's 20 iterations end inside the 50-iteration linear warm-up
    best = result["iterations"]["best"]["train_only"]
    assert result["lr_at_best"]["train_only"] == pytest.approx((best + 1) / 50, abs=1e-3)


def test_retrain_with_gt_is_capped_by_the_budget_rule_on_s_and_delta(bench_run, smoke_dataset):
    from bench.condo import Bench, setting_dir

    result, work, _, _ = bench_run
    bench = Bench(smoke_dataset, setting_dir(work, smoke_dataset.name, 0), "posenet", 0,
                  {"max_iters": CAP, "backbone": "small", "batch_size": BATCH}, quiet=True)
    train_set, _ = bench.retrain_sets(bench.ground_truth_after())
    assert len(train_set) > len(bench.labelled())  # S ∪ Δ, Δ's validation chunks held back
    rule = math.ceil(result["budget_b"] * len(train_set) / BATCH)
    assert result["iterations"]["cap"]["retrain_gt"] == max(rule, result["iterations"]["best"]["train_only"])
    assert result["iterations"]["cap"]["retrain_gt"] > result["iterations"]["cap"]["train_only"]


def test_compute_sets_condo_s_rounds_beside_a_converged_retrain_after_every_reveal(bench_run):
    result, _, _, _ = bench_run
    compute, rounds = result["compute"], result["rounds"][1:]
    assert [r["condo"] for r in compute["rounds"]] == [r["iterations"] for r in rounds]
    assert compute["rounds"][-1]["retrain"] == result["iterations"]["cap"]["retrain_gt"]  # after the last reveal
    assert result["iterations"]["total"] == {"condo": result["iterations"]["condo"],
                                             "retrain_iterated": sum(r["retrain"] for r in compute["rounds"])}
    assert compute["ratio"] == round(compute["retrain_iterated"] / compute["condo"], 2)
    assert compute["retrain_iterations_from"] == "the budget rule"


def test_seeds_run_the_main_table_per_seed_and_report_mean_and_spread(bench_run, smoke_dataset):
    _, work, _, _ = bench_run  # seed 0 comes from the shared run's cache
    args = ["bench", "condo", "--data", str(smoke_dataset), "--teacher", "gt", "--max-iters", str(CAP),
            "--batch-size", str(BATCH), "--seeds", "0,1", "--work", str(work), "--json"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert out["seeds"] == [0, 1] and [r["seed"] for r in out["runs"]] == [0, 1]
    first, second = (r["condo"]["inference"]["median_m"] for r in out["runs"])
    assert first != second  # another split and training: another run
    assert out["mean"]["condo"]["inference"]["median_m"] == pytest.approx((first + second) / 2)
    assert out["std"]["condo"]["inference"]["median_m"] == pytest.approx(abs(first - second) / 2)
    table = CliRunner().invoke(app, args[:-1])  # the same, read from the cache, as a table
    assert table.exit_code == 0 and "mean ± std over seeds 0, 1" in table.output


@pytest.mark.parametrize("args, message", [(["--seeds", "0,x"], "expected integers"),
                                           (["--seeds", "1,1"], "distinct")])
def test_bad_seeds_exit_2_with_a_message(tmp_path, args, message):
    result = CliRunner().invoke(app, ["bench", "condo", "--work", str(tmp_path), *args])
    assert result.exit_code == 2 and message in result.output


def test_a_stage_alone_builds_what_it_needs_and_no_more(smoke_dataset, tmp_path):
    args = ["bench", "condo", "--data", str(smoke_dataset), "--teacher", "gt", "--max-iters", str(CAP),
            "--batch-size", str(BATCH), "--work", str(tmp_path), "--json"]
    result = CliRunner().invoke(app, [*args, "--stage", "retrain_gt"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    models = Path(out["checkpoint"]).parent
    assert out["stage"] == "retrain_gt" and read_manifest(Path(out["checkpoint"]))["iterations"] == out["iterations"]
    assert sorted(p.name for p in models.iterdir() if p.is_dir()) == ["retrain_gt", "train_only"]  # no rounds
    assert set(out["seconds"]) == {"train_only", "retrain_gt", "total"}
    full = CliRunner().invoke(app, args)
    assert full.exit_code == 0, full.output
    seconds = json.loads(full.stdout)["seconds"]
    assert "condo-gt" in seconds and "retrain_gt" not in seconds and "train_only" not in seconds  # from the cache


def test_two_commands_on_one_work_dir_render_the_preset_and_build_a_stage_once(tmp_path):
    # two real processes asking for the same missing render and stage at once: one renders and trains, the
    # other waits for its locks
    args = [sys.executable, "-m", "condo.cli", "bench", "condo", "--preset", "smoke", "--teacher", "gt",
            "--max-iters", "60", "--batch-size", str(BATCH), "--work", str(tmp_path), "--stage", "train_only",
            "--json"]
    procs = [subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err[-2000:] for _, err in outs]
    results = [json.loads(out) for out, _ in outs]
    assert results[0]["checkpoint"] == results[1]["checkpoint"]
    assert sum("train_only" in r["seconds"] for r in results) == 1  # trained by exactly one of them
    assert sum("synth smoke" in err for _, err in outs) == 1  # rendered by exactly one of them


@pytest.mark.parametrize("args, message", [(["--stage", "rounds"], "unknown stage"),
                                           (["--stage", "condo", "--sweep", "budget"], "without --stage")])
def test_bad_stage_options_exit_2_with_a_message(tmp_path, args, message):
    result = CliRunner().invoke(app, ["bench", "condo", "--work", str(tmp_path), *args])
    assert result.exit_code == 2 and message in result.output


def test_a_render_of_an_older_preset_is_refused_not_reused(smoke_dataset, tmp_path):
    # the render cache is keyed by preset name and seed; one whose scans have other frame counts than the
    # preset now renders came from an older preset, and a table built on it would be silently wrong
    cached = tmp_path / "data" / "smoke-seed0"
    cached.mkdir(parents=True)
    manifest = json.loads((smoke_dataset / "condo.json").read_text())
    manifest["scans"][0]["num_frames"] += 1
    (cached / "condo.json").write_text(json.dumps(manifest))
    result = CliRunner().invoke(app, ["bench", "condo", "--preset", "smoke", "--work", str(tmp_path),
                                      "--stage", "train_only"])
    assert result.exit_code == 2 and "older 'smoke' preset" in result.output


def test_stages_built_on_another_version_of_the_dataset_are_refused_not_reused(smoke_dataset, tmp_path):
    import shutil

    data, work = tmp_path / "smoke", tmp_path / "work"
    shutil.copytree(smoke_dataset, data)
    args = ["bench", "condo", "--data", str(data), "--teacher", "gt", "--max-iters", str(CAP),
            "--batch-size", str(BATCH), "--work", str(work), "--stage", "labels", "--json"]
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output
    assert CliRunner().invoke(app, args).exit_code == 0  # the same dataset again: its stages are reused
    manifest = json.loads((data / "condo.json").read_text())
    manifest["scans"][0]["description"] += ", rendered again"  # as a changed preset renders it
    (data / "condo.json").write_text(json.dumps(manifest))
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 2 and "another version" in again.output


def test_the_condo_stage_alone_reports_each_rounds_errors_as_the_full_table_does(bench_run):
    result, work, args, _ = bench_run
    stage_args = [a for a in args if a not in ("--sweep", "replay", "--retrain-teacher")] + ["--stage", "condo"]
    out = CliRunner().invoke(app, stage_args)  # every round from the cache
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout)["rounds"] == result["rounds"]


def test_labels_made_by_another_teacher_conf_are_refused_not_reused(smoke_dataset, tmp_path, monkeypatch):
    from server.teacher.teachers import NoisyGroundTruthTeacher

    args = ["bench", "condo", "--data", str(smoke_dataset), "--teacher", "noisy-gt", "--max-iters", str(CAP),
            "--batch-size", str(BATCH), "--work", str(tmp_path), "--stage", "labels", "--json"]
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output
    [record] = tmp_path.rglob("labels-noisy-gt.teacher.json")
    assert json.loads(record.read_text())["teacher"] == "noisy-gt"
    assert CliRunner().invoke(app, args).exit_code == 0  # the same teacher again: its labels are reused
    monkeypatch.setitem(NoisyGroundTruthTeacher.default_conf, "seed", 1)  # as a changed default would
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 2 and "another teacher conf" in again.output
    record.unlink()  # labels from before the record adopt the teacher they are used with next
    assert CliRunner().invoke(app, args).exit_code == 0 and record.is_file()


def test_a_label_record_is_compared_per_scene_so_one_head_reads_the_labels_of_several(tmp_path, monkeypatch):
    """posetransformer labels every scene of pose-change, posenet only the first: posenet reads them; a
    scene whose teacher conf changed is refused."""
    import typer

    from bench import condo_labels
    from server.teacher.teachers import NoisyGroundTruthTeacher

    class Setting:  # what `claim_labels` reads of a `Bench`
        def __init__(self, scenes):
            self._scenes = scenes

        def scenes(self):
            return self._scenes

        def map_path(self, scene):
            return tmp_path / f"map-{scene}.npz"

        def label_key(self, teacher):
            return teacher

    cache = tmp_path / "labels-noisy-gt.json"
    condo_labels.claim_labels(Setting(["block", "room"]), "noisy-gt", cache, fresh=True)
    condo_labels.claim_labels(Setting(["block"]), "noisy-gt", cache, fresh=False)
    recorded = json.loads(cache.with_suffix(".teacher.json").read_text())["scenes"]
    assert set(recorded) == {"block", "room"}
    monkeypatch.setitem(NoisyGroundTruthTeacher.default_conf, "seed", 1)  # (sigma_m: the bench overrides it)
    with pytest.raises(typer.Exit) as exit_:
        condo_labels.claim_labels(Setting(["block"]), "noisy-gt", cache, fresh=False)
    assert exit_.value.exit_code == 2
