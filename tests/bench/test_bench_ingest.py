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
    result = CliRunner().invoke(app, ["bench", "ingest", "--clients", "2", "--seconds", "1", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["uvicorn"] == server_options()
    for kind in ("bare", "real"):
        run = report[kind]
        assert run["acknowledged"] > 0 and run["errors"] == {}
        assert run["p50_ms"] <= run["p99_ms"]
        if os.path.exists("/proc/self/stat"):
            assert run["cpu_ms"] > 0
    assert report["ratio"] == round(report["real"]["per_s"] / report["bare"]["per_s"], 3)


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
