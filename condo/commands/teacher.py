"""`condo teacher build-map` and `condo teacher eval`: the teacher's map and how good its labels are."""

from __future__ import annotations

import json
import os
from pathlib import Path

import typer

from condo.errors import fail, requires
from condo.progress import console, progress_bar

EVAL_TEACHERS = ("hloc", "retrieval")


def check_features(name: str | None, option: str = "--features") -> str:
    """The teacher map's features named by ``option``, or the default (`server.teacher.mapping`); exit 2 if
    unknown."""
    with requires("server"):
        from server.teacher.mapping import features_name

    try:
        return features_name(name)
    except ValueError as e:
        fail(f"{option}: {e}")


def _load_dataset(data_dir: Path):
    with requires("server"):
        from server.data.scans import DatasetError, load_dataset

    try:
        return load_dataset(data_dir)
    except (DatasetError, FileNotFoundError, KeyError, ValueError) as e:
        fail(f"{data_dir}: {e}")


def build_map_command(
    data_dir: Path = typer.Argument(..., help="dataset (7-Scenes layout, with or without condo.json)"),
    out: Path = typer.Option(..., "--out", help="map file to write (.npz)"),
    scene: str = typer.Option(None, help="scene of a multi-scene dataset (required when there are several)"),
    colmap: Path = typer.Option(None, "--colmap", help="also export the map as a COLMAP text model here"),
    include_heldout: bool = typer.Option(False, help="also map the held-out frames (never for a benchmark: "
                                         "a held-out frame must not reach the teacher)"),
    seed: int = typer.Option(0, help="seed of the held-out split whose learnable frames are mapped"),
    features: str = typer.Option(None, "--features", help="local features of the teacher's map and its "
                                 "queries: xfeat+sift (the default: labels night and heavy snow) | sift "
                                 "(half the CPU per label, fails at night) | xfeat; docs/teacher.md"),
    as_json: bool = typer.Option(False, "--json", help="print the map's summary as JSON on stdout"),
) -> None:
    """Triangulate the teacher's map from the learnable frames of the training scans (their known poses)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if out.exists() and not out.is_file():
        fail(f"--out {out} exists and is not a file")
    if colmap is not None and colmap.exists() and not colmap.is_dir():
        fail(f"--colmap {colmap} exists and is not a directory")
    features = check_features(features)
    dataset = _load_dataset(data_dir)
    if scene is None and len(dataset.scenes) > 1:
        fail(f"{data_dir} holds scenes {dataset.scenes}: pick one with --scene")
    if scene is not None and scene not in dataset.scenes:
        fail(f"no scene {scene!r} in {data_dir}; scenes are {dataset.scenes}")
    if not dataset.by_role("train", scene or dataset.scenes[0]):
        fail(f"{data_dir}: no training scan to build a map from")
    with requires("server"):
        from server.teacher.scenemap import export_colmap, load_map
        from server.teacher.teachers import build_map

    stages: dict[str, int] = {}
    with progress_bar("build map", None) as update:
        def progress(done: int, total: int, info: dict) -> None:
            stage = info.get("stage", "")
            stages[stage] = total
            update(done, total, info)

        try:
            conf = {"include_heldout": include_heldout, "features": features}
            path = build_map(dataset, out, scene=scene, conf=conf, progress=progress, split_seed=seed)
        except (FileNotFoundError, ValueError) as e:
            fail(str(e))
    scene_map = load_map(path)
    stats = scene_map.stats()
    if colmap is not None:
        export_colmap(scene_map, colmap)
    if as_json:
        typer.echo(json.dumps({"path": str(path), **stats,
                               "colmap": str(colmap) if colmap else None}, indent=2))
        return
    typer.echo(f"wrote {path}: {stats['images']} images, {stats['points3d']} points, mean track "
               f"length {stats['mean_track_length']:.1f}" + (f"; COLMAP model in {colmap}" if colmap else ""))


def eval_command(
    map_file: Path = typer.Argument(..., help="map file from `condo teacher build-map`"),
    data_dir: Path = typer.Argument(..., help="dataset whose inference scans are localized"),
    teacher: str = typer.Option("hloc", "--teacher", help="hloc | retrieval"),
    as_json: bool = typer.Option(False, "--json", help="print the summary as JSON on stdout"),
) -> None:
    """Localize every inference-scan frame; report accepted and wrong-accepted rates and errors."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if teacher not in EVAL_TEACHERS:
        fail(f"unknown teacher {teacher!r}; choose one of {', '.join(EVAL_TEACHERS)}")
    with requires("server"):
        from server.teacher.accuracy import evaluate_teacher
        from server.teacher.scenemap import MapError, read_header
        from server.teacher.teachers import load_teacher

    try:
        header = read_header(map_file)
    except MapError as e:
        fail(str(e))
    dataset = _load_dataset(data_dir)
    scene = header["scene"]
    if scene not in dataset.scenes:
        fail(f"map is of scene {scene!r}, {data_dir} holds {dataset.scenes}")
    frames = [f for s in dataset.by_role("inference", scene) for f in s.frames]
    if not frames:
        fail(f"{data_dir}: no inference-scan frames of scene {scene!r}")
    localizer = load_teacher(teacher, map_path=map_file)
    with progress_bar(f"{teacher} teacher", len(frames)) as update:
        summary = evaluate_teacher(localizer, frames, dataset.intrinsics, dataset.scene_extent_m[scene],
                                   progress=update)
    summary.pop("rows")
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    from rich.table import Table

    table = Table(title=f"{teacher} teacher on {data_dir} (wrong: > {summary['wrong_threshold_m']:.3f} m "
                        f"or > {summary['wrong_threshold_deg']:.0f}°)")
    for col in ("scan", "accepted", "wrong", "median m", "median °", "mean m", "ms"):
        table.add_column(col, justify="left" if col == "scan" else "right")

    def fmt(v, spec):
        return "-" if v is None else format(v, spec)

    for name, s in [*summary["per_scan"].items(), ("all", summary)]:
        table.add_row(name, f"{100 * s['accepted_rate']:.1f} %", f"{100 * s['wrong_accepted_rate']:.1f} %",
                      fmt(s["median_m"], ".3f"), fmt(s["median_deg"], ".2f"), fmt(s["mean_m"], ".3f"),
                      fmt(s["ms_per_query"], ".1f"))
    console.print(table)


def register(app: typer.Typer) -> None:
    teacher = typer.Typer(help="The teacher: build its map, measure its labels.", no_args_is_help=True)
    teacher.command("build-map")(build_map_command)
    teacher.command("eval")(eval_command)
    app.add_typer(teacher, name="teacher")
