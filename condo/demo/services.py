"""`condo serve` and `condo worker` as child processes on loopback, with generated tokens.

The demo runs the real commands (not the app in a thread) so it exercises what a deployment runs: two
processes sharing one data directory and one SQLite file. Their output goes to log files in the demo
directory; a child that dies early is reported with the tail of its log.
"""

from __future__ import annotations

import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

logger = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[2]


class ServiceError(RuntimeError):
    """A child process failed to start or died while the demo needed it."""


def free_port() -> int:
    """A TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service_env(data_dir: Path, client_token: str, admin_token: str, settings: dict[str, Any]) -> dict[str, str]:
    """The children's environment: this one without any CONDO_* of the caller, plus the demo's settings."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CONDO_")}
    env.update({"CONDO_DATA_DIR": str(data_dir), "CONDO_CLIENT_TOKENS": client_token,
                "CONDO_ADMIN_TOKEN": admin_token, "OPENBLAS_NUM_THREADS": "1",
                "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)})
    env.update({f"CONDO_{k.upper()}": str(v) for k, v in settings.items()})
    return env


def wait_for(predicate: Callable[[], Any], timeout: float, what: str, interval: float = 0.2,
             alive: Callable[[], None] | None = None) -> Any:
    """Poll a cross-process condition until it holds (returns its value); ServiceError at the deadline.

    ``alive`` is called on every poll and raises when a process the condition depends on has died.
    """
    deadline = time.monotonic() + timeout
    while True:
        if alive is not None:
            alive()
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise ServiceError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


class Services:
    """`condo serve` + `condo worker` on a free loopback port; a context manager that always stops both."""

    def __init__(self, data_dir: Path, log_dir: Path, settings: dict[str, Any], port: int | None = None):
        self.data_dir, self.log_dir = Path(data_dir), Path(log_dir)
        self.client_token = "demo-client-" + secrets.token_urlsafe(16)
        self.admin_token = "demo-admin-" + secrets.token_urlsafe(16)
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = service_env(self.data_dir, self.client_token, self.admin_token, settings)
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: dict[str, Any] = {}
        self.admin: httpx.Client | None = None

    def log_path(self, name: str) -> Path:
        return self.log_dir / f"{name}.log"

    def _start(self, name: str, args: list[str]) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path(name), "ab")
        self._logs[name] = log
        self.procs[name] = subprocess.Popen([sys.executable, "-m", "condo.cli", *args], cwd=REPO, env=self.env,
                                            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def start(self, ready_timeout_s: float = 90.0) -> Services:
        """Start both children and wait until the API answers /readyz and the worker has beaten once."""
        self._start("serve", ["serve", "--host", "127.0.0.1", "--port", str(self.port), "--log-level", "warning"])
        self._start("worker", ["worker", "--log-level", "info"])
        self.admin = httpx.Client(base_url=self.url, timeout=30,
                                  headers={"Authorization": f"Bearer {self.admin_token}"})
        wait_for(self._ready, ready_timeout_s, "the server to answer /readyz", alive=self.check_alive)
        wait_for(lambda: any(w["alive"] for w in self.dashboard()["workers"]), ready_timeout_s,
                 "the worker's first heartbeat", alive=self.check_alive)
        return self

    def _ready(self) -> bool:
        try:
            return self.admin.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def check_alive(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise ServiceError(f"condo {name} exited with status {proc.returncode}; last lines of "
                                   f"{self.log_path(name)}:\n{self.tail(name)}")

    def tail(self, name: str, lines: int = 20) -> str:
        try:
            return "\n".join(self.log_path(name).read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    # --- admin API -------------------------------------------------------------------------------------
    def dashboard(self) -> dict[str, Any]:
        r = self.admin.get("/v1/admin/dashboard")
        r.raise_for_status()
        return r.json()

    def scene_dashboard(self, scene: str) -> dict[str, Any]:
        for entry in self.dashboard()["scenes"]:
            if entry["scene"] == scene:
                return entry
        raise ServiceError(f"scene {scene!r} is not on the dashboard")

    def queue_round(self, scene: str) -> dict[str, Any]:
        r = self.admin.post("/v1/admin/rounds", json={"scene": scene})
        if r.status_code != 202:
            raise ServiceError(f"POST /v1/admin/rounds answered {r.status_code}: {r.text}")
        return r.json()

    # --- shutdown --------------------------------------------------------------------------------------
    def stop(self, timeout_s: float = 20.0) -> dict[str, int | None]:
        """SIGTERM both children (worker first: it finishes its step), wait, SIGKILL what is left."""
        codes: dict[str, int | None] = {}
        for name in ("worker", "serve"):
            proc = self.procs.get(name)
            if proc is None:
                continue
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    logger.warning("condo %s did not stop in %.0f s: killed", name, timeout_s)
                    proc.kill()
                    proc.wait()
            codes[name] = proc.returncode
        for log in self._logs.values():
            log.close()
        if self.admin is not None:
            self.admin.close()
        return codes

    def __enter__(self) -> Services:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
