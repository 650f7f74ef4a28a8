"""The `condo` command as a user meets it: every argument checked before any work (exit 2 with a message,
nothing written), `--json` results on stdout with progress on stderr, `--version`, and a missing extra
named instead of a traceback."""

from __future__ import annotations

import json

import pytest
from cli_helpers import run_condo
from typer.testing import CliRunner

from condo import __version__
from condo.cli import app


def test_version():
    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0 and result.stdout.strip() == f"condo {__version__}"


# sys.modules[name] = None is how Python itself marks a module as absent: `import name` then raises
# ModuleNotFoundError(name=name), exactly what a client-only install (no fastapi, no uvicorn) raises.
NO_SERVER_EXTRA = "import sys\nfor m in ('fastapi', 'uvicorn'):\n    sys.modules[m] = None"


def test_serve_without_the_server_extra_names_it(tmp_path):
    result = run_condo("serve", env={"CONDO_DATA_DIR": str(tmp_path)}, prelude=NO_SERVER_EXTRA, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "install condo[server]" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("args, message", [
    (["--teacher", "foo"], "unknown teacher 'foo'"),
    (["--arch", "resnet"], "unknown arch 'resnet'"),
    (["--backbone", "vit"], "unknown backbone 'vit'"),
    (["--teacher-conf", "[1]"], "must be a JSON object"),
    (["--teacher", "external"], "external teacher needs conf['path']"),
    (["--teacher", "gt"], "for benchmarks only"),
    (["--max-iters", "0"], "--max-iters must be at least 1"),
    (["--features", "orb"], "unknown features 'orb'"),
])
def test_scene_init_checks_arguments_before_any_work(tmp_path, args, message):
    dataset = tmp_path / "dataset"
    dataset.mkdir()
    result = CliRunner().invoke(app, ["scene", "init", "lab", str(dataset), *args],
                                env={"CONDO_DATA_DIR": str(tmp_path / "data")})
    assert result.exit_code == 2 and message in result.stderr
    assert not (tmp_path / "data").exists()  # no database, no map, no model, nothing published


def test_synth_refuses_a_non_empty_directory(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    result = CliRunner().invoke(app, ["synth", "smoke", str(tmp_path / "out")])
    assert result.exit_code == 2 and "--overwrite" in result.stderr
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["notes.txt"]


def test_synth_unknown_preset_is_refused_before_rendering(tmp_path):
    result = CliRunner().invoke(app, ["synth", "huge", str(tmp_path / "out")])
    assert result.exit_code == 2 and "unknown preset 'huge'" in result.stderr
    assert not (tmp_path / "out").exists()


def test_synth_overwrite_replaces_the_directory_with_json_on_stdout_and_progress_on_stderr(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.txt").write_text("old preset")
    result = run_condo("synth", "smoke", str(out), "--overwrite", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["preset"] == "smoke" and {s["role"] for s in summary["scans"]} == {"train", "inference"}
    assert "synth smoke:" in result.stderr  # progress lines, not suppressed by --json
    assert not (out / "stale.txt").exists() and (out / "condo.json").is_file()


def test_scene_init_json_reports_its_stages_on_stderr(tmp_path, smoke_dataset):
    env = {"CONDO_DATA_DIR": str(tmp_path / "data")}
    assert run_condo("db", "upgrade", env=env).returncode == 0
    result = run_condo("scene", "init", "smoke", str(smoke_dataset), "--max-iters", "4", "--features", "xfeat",
                       "--json", env=env)
    assert result.returncode == 0, result.stderr
    published = json.loads(result.stdout)
    assert (published["scene"], published["version"], published["teacher"]) == ("smoke", 1, "hloc")
    assert published["features"] == "xfeat"
    from server.teacher.scenemap import load_map

    (map_file,) = (tmp_path / "data").rglob("*.npz")
    scene_map = load_map(map_file)  # the map the worker's teacher will query: XFeat, as asked
    assert scene_map.conf["features"]["extractor"] == "xfeat"
    for stage in ("hloc teacher map, then Train-only posenet", "building the teacher map",
                  "training the Train-only posenet", "Train-only posenet: "):
        assert stage in result.stderr


def test_train_no_early_stop_trains_without_validating_for_exactly_max_iters(tmp_path, smoke_dataset):
    out = tmp_path / "ckpt"
    result = run_condo("train", str(smoke_dataset), "--backbone", "resnet-lean", "--max-iters", "3",
                       "--no-early-stop", "--out", str(out), "--json")
    assert result.returncode == 0, result.stderr
    manifest = json.loads(result.stdout)
    assert manifest["train_conf"]["early_stop"] is False and manifest["iterations_run"] == 3
    assert manifest["history"] == []  # with early stopping on, the last iteration would be validated (one entry)
    assert manifest["model"]["backbone"] == "resnet-lean"


def test_train_refuses_an_unknown_backbone_before_any_work(tmp_path, smoke_dataset):
    result = run_condo("train", str(smoke_dataset), "--backbone", "resnet-huge", "--out", str(tmp_path / "c"))
    assert result.returncode == 2 and "unknown backbone 'resnet-huge'" in result.stderr
    assert not (tmp_path / "c").exists()
