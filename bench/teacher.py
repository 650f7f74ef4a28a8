"""`condo bench teacher`: the hloc teacher's cost and label quality, per condition, and the gate sweep.

One core: OpenCV and OpenBLAS pinned to one thread; "cpu ms" is process CPU time per query (robust to
other load on a shared machine), "wall ms" the elapsed time. Localization runs once with the gate wide
open, so the same pass yields the default gate's outcome (the gate only reads the evidence) and how the
accepted / wrong-accepted rates move with the thresholds: the measurements behind docs/teacher.md.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import typer

from bench.teacher_measure import (
    DEFAULT_DATA,
    SWEEP_MIN_INLIERS,
    SWEEP_MIN_RATIO,
    measure,
    measure_negatives,
    negative_images,
    one_thread,
    outcome,
)


def json_option(flag: str, text: str | None) -> dict:
    """A JSON object given on the command line ({} when absent); anything else is a CLI error."""
    from condo.errors import fail

    if not text:
        return {}
    try:
        value = json.loads(text)
    except ValueError as e:
        fail(f"{flag}: not JSON ({e})")
    if not isinstance(value, dict):
        fail(f"{flag}: expected a JSON object, got {text!r}")
    return value


def digest_tag(conf: dict) -> str:
    """'' for no overrides, else '-' and 8 hex digits of their JSON: names a map or cache per conf."""
    return "" if not conf else "-" + hashlib.sha256(json.dumps(conf, sort_keys=True).encode()).hexdigest()[:8]


def command(
    data_dir: Path = typer.Option(DEFAULT_DATA, "--data", help="dataset; office-loop is generated if missing"),
    map_file: Path = typer.Option(None, "--map", help="teacher map (default: DATA/teacher-map.npz, built "
                                                     "if missing)"),
    resolution: str = typer.Option("320x240", help="query size WIDTHxHEIGHT"),
    every: int = typer.Option(1, help="use every n-th inference frame (faster, coarser)"),
    start: int = typer.Option(0, "--start", help="first inference frame used (with --every 6, --start 3 takes "
                              "frames disjoint from --start 0's)"),
    negatives: int = typer.Option(20, help="images per kind not in the map (other block, room, noise)"),
    features: str = typer.Option("xfeat+sift,sift", "--features", help="extractors compared (comma-separated: "
                                 "sift, xfeat, xfeat+sift); the first one's map is --map and gives the detailed "
                                 "report"),
    as_json: bool = typer.Option(False, "--json"),
    calibrate: bool = typer.Option(False, "--calibrate", help="instead: fit the gate on all conditions but one, "
                                   "report on that one, and plot precision/recall per condition (first extractor)"),
    plot: Path = typer.Option(None, "--plot", help="with --calibrate: the PR figure (default: "
                              "teacher-gate-pr.png in the cache)"),
    cache: Path = typer.Option(None, "--cache", help="with --calibrate: where the evidence is cached, one JSON "
                               "per condition (default: DATA/teacher-calibration/EXTRACTOR-WxH-everyN)"),
    refresh: bool = typer.Option(False, "--refresh", help="with --calibrate: re-measure, ignoring the cache"),
    gate: str = typer.Option(None, "--gate", help="with --calibrate: a candidate gate, JSON overrides of the "
                             "default thresholds (e.g. '{\"max_refine_shift_m\": 0.3}'), reported per condition "
                             "beside the default gate from the same evidence"),
    query_conf: str = typer.Option(None, "--conf", help="JSON overrides of the hloc query conf, e.g. "
                                   "'{\"features\": {\"max_keypoints\": 1024}}' (the gate stays open)"),
    map_conf: str = typer.Option(None, "--map-conf", help="JSON overrides of the map build conf; the default map "
                                 "file's name then carries a digest of it"),
) -> None:
    """ms/query on 1 core and accepted / wrong-accepted rate per condition, plus the gate sweep."""
    from condo.errors import fail
    from condo.progress import console, progress_bar
    from server.data.scans import load_dataset
    from server.teacher import label_quality
    from server.teacher.mapping import preset_conf
    from server.teacher.scenemap import load_map
    from server.teacher.teachers import build_map

    one_thread()
    try:
        width, height = (int(v) for v in resolution.lower().split("x"))
    except ValueError:
        fail(f"--resolution {resolution!r} is not WIDTHxHEIGHT")
    if every < 1:
        fail("--every must be at least 1")
    if start < 0:
        fail("--start must be at least 0")
    if not (data_dir / "condo.json").is_file() and data_dir == DEFAULT_DATA:
        from server.data.synth import generate

        with progress_bar("generate office-loop", None) as update:
            generate("office-loop", data_dir, seed=0, progress=update)
    dataset = load_dataset(data_dir)
    names = [n.strip() for n in features.split(",") if n.strip()]
    if not names:
        fail("--features names no extractor")
    if calibrate:
        names = names[:1]
    query_conf, map_conf = json_option("--conf", query_conf), json_option("--map-conf", map_conf)
    gate = json_option("--gate", gate)
    if gate and not calibrate:
        fail("--gate is read only with --calibrate")
    if unknown := sorted(set(gate) - set(label_quality.default_conf)):
        fail(f"--gate: unknown thresholds {unknown}; known: {sorted(label_quality.default_conf)}")
    tag, qtag = digest_tag(map_conf), digest_tag(query_conf)
    map_files = {n: (map_file if k == 0 and map_file else data_dir / (
        f"teacher-map{tag}.npz" if n == "sift" else f"teacher-map-{n}{tag}.npz")) for k, n in enumerate(names)}
    for name, path in map_files.items():
        if not path.is_file():
            with progress_bar(f"build {name} map", None) as update:
                try:
                    build_map(dataset, path, conf=preset_conf(name, map_conf), progress=update)
                except ValueError as e:
                    fail(str(e))
    scene_map = load_map(map_files[names[0]])
    map_file = map_files[names[0]]
    scene = scene_map.scene
    scans = dataset.by_role("inference", scene)
    frames = [f for s in scans for f in s.frames[start::every]]
    if not frames:
        fail(f"{data_dir}: no inference frames of scene {scene!r}")
    wrong_m, wrong_deg = 0.005 * dataset.scene_extent_m[scene], 2.0
    if calibrate:
        from bench.teacher_calibrate import command as calibrate_command

        cache = cache or data_dir / "teacher-calibration" / (
            f"{names[0]}-{width}x{height}-every{every}" + (f"-start{start}" if start else "") + tag + qtag)
        return calibrate_command(scene_map, map_file, scans, dataset.intrinsics, every, width, height, negatives,
                                 cache, wrong_m, wrong_deg, plot, refresh, as_json, query_conf, start, gate)
    with progress_bar(f"hloc teacher ({names[0]})", len(frames)) as update:
        rows = measure(scene_map, frames, dataset.intrinsics, width, height, update, conf=query_conf)

    with progress_bar("negatives", 3 * negatives) as update:
        negative_rows = measure_negatives(scene_map, negative_images(negatives), dataset.intrinsics, update,
                                          conf=query_conf)
    by_extractor = {names[0]: (rows, negative_rows)}
    for name in names[1:]:
        other = load_map(map_files[name])
        with progress_bar(f"hloc teacher ({name})", len(frames)) as update:
            other_rows = measure(other, frames, dataset.intrinsics, width, height, update, conf=query_conf)
        with progress_bar(f"negatives ({name})", 3 * negatives) as update:
            by_extractor[name] = (other_rows, measure_negatives(other, negative_images(negatives),
                                                                dataset.intrinsics, update, conf=query_conf))

    default_gate = label_quality.default_conf
    timing = {k: float(np.median([r.get(k, 0.0) for r in rows]))
              for k in ("cpu_ms", "wall_ms", "features", "retrieval", "matching", "pnp", "refine")}
    timing["p90_cpu_ms"] = float(np.percentile([r["cpu_ms"] for r in rows], 90))
    report = {
        "resolution": [width, height], "map": str(map_file), "wrong_threshold_m": wrong_m,
        "wrong_threshold_deg": wrong_deg, "median_ms_per_query": timing,
        "all": outcome(rows, default_gate, wrong_m, wrong_deg),
        "per_condition": {f"{s.name}: {s.description}": outcome([r for r in rows if r["scan"] == s.name],
                                                                default_gate, wrong_m, wrong_deg)
                          for s in scans},
        "negatives": outcome(negative_rows, default_gate, wrong_m, wrong_deg),
        "sweep_min_inliers": {str(k): outcome(rows, {**default_gate, "min_inliers": k}, wrong_m, wrong_deg)
                              for k in SWEEP_MIN_INLIERS},
        "sweep_min_inlier_ratio": {str(k): outcome(rows, {**default_gate, "min_inlier_ratio": k}, wrong_m,
                                                   wrong_deg) for k in SWEEP_MIN_RATIO},
        "negatives_sweep_min_inliers": {str(k): outcome(negative_rows, {**default_gate, "min_inliers": k,
                                                                        "min_inlier_ratio": 0.0}, wrong_m, wrong_deg)
                                        for k in SWEEP_MIN_INLIERS},
        "negatives_sweep_min_inlier_ratio": {str(k): outcome(negative_rows, {**default_gate, "min_inliers": 0,
                                                                             "min_inlier_ratio": k}, wrong_m,
                                                             wrong_deg) for k in SWEEP_MIN_RATIO},
        "negatives_max_inliers": max((r["num_inliers"] for r in negative_rows), default=0),
        "negatives_max_inlier_ratio": max((r["inlier_ratio"] for r in negative_rows), default=0.0),
        # issue 15: the same frames and negatives through each extractor's map, default gate
        "by_extractor": {name: {
            "map": str(map_files[name]),
            "median_ms_per_query": {k: float(np.median([r.get(k, 0.0) for r in r_rows]))
                                    for k in ("cpu_ms", "features", "retrieval", "matching", "pnp", "refine")},
            "all": outcome(r_rows, default_gate, wrong_m, wrong_deg),
            "per_condition": {f"{s.name}: {s.description}": outcome([r for r in r_rows if r["scan"] == s.name],
                                                                    default_gate, wrong_m, wrong_deg)
                              for s in scans},
            "negatives": outcome(r_neg, default_gate, wrong_m, wrong_deg)}
            for name, (r_rows, r_neg) in by_extractor.items()},
    }
    if as_json:
        typer.echo(json.dumps(report, indent=2))
        return
    from rich.table import Table

    console.print(f"hloc teacher at {width}x{height}, 1 core: median {timing['cpu_ms']:.1f} ms CPU / query "
                  f"(p90 {timing['p90_cpu_ms']:.1f}; features {timing['features']:.1f}, retrieval "
                  f"{timing['retrieval']:.1f}, matching {timing['matching']:.1f}, PnP {timing['pnp']:.1f} ms "
                  f"wall), wall {timing['wall_ms']:.1f} ms")

    def table(title: str, rows_by_name: dict) -> Table:
        t = Table(title=title)
        for col in ("", "n", "accepted", "wrong", "median m", "median °", "max inliers of wrong"):
            t.add_column(col, justify="left" if not col else "right")
        for name, o in rows_by_name.items():
            t.add_row(name, str(o["n"]), f"{100 * o['accepted_rate']:.1f} %",
                      f"{100 * o['wrong_accepted_rate']:.2f} %",
                      "-" if o["median_m"] is None else f"{o['median_m']:.3f}",
                      "-" if o["median_deg"] is None else f"{o['median_deg']:.2f}", str(o["max_inliers_of_wrong"]))
        return t

    console.print(table(f"per condition (wrong: > {wrong_m:.3f} m or > {wrong_deg:.0f}°)",
                        {**report["per_condition"], "all": report["all"]}))
    for name, block in report["by_extractor"].items():
        ms = block["median_ms_per_query"]
        console.print(table(f"{name}: {ms['cpu_ms']:.1f} ms CPU / query (features {ms['features']:.1f}, "
                            f"matching {ms['matching']:.1f}, PnP {ms['pnp']:.1f}, refinement {ms['refine']:.1f})",
                            {**block["per_condition"], "all": block["all"], "negatives": block["negatives"]}))
    console.print(table("gate sweep: min_inliers", report["sweep_min_inliers"]))
    console.print(table("gate sweep: min_inlier_ratio", report["sweep_min_inlier_ratio"]))
    console.print(table("negatives (not in the map; every acceptance is wrong): min_inliers, ratio gate off",
                        report["negatives_sweep_min_inliers"]))
    console.print(table("negatives: min_inlier_ratio, inlier gate off", report["negatives_sweep_min_inlier_ratio"]))
    console.print(f"negatives: at most {report['negatives_max_inliers']} inliers, inlier ratio "
                  f"{report['negatives_max_inlier_ratio']:.2f}; default gate accepts "
                  f"{100 * report['negatives']['accepted_rate']:.1f} %")
