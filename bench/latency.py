"""`condo bench latency`: model-only latency per image, both architectures, torch eager and ONNX Runtime.

One thread, batch 1, at the default input size; random weights (latency does not depend on them).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
import typer


def time_calls(fn, repeats: int, warmup: int = 10) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t0) * 1000)
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99))}


def measure(arch: str, backbone: str, repeats: int) -> dict[str, dict[str, float]]:
    import onnxruntime as ort
    import torch

    from shared.checkpoint import export_onnx
    from shared.models.apr import InferenceModel, build_model
    from shared.preprocess import default_conf

    torch.set_num_threads(1)
    model = build_model(arch, backbone=backbone, scenes=["scene"], pretrained=False).eval()
    x = torch.randn(1, 3, default_conf["height"], default_conf["width"])
    wrapper = InferenceModel(model)
    with torch.inference_mode():
        eager = time_calls(lambda: wrapper(x), repeats)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.onnx"
        export_onnx(model, path, default_conf)
        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        feed = {"image": x.numpy()}
        onnx = time_calls(lambda: session.run(None, feed), repeats)
    params = sum(p.numel() for p in model.parameters())
    return {"params_m": round(params / 1e6, 2), "torch": eager, "onnxruntime": onnx}


def command(
    repeats: int = typer.Option(200, help="timed calls per configuration"),
    backbones: str = typer.Option("small,lite0", help="comma-separated backbones"),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Median and p99 ms per image, 1 thread, at the default input size (model only, no preprocessing)."""
    results = {}
    for arch in ("posenet", "posetransformer"):
        for backbone in backbones.split(","):
            results[f"{arch}/{backbone}"] = measure(arch, backbone, repeats)
    if as_json:
        typer.echo(json.dumps(results, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="APR latency, 1 thread, batch 1, 160x120")
    for col in ("model", "params (M)", "torch median", "torch p99", "ORT median", "ORT p99"):
        table.add_column(col)
    for name, r in results.items():
        table.add_row(name, str(r["params_m"]), f"{r['torch']['median_ms']:.2f}", f"{r['torch']['p99_ms']:.2f}",
                      f"{r['onnxruntime']['median_ms']:.2f}", f"{r['onnxruntime']['p99_ms']:.2f}")
    Console().print(table)
