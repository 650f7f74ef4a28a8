"""`condo bench client`: latency of `Localizer.localize()` as an application sees it.

A decoded 320x240 BGR frame goes through the whole call (input checks, the shared preprocessing, the
model, the result object); one thread (torch, ONNX Runtime and OpenCV); a real checkpoint on disk loaded
through the client's own path; random weights (latency does not depend on them). Calls are interleaved
across configurations in rounds, so a burst of load from another process on a shared machine hits all of
them alike instead of one.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
import typer


def bench_frame(width: int = 320, height: int = 240, seed: int = 0) -> np.ndarray:
    """A JPEG-decoded textured frame (what a camera pipeline hands over)."""
    import cv2

    noise = np.random.default_rng(seed).integers(0, 256, (height // 4, width // 4, 3), dtype=np.uint8)
    frame = cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
    return cv2.imdecode(cv2.imencode(".jpg", frame)[1], cv2.IMREAD_COLOR)


def make_checkpoint(arch: str, backbone: str, out_dir: Path) -> Path:
    import torch

    from shared.checkpoint import save_checkpoint
    from shared.models.apr import build_model
    from shared.preprocess import default_conf

    torch.manual_seed(0)
    model = build_model(arch, backbone=backbone, scenes=["bench"], pretrained=False)
    save_checkpoint(model, out_dir, default_conf)
    return out_dir


def summarize(ms: list[float]) -> dict[str, float]:
    """Median and p99 as asked; p5 as well, which approaches the unloaded cost on a shared machine."""
    return {"median_ms": round(float(np.median(ms)), 3), "p99_ms": round(float(np.percentile(ms, 99)), 3),
            "p5_ms": round(float(np.percentile(ms, 5)), 3), "n": len(ms)}


def command(
    repeats: int = typer.Option(300, help="timed localize() calls per configuration"),
    warmup: int = typer.Option(20, help="untimed calls per configuration first"),
    archs: str = typer.Option("posenet,posetransformer", help="comma-separated architectures"),
    backbones: str = typer.Option("small,lite0", help="comma-separated backbones"),
    backends: str = typer.Option("onnx,torch", help="comma-separated client runtimes"),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Median and p99 ms of localize() on a decoded 320x240 frame, preprocessing included, 1 thread."""
    import cv2
    import torch

    from client import Localizer
    from shared.preprocess import default_conf as conf
    from shared.preprocess import preprocess

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    frame = bench_frame()
    configs, localizers = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for arch in archs.split(","):
            for backbone in backbones.split(","):
                ckpt = make_checkpoint(arch, backbone, Path(tmp) / f"{arch}-{backbone}")
                for backend in backends.split(","):
                    name = f"{arch}/{backbone}/{backend}"
                    localizers[name] = Localizer.from_checkpoint(
                        ckpt, conf={"runtime": {"backend": backend, "threads": 1, "torch_threads": 1}})
                    configs.append(name)
        timings: dict[str, list[float]] = {name: [] for name in configs}
        for name in configs:
            for _ in range(warmup):
                localizers[name].localize(frame)
        for _ in range(repeats):  # interleaved rounds: shared-CPU noise spreads over all configurations
            for name in configs:
                t0 = time.perf_counter()
                localizers[name].localize(frame)
                timings[name].append((time.perf_counter() - t0) * 1e3)
        pre = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            preprocess(frame, conf)
            pre.append((time.perf_counter() - t0) * 1e3)
        for loc in localizers.values():
            loc.close()
    results = {"input": "decoded 320x240 BGR", "model_input": f"{conf['width']}x{conf['height']}",
               "threads": 1, "preprocess": summarize(pre),
               "localize": {name: summarize(ms) for name, ms in timings.items()}}
    if as_json:
        typer.echo(json.dumps(results, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"localize() on a decoded 320x240 frame -> {results['model_input']}, 1 thread "
                        f"(preprocessing alone: median {results['preprocess']['median_ms']:.2f} ms)")
    for col in ("arch", "backbone", "runtime", "median ms", "p99 ms", "p5 ms"):
        table.add_column(col)
    for name, r in results["localize"].items():
        table.add_row(*name.split("/"), f"{r['median_ms']:.2f}", f"{r['p99_ms']:.2f}", f"{r['p5_ms']:.2f}")
    Console().print(table)
