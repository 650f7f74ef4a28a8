"""`condo bench ingest`: both servers on the same uvicorn loop/parser, with the server CPU per upload."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from bench.ingest import cpu_seconds
from condo.cli import app
from server.core.config import server_options


def test_serve_picks_the_c_parser_and_loop_when_installed():
    import importlib.util

    opts = server_options()
    assert opts["http"] == ("httptools" if importlib.util.find_spec("httptools") else "h11")
    assert opts["loop"] == ("uvloop" if importlib.util.find_spec("uvloop") else "asyncio")


def test_bench_ingest_reports_ratio_latency_and_cpu_per_upload():
    result = CliRunner().invoke(app, ["bench", "ingest", "--clients", "2", "--seconds", "1", "--repeat", "1", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["uvicorn"] == server_options()
    for kind in ("bare", "real"):
        run = report[kind]
        assert run["acknowledged"] > 0 and run["errors"] == {}
        assert run["p50_ms"] <= run["p99_ms"]
        if os.path.exists("/proc/self/stat"):
            assert run["cpu_ms"] > 0
    assert report["pairs"] == [report["ratio"]]  # one segment per server: one pair
    assert report["ratio"] == pytest.approx(report["real"]["per_s"] / report["bare"]["per_s"], abs=2e-3)


def test_bench_ingest_alternates_segments_and_reports_the_median_pair():
    result = CliRunner().invoke(app, ["bench", "ingest", "--clients", "2", "--seconds", "0.5", "--repeat", "3",
                                      "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert len(report["pairs"]) == 3 and report["ratio"] == sorted(report["pairs"])[1]
    assert report["pooled_ratio"] == round(report["real"]["per_s"] / report["bare"]["per_s"], 3)
    assert report["bare"]["seconds"] >= 1.5 and report["real"]["seconds"] >= 1.5  # three segments pooled
    assert report["real"]["duplicates"] == 0  # every body new to the server: no segment repeats another's


def test_bench_ingest_refuses_a_repeat_below_one():
    assert CliRunner().invoke(app, ["bench", "ingest", "--repeat", "0"]).exit_code == 2


def test_bench_ingest_refuses_a_non_positive_duration():
    result = CliRunner().invoke(app, ["bench", "ingest", "--seconds", "0"])
    assert result.exit_code == 2


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="CPU time per process is read from Linux /proc")
def test_server_cpu_counts_the_process_once_and_its_live_children():
    """``cpu_ms`` divides this by the uploads: a process counted twice would double the figure."""
    burn = ("import sys, time\n"
            "t = time.process_time()\n"
            "while time.process_time() - t < 0.3: pass\n")
    child = burn + "print(time.process_time(), flush=True)\nsys.stdin.read()\n"  # alive, as uvicorn's workers
    parent = ("import subprocess\n" + burn
              + f"c = subprocess.Popen([sys.executable, '-c', {child!r}], stdin=-1, stdout=-1)\n"  # -1: PIPE
              "print(time.process_time() + float(c.stdout.readline()), flush=True)\n"
              "sys.stdin.read()\nc.stdin.close()\nc.wait()\n")
    proc = subprocess.Popen([sys.executable, "-c", parent], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        reported = float(proc.stdout.readline())  # what the two processes say they used
        measured = cpu_seconds(proc.pid)
    finally:
        proc.communicate("")
    assert reported >= 0.6
    assert abs(measured - reported) < 0.15 * reported


def test_no_keys_uploads_carry_no_idempotency_key(tmp_path):
    """`--no-keys` measures uploads without the key's reservation: the server stores the images and holds
    no key for them."""
    from sqlalchemy import func, select

    from bench.ingest import base_jpeg, drive, prepare_data_dir, start, wait_up
    from condo.demo.services import free_port
    from server.core.config import Settings
    from server.core.db import Database
    from server.store.tables import IdempotencyKey, Image

    data_dir = tmp_path / "data"
    prepare_data_dir(data_dir)
    port, token = free_port(), "bench-client-test"
    proc = start("real", data_dir, port, token)
    try:
        wait_up(f"http://127.0.0.1:{port}", proc)
        load = drive(f"http://127.0.0.1:{port}", token, 2, 0.5, base_jpeg(64, 48), keyed=False)
    finally:
        proc.terminate()
        proc.wait(60)
    assert load.acknowledged > 0 and load.errors == {}
    db = Database(Settings(data_dir=data_dir, _env_file=None).db_url)
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(Image)) == load.acknowledged
        assert s.scalar(select(func.count()).select_from(IdempotencyKey)) == 0
    db.dispose()
