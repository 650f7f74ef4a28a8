"""`condo bench train`: training-step throughput, the product's step against a bare eager reference loop.

One iteration = data (cached uint8 images -> colour jitter -> normalise -> batch) + forward + loss +
backward + AdamW step, at the default input (160x120) and batch (32), both architectures, 1 and 2
threads. The two sides:

* **reference**: what training was before issue #16, the ``small`` backbone (MobileNetV3-small-like) with
  the plain eager step (``step="reference"``: numpy per-image jitter and normalisation, AdamW's default loop);
* **product**: the ``resnet-lean`` backbone (a 4x4 patch stem and dense 3x3 residual stages: docs/models.md;
  ``--backbone`` to time another) with the trainer's default ``step="fast"``.

Both run on the same images in the same run, interleaved block by block so that load from other work hits
both alike. Each side runs in its own (spawned) process: the product's step changes process-wide settings
(glibc's allocator keeps freed buffers, denormals flushed) that the reference did not have. The figure that
counts is the ratio (reference ms / product ms). FLOPs of one step (each side) come from
``torch.utils.flop_counter.FlopCounterMode``.

``--processes K`` adds a data-parallel measurement (`server.training.distributed`): the product's step with
the same global batch split over K gloo ranks on loopback against one process, wall time per iteration.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
import typer

from condo.errors import fail

REFERENCE = {"backbone": "small", "step": "reference"}  # the training step before issue #16
# the fast backbone of issue #16 (equal accuracy on both archs; ≥ 2x on the AVX2-only VM: docs/training.md)
PRODUCT_BACKBONE = "resnet-lean"


def _samples(tmp: Path, n: int = 64):
    import cv2

    from server.training.samples import Sample
    from shared.geometry import Pose

    rng = np.random.default_rng(0)
    out = []
    for i in range(n):  # smooth random images at 320x240 (resized to the input by the cache, as in training)
        small = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
        path = tmp / f"{i:03d}.png"
        cv2.imwrite(str(path), cv2.resize(small, (320, 240), interpolation=cv2.INTER_LINEAR))
        q = rng.normal(size=4)
        out.append(Sample(path, Pose(rng.normal(size=3) * 5, q / np.linalg.norm(q)), "scene"))
    return out


def _trainer(arch: str, backbone: str, step: str, samples, compile_: bool = False):
    import torch

    from server.training.train import default_conf, position_normalization
    from server.training.trainer import Trainer
    from shared.models.apr import build_model

    torch.manual_seed(0)
    model = build_model(arch, backbone=backbone, scenes=["scene"], pretrained=False)
    model.set_position_normalization("scene", *position_normalization(samples, "scene"))
    model = model.to(memory_format=torch.channels_last)
    conf = {**default_conf, "step": step, "compile": compile_}
    trainer = Trainer(model, conf["preprocess"], conf)
    for s in samples:
        trainer.cache.get(s.image_path)  # decoded once, as after a round's first pass
    return trainer


def _batches(samples, batch: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    while True:
        yield [samples[i] for i in rng.integers(0, len(samples), size=batch)]


def step_flops(trainer, batch) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        trainer.step(batch, 1e-4)
    return int(counter.get_total_flops())


def _side(conn, arch: str, backbone: str, step: str, threads: int, batch: int, samples, compile_: bool) -> None:
    """One side of `measure` in its own process: answers ("steps", n) with n timed steps' ms, "flops" with
    one step's FLOPs, None by exiting."""
    from server.training.trainer import set_threads

    set_threads(threads)
    trainer = _trainer(arch, backbone, step, samples, compile_)
    data = _batches(samples, batch)
    for _ in range(3):  # warm-up (and compilation, when asked)
        trainer.step(next(data), 1e-4)
    conn.send("ready")
    while (request := conn.recv()) is not None:
        if request == "flops":
            conn.send(step_flops(trainer, next(data)))
            continue
        ms = []
        for _ in range(request[1]):
            b = next(data)
            t0 = time.perf_counter()
            trainer.step(b, 1e-4)
            ms.append((time.perf_counter() - t0) * 1000)
        conn.send(ms)


def measure(arch: str, backbone: str, threads: int, batch: int, blocks: int, per_block: int, samples,
            compile_: bool) -> dict:
    """-> {"reference": {ms, images_s, gflop_per_step}, "fast": {...}, "speedup"}, medians of interleaved blocks
    (reference block, product block, ...), each side in its own process on the same batches."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    sides = {"reference": (REFERENCE["backbone"], REFERENCE["step"]), "fast": (backbone, "fast")}
    conns, procs = {}, []
    try:
        for name, (bb, step) in sides.items():
            conns[name], child = context.Pipe()
            procs.append(context.Process(target=_side, args=(child, arch, bb, step, threads, batch, samples,
                                                             compile_ and name == "fast"), daemon=True))
            procs[-1].start()
        for conn in conns.values():
            if conn.recv() != "ready":
                raise RuntimeError("a bench train side failed to start")
        ms: dict[str, list[float]] = {k: [] for k in sides}
        for _ in range(blocks):
            for name, conn in conns.items():
                conn.send(("steps", per_block))
                ms[name] += conn.recv()
        flops = {}
        for name, conn in conns.items():
            conn.send("flops")
            flops[name] = conn.recv()
            conn.send(None)
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()
    out: dict = {name: {"ms": float(np.median(v)), "images_s": batch * 1000 / float(np.median(v)),
                        "gflop_per_step": flops[name] / 1e9} for name, v in ms.items()}
    out["reference"].update(REFERENCE)
    out["fast"].update(backbone=backbone, step="fast")
    out["speedup"] = out["reference"]["ms"] / out["fast"]["ms"]
    return out


def _ddp_iterations(arch: str, backbone: str, samples, batch: int, iterations: int, out: str) -> None:
    from server.training import distributed

    rank, world = distributed.rank_and_world()
    trainer = _trainer(arch, backbone, "fast", samples)
    distributed.wrap(trainer)
    data = _batches(samples, batch)
    for _ in range(3):
        trainer.step(distributed.rank_slice(next(data), batch, world, rank), 1e-4)
    import torch.distributed as dist

    if world > 1:
        dist.barrier()
    t0 = time.perf_counter()
    for _ in range(iterations):
        trainer.step(distributed.rank_slice(next(data), batch, world, rank), 1e-4)
    if rank == 0:
        Path(out).write_text(json.dumps({"ms": (time.perf_counter() - t0) * 1000 / iterations}))


def measure_processes(arch: str, backbone: str, processes: int, batch: int, iterations: int, samples,
                      tmp: Path) -> dict:
    from server.training import distributed
    from server.training.trainer import set_threads

    set_threads(1)
    one = tmp / "one.json"
    _ddp_iterations(arch, backbone, samples, batch, iterations, str(one))
    many = tmp / "many.json"
    distributed.spawn(_ddp_iterations, (arch, backbone, samples, batch, iterations, str(many)), {}, processes)
    a, b = json.loads(one.read_text())["ms"], json.loads(many.read_text())["ms"]
    return {"1 process ms": a, f"{processes} processes ms": b, "speedup": a / b}


def command(
    archs: str = typer.Option("posenet,posetransformer", help="comma-separated architectures"),
    threads: str = typer.Option("1,2", help="comma-separated torch thread counts"),
    batch: int = typer.Option(32, help="global batch"),
    blocks: int = typer.Option(4, help="interleaved blocks per configuration"),
    per_block: int = typer.Option(5, help="timed iterations per block"),
    backbone: str = typer.Option(PRODUCT_BACKBONE, help="the product's backbone"),
    processes: int = typer.Option(0, help="also time a K-process data-parallel step against 1 process (0: skip)"),
    compile_: bool = typer.Option(False, "--compile", help="torch.compile the product's step"),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """ms per training iteration and images/s: the product's step next to the reference eager loop."""
    from shared.models.apr import ARCHS
    from shared.models.backbones import BACKBONES

    if backbone not in BACKBONES:
        fail(f"--backbone {backbone!r}: unknown backbone; choose one of {', '.join(BACKBONES)}")
    arch_list = archs.split(",")
    for arch in arch_list:
        if arch not in ARCHS:
            fail(f"--archs {archs!r}: unknown arch {arch!r}; choose from {', '.join(ARCHS)}")
    try:
        thread_list = [int(x) for x in threads.split(",")]
    except ValueError:
        fail(f"--threads {threads!r}: expected integers separated by commas, e.g. 1,2")
    if min(thread_list) < 1 or batch < 1 or blocks < 1 or per_block < 1:
        fail("--threads, --batch, --blocks and --per-block must be at least 1")
    results: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        samples = _samples(Path(tmp))
        for arch in arch_list:
            for n in thread_list:
                results[f"{arch} {n} thread(s)"] = measure(arch, backbone, n, batch, blocks, per_block, samples,
                                                           compile_)
            if processes > 1:
                results[f"{arch}/{backbone} data-parallel"] = measure_processes(
                    arch, backbone, processes, batch, blocks * per_block, samples, Path(tmp))
    if as_json:
        typer.echo(json.dumps(results, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"training step, batch {batch}, 160x120 (medians; interleaved): reference = small + "
                        f"reference step, product = {backbone} + fast step")
    for col in ("configuration", "reference ms", "product ms", "product img/s", "speed-up", "GFLOP/step ref / prod"):
        table.add_column(col)
    for name, r in results.items():
        if "reference" in r:
            ref, fast = r["reference"], r["fast"]
            table.add_row(name, f"{ref['ms']:.0f}", f"{fast['ms']:.0f}", f"{fast['images_s']:.0f}",
                          f"{r['speedup']:.2f}x", f"{ref['gflop_per_step']:.1f} / {fast['gflop_per_step']:.1f}")
        else:
            ms = [v for k, v in r.items() if k.endswith("ms")]
            table.add_row(name, f"{ms[0]:.0f} (1 proc)", f"{ms[1]:.0f} (K procs)", "", f"{r['speedup']:.2f}x", "")
    Console().print(table)
