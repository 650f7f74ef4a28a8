"""`condo bench ingest`: both servers on the same uvicorn loop/parser, with the server CPU per upload."""

from __future__ import annotations

import json
import os

from typer.testing import CliRunner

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
