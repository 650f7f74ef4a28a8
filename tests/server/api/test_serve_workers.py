"""`condo serve --workers N`: N uvicorn processes share one port; every acknowledged upload from any of them
is a committed row (each process has its own group-commit writer, the database orders their writes)."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import httpx
from processes import REPO, condo_env, start, stop
from sqlalchemy import select

from bench.ingest import SCENE, base_jpeg, distinct, prepare_data_dir, wait_up
from condo.demo.services import free_port
from server.core.config import Settings
from server.core.db import Database
from server.store.tables import Image

CLIENT, ADMIN = "client-workers", "admin-workers"


def children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[1] == str(pid):
                out.append(int(d.name))
    return out


def test_two_server_processes_share_the_port_and_every_acknowledged_upload_is_a_row(tmp_path):
    data_dir = tmp_path / "data"
    prepare_data_dir(data_dir)
    port = free_port()
    proc = start(["serve", "--port", str(port), "--workers", "2", "--log-level", "warning"],
                 condo_env(data_dir, CLIENT, ADMIN), tmp_path / "serve.log")
    try:
        url = f"http://127.0.0.1:{port}"
        wait_up(url, proc)
        jpeg, sent = base_jpeg(64, 48), []
        for k in range(24):
            body = distinct(jpeg, k)
            with httpx.Client(base_url=url, timeout=30) as http:  # a new connection each: both processes answer
                r = http.post(f"/v1/scenes/{SCENE}/images", content=body,
                              headers={"Authorization": f"Bearer {CLIENT}", "Content-Type": "image/jpeg"})
            assert r.status_code == 201, r.text
            sent.append(hashlib.sha256(body).hexdigest())
        workers = [p for p in children(proc.pid) if "spawn_main" in _cmdline(p)]  # uvicorn spawns each
        assert len(workers) == 2, (workers, (tmp_path / "serve.log").read_text())
    finally:
        stop(proc)
    db = Database(Settings(data_dir=data_dir, _env_file=None).db_url)
    with db.session() as s:
        assert sorted(s.scalars(select(Image.sha256))) == sorted(sent)
    db.dispose()


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_workers_below_one_exit_2():
    result = subprocess.run([sys.executable, "-m", "condo.cli", "serve", "--workers", "0"], cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "--workers must be at least 1" in result.stderr
