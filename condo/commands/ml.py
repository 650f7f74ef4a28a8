"""`condo train` and `condo eval`: Train-only training and the paper's evaluation protocol."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from condo.errors import fail, requires
from condo.progress import console, progress_bar
from server.training import MAX_ITERS


def check_model_options(arch: str, backbone: str, max_iters: int) -> None:
    """Exit 2 on an architecture, backbone or iteration cap the trainer would refuse (before any work)."""
    with requires("server"):
        from shared.models.apr import ARCHS
        from shared.models.backbones import BACKBONES

    if arch not in ARCHS:
        fail(f"unknown arch {arch!r}; choose one of {', '.join(ARCHS)}")
    if backbone not in [*BACKBONES, "auto"]:
        fail(f"unknown backbone {backbone!r}; choose one of {', '.join([*BACKBONES, 'auto'])}")
    if max_iters < 1:
        fail("--max-iters must be at least 1")


def load_dataset_or_fail(data_dir: Path):
    with requires("server"):
        from server.data.scans import DatasetError, load_dataset

    try:
        return load_dataset(data_dir)
    except (DatasetError, FileNotFoundError) as e:
        fail(str(e))


def train(
    data_dir: Path = typer.Argument(..., help="dataset (7-Scenes layout, with or without condo.json)"),
    arch: str = typer.Option("posenet", help="posenet | posetransformer"),
    out: Path = typer.Option(..., "--out", help="checkpoint directory to write"),
    backbone: str = typer.Option("small", help="a backbone of docs/models.md (small, the default, and resnet-* "
                                 "from scratch; lite0 with ImageNet weights) or auto"),
    scene: str = typer.Option(None, help="scene of a multi-scene dataset (default: the first)"),
    max_iters: int = typer.Option(MAX_ITERS, help="hard iteration cap; early stopping usually ends sooner"),
    batch_size: int = typer.Option(32),
    seed: int = typer.Option(0, help="seed of training and of the held-out split (recorded as split_seed)"),
    no_early_stop: bool = typer.Option(False, "--no-early-stop",
                                       help="run exactly --max-iters (accuracy at equal iterations)"),
    as_json: bool = typer.Option(False, "--json", help="print the manifest as JSON"),
) -> None:
    """Train a Train-only APR on the training scans until the validation error stops improving."""
    check_model_options(arch, backbone, max_iters)
    if batch_size < 1:
        fail("--batch-size must be at least 1")
    dataset = load_dataset_or_fail(data_dir)
    if scene is not None and scene not in dataset.scenes:
        fail(f"no scene {scene!r} in {data_dir}; scenes are {dataset.scenes}")
    from server.training.train import train_model

    conf = {"max_iters": max_iters, "backbone": backbone, "scene": scene, "batch_size": batch_size, "seed": seed,
            "split_seed": seed, "early_stop": not no_early_stop}
    with progress_bar(f"train {arch}", max_iters) as update:
        manifest = train_model(dataset, arch, out, conf, progress=update)
    if as_json:
        typer.echo(json.dumps(manifest, indent=2))
    else:
        v = manifest["metrics"]["validation"]
        console.print(f"wrote {out}: {manifest['iterations']} iterations to converge, b = "
                      f"{manifest['budget_b']:.1f}, validation median {v.get('median_m', float('nan')):.3f} m")


def error_table(title: str, rows: dict[str, dict]) -> Table:
    table = Table(title=title)
    for col in ("", "median m", "median °", "mean m", "mean °", "n"):
        table.add_column(col, justify="right" if col else "left")
    for name, e in rows.items():
        table.add_row(name, f"{e['median_m']:.3f}", f"{e['median_deg']:.2f}", f"{e['mean_m']:.3f}",
                      f"{e['mean_deg']:.2f}", str(e.get("n", "")))
    return table


def evaluate(
    ckpt_dir: Path = typer.Argument(..., help="checkpoint directory"),
    data_dir: Path = typer.Argument(..., help="dataset"),
    seed: int = typer.Option(None, help="the held-out protocol's seed (default: the checkpoint's split_seed)"),
    frames: str = typer.Option("heldout", help="heldout | all: every frame of each scan, the whole condition, "
                               "for the scans the model never trained on (its manifest's trained_scans are "
                               "left out)"),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Held-out error per scan and pooled over training and over inference scans."""
    with requires("server"):
        from server.training.evaluate import FRAMES, evaluate_dataset
        from shared.checkpoint import CheckpointError, load_checkpoint

    if frames not in FRAMES:
        fail(f"--frames {frames!r}: choose from {', '.join(FRAMES)}")

    try:
        model, manifest = load_checkpoint(ckpt_dir)
    except (CheckpointError, FileNotFoundError) as e:
        fail(str(e))
    dataset = load_dataset_or_fail(data_dir)
    split_seed = manifest.get("split_seed", 0) if seed is None else seed
    trained = manifest.get("trained_scans") if frames == "all" else []
    if trained is None:
        fail(f"--frames all: {ckpt_dir}'s manifest does not record the scans it trained on (trained_scans: a "
             "model from before they were recorded, one that learnt from uploads, or a round of one); every "
             "frame of such a scan is not unseen, so only --frames heldout is meaningful for it")
    result = evaluate_dataset(model, dataset, manifest["preprocess"], split_seed=split_seed, frames=frames,
                              exclude_scans=trained)
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    rows = {f"{n} ({s['role']})": s for n, s in result["scans"].items()}
    rows.update({"training scans": result["train"], "inference scans": result["inference"]})
    what = "held-out error" if frames == "heldout" else "error over all frames"
    console.print(error_table(f"{what} of {ckpt_dir}", rows))
    if result.get("excluded"):
        console.print(f"left out (the model trained on them): {', '.join(result['excluded'])}")


def register(app: typer.Typer) -> None:
    app.command("train")(train)
    app.command("eval")(evaluate)
