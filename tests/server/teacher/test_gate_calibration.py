"""`condo bench teacher --calibrate` on the smoke preset (issue 15): every inference condition is held out once,
its evidence is cached per condition and reused, the PR curves are well formed, and the results repeat; and
a night frame of smoke is labelled by the default SIFT teacher, right, and rejected by no check."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_hloc import read
from typer.testing import CliRunner

from condo.cli import app
from server.teacher import label_quality, load_teacher
from shared.geometry import position_error, rotation_error_deg

EVERY = 8


def calibrate(smoke_dir, smoke_map, cache, *extra):
    result = CliRunner().invoke(app, ["bench", "teacher", "--data", str(smoke_dir), "--map", str(smoke_map),
                                      "--features", "sift", "--every", str(EVERY), "--negatives", "1",
                                      "--calibrate", "--cache", str(cache), "--json", *extra])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


@pytest.fixture(scope="module")
def report(smoke_dir, smoke_map, tmp_path_factory):
    return calibrate(smoke_dir, smoke_map, tmp_path_factory.mktemp("calibration"))


def test_every_inference_condition_is_held_out_once(report, smoke):
    scans = smoke.by_role("inference")
    conditions = [f"{s.name}: {s.description}" for s in scans]
    assert list(report["leave_one_condition_out"]) == conditions
    for scan, condition in zip(scans, conditions, strict=True):
        entry = report["leave_one_condition_out"][condition]
        assert set(entry["fitted"]) == set(label_quality.default_grid)
        assert entry["held_out"]["n"] == len(scan.frames[::EVERY])
        assert 0 <= entry["held_out"]["wrong"] <= entry["held_out"]["accepted"] <= entry["held_out"]["n"]
        assert entry["negatives"]["n"] == 3 and entry["negatives"]["accepted"] == 0
        itself = entry["fitted_on_itself"]
        assert itself["outcome"]["n"] == entry["held_out"]["n"] and set(itself["conf"]) == set(entry["fitted"])
    assert set(report["fitted_on_all"]["outcome"]) == {*conditions, "negatives"}


def test_pr_curves_are_well_formed_per_condition_and_score(report):
    for by_score in report["pr"].values():
        assert list(by_score) == ["inliers", "inlier_ratio", "-position_std_m", "-reprojection_px",
                                  "-candidate_spread_m", "-refine_shift_m", "-refine_position_std_m",
                                  "-refine_candidate_spread_m"]
        for curve in by_score.values():
            n = len(curve["thresholds"])
            assert len(curve["precision"]) == len(curve["recall"]) == n
            assert curve["thresholds"] == sorted(curve["thresholds"], reverse=True)  # loosest last
            assert curve["recall"] == sorted(curve["recall"])
            assert all(0.0 <= v <= 1.0 for v in curve["precision"] + curve["recall"])
            if curve["right"]:
                assert curve["recall"][-1] == 1.0 and 0.0 < curve["average_precision"] <= 1.0


def test_the_report_states_the_median_cpu_per_query_of_the_frames_it_recorded(report):
    files = [json.loads(p.read_text()) for p in Path(report["cache"]).glob("seq-*.json")]
    cached = {f["header"]["scan"]: f["rows"] for f in files}
    assert len(report["cpu_ms_per_query"]) == len(cached) > 0
    for condition, ms in report["cpu_ms_per_query"].items():
        rows = cached[condition.split(":")[0]]
        assert ms == pytest.approx(float(np.median([r["cpu_ms"] for r in rows]))) and ms > 0


def test_the_figure_is_written_and_the_evidence_cached_per_condition(report, smoke):
    cache = report["cache"]

    names = sorted(p.name for p in Path(cache).glob("*.json"))
    assert names == sorted([f"{s.name}.json" for s in smoke.by_role("inference")] + ["negatives-1.json"])
    assert Path(report["plot"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_second_run_reads_the_cache_and_a_refresh_repeats_the_evidence(report, smoke_dir, smoke_map):
    cache = Path(report["cache"])
    before = {p.name: (p.stat().st_mtime_ns, json.loads(p.read_text())) for p in cache.glob("*.json")}
    again = calibrate(smoke_dir, smoke_map, cache)
    assert again == report
    assert {p.name: p.stat().st_mtime_ns for p in cache.glob("*.json")} == {k: v[0] for k, v in before.items()}
    refreshed = calibrate(smoke_dir, smoke_map, cache, "--refresh")
    timing = {"cpu_ms", "wall_ms", "features", "retrieval", "matching", "pnp", "agreement"}
    for name, (_, old) in before.items():
        new = json.loads((cache / name).read_text())
        assert new["header"] == old["header"]
        assert [{k: v for k, v in r.items() if k not in timing} for r in new["rows"]] == \
               [{k: v for k, v in r.items() if k not in timing} for r in old["rows"]]
    assert refreshed["leave_one_condition_out"] == report["leave_one_condition_out"]


@pytest.mark.parametrize("module, key, value", [
    ("hloc", "retrieval_top_k", 6),                 # a query default
    ("label_quality", "max_reprojection_px", 3.0),  # a gate default the recording gate does not name
])
def test_a_changed_default_of_the_query_conf_measures_again(smoke_dir, smoke_map, tmp_path, monkeypatch, module,
                                                           key, value):
    from bench import teacher_calibrate
    from server.teacher import hloc, label_quality

    defaults = {"hloc": hloc.default_conf, "label_quality": label_quality.default_conf}[module]
    if module == "label_quality":  # as if the recording gate had been written before the threshold existed
        monkeypatch.setattr(teacher_calibrate, "RECORD_GATE",
                            {k: v for k, v in teacher_calibrate.RECORD_GATE.items() if k != key})
    cache = tmp_path / "cache"
    calibrate(smoke_dir, smoke_map, cache)
    before = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.json")}
    monkeypatch.setitem(defaults, key, value)
    calibrate(smoke_dir, smoke_map, cache)
    after = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.json")}
    assert set(after) == set(before) and all(after[n] != before[n] for n in before)
    header = json.loads(next(cache.glob("*.json")).read_text())["header"]
    assert (header["query"]["gate"] if module == "label_quality" else header["query"])[key] == value


def test_a_night_frame_is_labelled_right_by_the_default_teacher_and_rejected_by_no_check(smoke_map, smoke):
    night = next(s for s in smoke.by_role("inference") if s.conditions["time"] == "night")
    teacher = load_teacher("hloc", map_path=smoke_map)
    wrong_m = 0.005 * smoke.scene_extent_m[night.scene]
    right = []
    for frame in night.frames[::3]:
        result = teacher.label(read(frame), smoke.intrinsics, frame)
        if result.accepted:
            assert result.reason is None
            error_m, error_deg = position_error(result.pose, frame.pose), rotation_error_deg(result.pose, frame.pose)
            if error_m <= wrong_m and error_deg <= 2.0:
                right.append(frame.index)
    assert right, "no night frame of smoke is labelled right by the default teacher"


def test_a_candidate_gate_is_reported_per_condition_from_the_same_evidence(report, smoke_dir, smoke_map):
    candidate = {"min_inliers": 60, "max_refine_shift_m": 0.3}
    again = calibrate(smoke_dir, smoke_map, report["cache"], "--gate", json.dumps(candidate))
    # the cached evidence, reused (timings aside: a test above may have refreshed the cache)
    assert {k: v for k, v in again.items() if k not in ("candidate_gate", "cpu_ms_per_query")} == \
        {k: v for k, v in report.items() if k != "cpu_ms_per_query"}
    block = again["candidate_gate"]
    assert block["conf"] == candidate and set(block["outcome"]) == {*report["default_gate"]}
    for condition, default in report["default_gate"].items():
        stricter = block["outcome"][condition]
        assert stricter["n"] == default["n"] and stricter["accepted"] <= default["accepted"]
    # and it is the candidate's thresholds that were applied: 60 inliers reject frames the default's 25 keep
    assert any(block["outcome"][c]["accepted"] < d["accepted"] for c, d in report["default_gate"].items())


@pytest.mark.parametrize("gate, message", [
    ('{"min_inliers": 60', "--gate: not JSON"),
    ('{"max_shift": 0.3}', "--gate: unknown thresholds ['max_shift']"),
])
def test_a_bad_candidate_gate_exits_2_before_any_query(smoke_dir, smoke_map, tmp_path, gate, message):
    result = CliRunner().invoke(app, ["bench", "teacher", "--data", str(smoke_dir), "--map", str(smoke_map),
                                      "--features", "sift", "--calibrate", "--cache", str(tmp_path / "c"),
                                      "--gate", gate])
    assert result.exit_code == 2 and message in result.output
    assert not (tmp_path / "c").exists()
