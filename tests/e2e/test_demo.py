"""`condo demo --quick` end to end, as a user runs it: real serve + worker processes, SDK clients, report.

The demo runs once per module (a few minutes on 2 cores); each test checks one property of its result.
The smoke dataset of the session fixture (same preset, same seed 0) is placed in the demo directory first,
which the demo reuses instead of rendering it again: generation is tested in tests/server/test_synth.py.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


# `browser` (a headless Chromium, or skip/fail by CONDO_REQUIRE_BROWSER): tests/conftest.py


def condo_demo(*args: str, timeout: float = 400) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CONDO_")}
    env.update({"OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(REPO)})
    return subprocess.run([sys.executable, "-m", "condo.cli", "demo", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory, smoke_dataset) -> dict:
    data_dir = tmp_path_factory.mktemp("demo") / "run"
    shutil.copytree(smoke_dataset, data_dir / "dataset")
    result = condo_demo("--quick", "--data-dir", str(data_dir), "--json")
    assert result.returncode == 0, f"condo demo --quick failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return json.loads(result.stdout)


def test_every_round_is_published(quick_demo):
    assert quick_demo["rounds"], "the quick demo ran no round"
    assert [r["state"] for r in quick_demo["rounds"]] == ["published"] * len(quick_demo["rounds"]), quick_demo["rounds"]
    assert quick_demo["versions"] == list(range(1, len(quick_demo["rounds"]) + 2))


def test_every_round_lowers_the_inference_error(quick_demo):
    medians = [r["inference"]["median_m"] for r in quick_demo["table"]]
    assert all(after < before for before, after in zip(medians, medians[1:], strict=False)), quick_demo["table"]
    assert quick_demo["outcome"]["inference_falls"] and quick_demo["outcome"]["every_round_published"]


def test_every_upload_answered_201_is_in_the_pool(quick_demo):
    uploads = quick_demo["uploads"]
    assert uploads["accepted"] > 0
    assert uploads["sent"] == uploads["pool"], uploads
    assert uploads["missing"] == 0 and uploads["still_queued"] == 0 and uploads["dropped"] == 0, uploads


def test_clients_end_on_the_last_published_version(quick_demo):
    published = [r for r in quick_demo["rounds"] if r["state"] == "published"]
    scene = quick_demo["dashboard"]["scenes"][0]
    assert scene["published_version"] == published[-1]["version"] == max(quick_demo["versions"])


def test_services_shut_down_cleanly(quick_demo):
    # uvicorn re-raises SIGTERM after its graceful shutdown, so `condo serve` ends with -SIGTERM
    assert quick_demo["exit_codes"]["worker"] == 0 and quick_demo["exit_codes"]["serve"] in (0, -15)
    for worker in quick_demo["dashboard"]["workers"]:
        with pytest.raises(ProcessLookupError):
            os.kill(worker["pid"], 0)


def test_the_demo_directory_is_kept_with_its_report(quick_demo):
    data_dir = Path(quick_demo["data_dir"])
    assert (data_dir / "server" / "condo.db").is_file()
    report = Path(quick_demo["report"])
    page = report.read_text()
    for plot in quick_demo["plots"]:
        assert (report.parent / plot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f'src="{plot}"' in page
    assert json.loads((report.parent / "dashboard.json").read_text())["scenes"][0]["scene"] == quick_demo["scene"]


def test_the_report_opens_in_headless_chromium_without_errors(browser, quick_demo, tmp_path):
    out = tmp_path / "report.png"
    result = subprocess.run(["bash", str(REPO / "bench" / "report_screenshot.sh"), quick_demo["report"], str(out)],
                            capture_output=True, text=True, timeout=120, env={**os.environ, "CONDO_BROWSER": browser})
    assert result.returncode == 0, result.stderr[-3000:]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_used_demo_directory_is_refused_with_a_clear_message(tmp_path):
    (tmp_path / "server").mkdir()
    result = condo_demo("--quick", "--data-dir", str(tmp_path), timeout=60)
    assert result.returncode == 2
    assert "already holds a demo run" in result.stderr


@pytest.mark.parametrize("change, message", [
    ({"seed": 1}, "seed 1, not 'smoke' seed 0"),
    ({"frames": 1}, "older 'smoke' preset"),
])
def test_a_dataset_of_another_seed_or_an_older_preset_is_refused_not_reused(tmp_path, smoke_dataset, change,
                                                                             message):
    # a dataset/ of the same preset and seed is reused; one of another seed, or whose scans have other frame
    # counts than the preset now renders (an older version of it), would put the demo's table on other data
    (tmp_path / "dataset").mkdir()
    meta = json.loads((smoke_dataset / "condo.json").read_text())
    meta["seed"] += change.get("seed", 0)
    meta["scans"][0]["num_frames"] += change.get("frames", 0)
    (tmp_path / "dataset" / "condo.json").write_text(json.dumps(meta))
    result = condo_demo("--quick", "--data-dir", str(tmp_path), timeout=60)
    assert result.returncode == 2
    assert message in result.stderr
