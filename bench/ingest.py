"""`condo bench ingest`: upload throughput of the real server next to a bare uvicorn endpoint, same load.

Both run as their own process on loopback (uvicorn, one worker): (a) `condo serve` over a fresh SQLite
data dir with one registered scene, durability on (blob fsync + synchronous=FULL commit per upload);
(b) `bare_app`, a pure ASGI app that reads the whole body and answers 201 with a small JSON. K client
threads (one `httpx.Client` each) post real JPEG bodies for a bounded duration; every body is distinct (a
JPEG comment segment carries a number no other body of this process has), so the server never takes its
duplicate shortcut (``duplicates`` counts the 201s that say it did). Both servers
are up side by side, each warmed up by a short load that is not counted (every uvicorn worker started,
caches filled); then ``repeat`` load segments run on each in turn (bare, real, bare, real, ...), so a
machine whose speed drifts (a shared VM) slows both alike. A pair's ratio is (a)'s acknowledged uploads
per second over (b)'s in the segments next to each other; ``ratio`` is the median of the pairs', the
summaries pool every segment of a server and ``pooled_ratio`` is theirs. ``load`` is the machine's
load average after the runs; ``cpu_ms`` is each server process's CPU time (user + system, all its threads,
from ``/proc/PID/stat``) per acknowledged upload. Both servers run the same uvicorn configuration
(`server_options`: httptools + uvloop when installed), so the ratio compares the application, not two HTTP
stacks.

``CONDO_BENCH_PROFILE=DIR`` runs the real server under cProfile (event-loop thread only) and writes
``DIR/real.prof`` when it stops; read it with ``python -m pstats DIR/real.prof``. The numbers of a
profiled run are not the measurement (cProfile roughly doubles the CPU per call).

```bash
condo bench ingest --clients 32 --seconds 10 --workers 2 --repeat 3 --json
```
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import secrets
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import typer

REPO = Path(__file__).resolve().parents[1]
SCENE = "bench"

default_conf = {
    "clients": 32,  # concurrent client threads
    "seconds": 10.0,  # load duration per server
    "width": 320,  # JPEG size (what a client uploads: its camera frame, downscaled)
    "height": 240,
    "workers": 1,  # server processes of both servers (uvicorn workers sharing the port)
    "keyed": True,  # each upload carries an Idempotency-Key, as the SDK sends (False: one writer unit fewer)
    "repeat": 3,  # load segments per server, alternating bare and real (the ratio: the median of the pairs')
}


async def bare_app(scope, receive, send):
    """Reads the whole body and answers 201 JSON: the floor any upload endpoint stands on."""
    if scope["type"] != "http":
        return
    size, more = 0, True
    while more:
        message = await receive()
        size += len(message.get("body", b""))
        more = message.get("more_body", False)
    body = json.dumps({"bytes": size}).encode()
    await send({"type": "http.response.start", "status": 201,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


def base_jpeg(width: int, height: int, seed: int = 0) -> bytes:
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.integers(0, 255, (height, width, 3), dtype=np.uint8), (5, 5), 1.5)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


_bodies = itertools.count()  # the numbers of `distinct` bodies, shared by every load of this process


def distinct(jpeg: bytes, n: int) -> bytes:
    """The same picture with a COM segment holding ``n``: new bytes (new sha256), still a valid JPEG."""
    text = f"condo-bench {n}".encode()
    return jpeg[:2] + b"\xff\xfe" + (len(text) + 2).to_bytes(2, "big") + text + jpeg[2:]


@dataclass
class Load:
    """What one load run saw."""

    requests: int = 0
    acknowledged: int = 0
    duplicates: int = 0  # acknowledged as a duplicate of stored bytes: the server's shortcut, not a new upload
    errors: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0
    latencies_ms: list[float] = field(default_factory=list, repr=False)
    acked: list[dict] = field(default_factory=list, repr=False)  # the 201 bodies (+ the sent sha256)

    @property
    def per_s(self) -> float:
        return self.acknowledged / self.seconds

    def summary(self) -> dict:
        lat = sorted(self.latencies_ms)

        def p(q: float) -> float | None:
            return lat[min(len(lat) - 1, int(q * len(lat)))] if lat else None

        return {"requests": self.requests, "acknowledged": self.acknowledged, "duplicates": self.duplicates,
                "errors": self.errors,
                "seconds": round(self.seconds, 2), "per_s": round(self.per_s, 1),
                "p50_ms": p(0.50) and round(p(0.50), 1), "p99_ms": p(0.99) and round(p(0.99), 1),
                "mean_ms": round(statistics.fmean(lat), 1) if lat else None}


def drive(url: str, token: str, clients: int, seconds: float, jpeg: bytes, path: str = f"/v1/scenes/{SCENE}/images",
          stop: threading.Event | None = None, backoff_s: float = 0.05, keyed: bool = True) -> Load:
    """K threads posting distinct JPEGs (with Idempotency-Key and metadata, as the SDK does) until the
    deadline (or ``stop``); transport errors are counted, not raised (a killed server is expected), and
    the client waits ``backoff_s`` before its next try (as the SDK backs off), so a restarting server is
    not met by a busy loop. The bodies are numbered by `_bodies`, once per process: a load never repeats
    an earlier load's bodies (which a server would answer as duplicates)."""
    load, lock = Load(), threading.Lock()
    stop = stop or threading.Event()
    deadline = time.monotonic() + seconds

    def one_client(k: int) -> None:
        meta = json.dumps({"client_id": f"bench-{k}"})
        with httpx.Client(base_url=url, timeout=60) as http:
            while time.monotonic() < deadline and not stop.is_set():
                body = distinct(jpeg, next(_bodies))
                headers = {"Authorization": f"Bearer {token}", "Content-Type": "image/jpeg",
                           "X-Condo-Metadata": meta} | ({"Idempotency-Key": uuid.uuid4().hex} if keyed else {})
                start = time.perf_counter()
                try:
                    r = http.post(path, content=body, headers=headers)
                    outcome = r.status_code
                except httpx.TransportError as e:
                    outcome = type(e).__name__
                ms = (time.perf_counter() - start) * 1e3
                with lock:
                    load.requests += 1
                    if outcome == 201:
                        load.acknowledged += 1
                        load.latencies_ms.append(ms)
                        answer = r.json()
                        load.duplicates += bool(answer.get("duplicate"))
                        load.acked.append({**answer, "sent_sha256": hashlib.sha256(body).hexdigest()})
                    else:
                        load.errors[str(outcome)] = load.errors.get(str(outcome), 0) + 1
                if isinstance(outcome, str):
                    stop.wait(backoff_s)

    started = time.monotonic()
    threads = [threading.Thread(target=one_client, args=(k,), daemon=True) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    load.seconds = time.monotonic() - started
    return load


def wait_up(url: str, proc: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            httpx.get(url + "/healthz", timeout=1)
            return
        except httpx.TransportError:
            time.sleep(0.1)
    raise RuntimeError("server did not start")


def prepare_data_dir(data_dir: Path) -> None:
    """A migrated SQLite database with one scene (no teacher map: uploads only queue label jobs)."""
    from server.bootstrap import register_scene
    from server.core.config import Settings
    from server.core.db import Database, upgrade

    settings = Settings(data_dir=data_dir, _env_file=None)
    upgrade(settings.db_url)
    db = Database(settings.db_url)
    register_scene(db, SCENE, data_dir, teacher_kind="hloc", map_path=None, arch="posenet")
    db.dispose()


def start(kind: str, data_dir: Path, port: int, token: str, workers: int = 1) -> subprocess.Popen:
    from condo.demo.services import service_env
    from server.core.config import server_options

    env = service_env(data_dir, token, "bench-admin-" + secrets.token_urlsafe(8), {"auto_rounds": "false"})
    if kind == "real":
        args = ["-m", "condo.cli", "serve", "--port", str(port), "--log-level", "warning",
                "--workers", str(workers)]
        if profile_dir := os.environ.get("CONDO_BENCH_PROFILE"):
            Path(profile_dir).mkdir(parents=True, exist_ok=True)
            args = ["-m", "cProfile", "-o", str(Path(profile_dir) / "real.prof"), *args]
    else:  # the same loop and HTTP parser `condo serve` picks
        opts = server_options()
        args = ["-m", "uvicorn", "bench.ingest:bare_app", "--port", str(port), "--log-level", "warning",
                "--loop", opts["loop"], "--http", opts["http"], "--workers", str(workers)]
    return subprocess.Popen([sys.executable, *args], cwd=REPO, env=env, stdin=subprocess.DEVNULL)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process and its child processes (uvicorn workers), all their threads
    (Linux ``/proc``; 0.0 elsewhere)."""
    def stat(p: str) -> list[str] | None:
        try:
            return Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return None

    if not Path("/proc").is_dir():
        return 0.0
    total = 0.0
    for p in (d.name for d in Path("/proc").iterdir() if d.name.isdigit()):  # the process itself is listed too
        fields = stat(p)
        if fields is not None and (p == str(pid) or fields[1] == str(pid)):  # fields[1]: the parent pid
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def _pooled(loads: list[Load]) -> Load:
    out = Load()
    for load in loads:
        out.requests += load.requests
        out.acknowledged += load.acknowledged
        out.duplicates += load.duplicates
        out.seconds += load.seconds
        out.latencies_ms += load.latencies_ms
        for k, v in load.errors.items():
            out.errors[k] = out.errors.get(k, 0) + v
    return out


def run(conf: dict | None = None) -> dict:
    """Both servers up side by side; ``repeat`` load segments on each, alternating bare, real, bare, ...;
    returns both pooled summaries, each pair's ratio and their median (``ratio``)."""
    from condo.demo.services import free_port

    conf = {**default_conf, **(conf or {})}
    jpeg = base_jpeg(conf["width"], conf["height"])
    token = "bench-client-" + secrets.token_urlsafe(8)
    path = f"/v1/scenes/{SCENE}/images"
    loads: dict[str, list[Load]] = {"bare": [], "real": []}
    cpu = {"bare": 0.0, "real": 0.0}
    procs: dict[str, tuple[subprocess.Popen, str]] = {}
    with tempfile.TemporaryDirectory(prefix="condo-bench-ingest-") as tmp:
        data_dir = Path(tmp) / "data"
        prepare_data_dir(data_dir)
        try:
            for kind in ("bare", "real"):
                port = free_port()
                procs[kind] = (start(kind, data_dir, port, token, conf["workers"]), f"http://127.0.0.1:{port}")
                wait_up(procs[kind][1], procs[kind][0])
                # warm-up, not counted: every worker process started and imported, caches filled
                drive(procs[kind][1], token, conf["clients"], min(1.0, conf["seconds"] / 4), jpeg, path,
                      keyed=conf["keyed"])
            for _ in range(conf["repeat"]):
                for kind in ("bare", "real"):
                    proc, url = procs[kind]
                    cpu0 = cpu_seconds(proc.pid)
                    loads[kind].append(drive(url, token, conf["clients"], conf["seconds"], jpeg, path,
                                             keyed=conf["keyed"]))
                    cpu[kind] += cpu_seconds(proc.pid) - cpu0
        finally:  # SIGINT: uvicorn re-raises the signal it caught, and cProfile dumps on KeyboardInterrupt
            for proc, _ in procs.values():
                proc.send_signal(signal.SIGINT if os.environ.get("CONDO_BENCH_PROFILE") else signal.SIGTERM)
            for proc, _ in procs.values():
                proc.wait(60)
    results: dict = {}
    for kind in ("bare", "real"):
        pooled = _pooled(loads[kind])
        results[kind] = pooled.summary()
        results[kind]["cpu_ms"] = round(1e3 * cpu[kind] / max(pooled.acknowledged, 1), 2)
    pairs = [round(r.per_s / max(b.per_s, 1e-9), 3)
             for b, r in zip(loads["bare"], loads["real"], strict=True)]
    results["pairs"] = pairs
    results["segments"] = {kind: [round(x.per_s, 1) for x in loads[kind]] for kind in loads}
    results["ratio"] = statistics.median(pairs)
    results["pooled_ratio"] = round(results["real"]["per_s"] / max(results["bare"]["per_s"], 1e-9), 3)  # every segment
    results["load"] = [round(x, 2) for x in os.getloadavg()]  # 1/5/15-min load after the runs: how shared the CPU was
    results["conf"] = conf
    from server.core.config import server_options

    results["uvicorn"] = server_options()  # the loop and HTTP parser both servers ran
    return results


def command(clients: int = typer.Option(default_conf["clients"], help="concurrent clients"),
            seconds: float = typer.Option(default_conf["seconds"], help="duration of each load segment (s)"),
            workers: int = typer.Option(default_conf["workers"], help="server processes of both servers"),
            keyed: bool = typer.Option(True, "--keys/--no-keys", help="send an Idempotency-Key with each upload, "
                                       "as the SDK does (--no-keys: what the key's reservation costs)"),
            repeat: int = typer.Option(default_conf["repeat"], help="load segments per server, alternating bare "
                                       "and real; the ratio is the median of the pairs' (a drifting machine)"),
            as_json: bool = typer.Option(False, "--json")) -> None:
    """Uploads/s, p50/p99 of the real server vs a bare uvicorn endpoint (same load, same run), and the ratio."""
    if clients < 1 or seconds <= 0 or workers < 1 or repeat < 1:
        typer.echo("--clients, --workers and --repeat must be >= 1 and --seconds > 0", err=True)
        raise typer.Exit(2)
    results = run({"clients": clients, "seconds": seconds, "workers": workers, "keyed": keyed, "repeat": repeat})
    if as_json:
        typer.echo(json.dumps(results, indent=2))
        return
    for kind in ("bare", "real"):
        r = results[kind]
        typer.echo(f"{kind:5s} {r['per_s']:7.1f}/s  p50 {r['p50_ms']} ms  p99 {r['p99_ms']} ms  "
                   f"server CPU {r['cpu_ms']} ms/upload  "
                   f"({r['acknowledged']}/{r['requests']} acknowledged, errors {r['errors']})")
    typer.echo(f"ratio real/bare: {results['ratio']:.2f}  (pairs {results['pairs']}, load {results['load']})")
