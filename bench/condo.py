"""`condo bench condo`: the paper's protocol end to end, ConDo next to Train-only and Re-train with GT.

Inference scans are revealed one at a time; each reveal is labelled by the teacher and followed by one
round of ``N·b/batch`` iterations, N the images it revealed. On a dataset of several scenes, posetransformer
meets every scene after the first as a new scene (paper Table 2, `bench.condo_scenes`). Every stage is
cached under ``--work`` (`bench.condo_stages`); Re-train with GT is capped by the budget rule and every
from-scratch model carries a ``converged`` flag, next to the paper's compute comparison
(`bench.condo_compute`). ``--seeds 0,1`` measures the main table per seed and reports mean and spread.

Sweeps (``--sweep``): ``budget`` (1, 1/2, 1/4, 1/8, 1/100 of the budget, ConDo vs Re-train with GT at
equal iterations: paper Table 4), ``teacher`` (hloc, retrieval, noisy-gt, gt: Table 5) and ``replay``
(a fixed-size reservoir of 10/25/50/100 % of all data the run will have seen: Fig. 6).

``--stage NAME`` builds one stage of the main table (and what it needs) and stops: two commands on one
``--work``, e.g. ``--stage condo`` and ``--stage retrain_gt`` once Train-only exists, train on both cores; the
full command then reads both from the cache. A stage is built once even when two commands ask for it.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import typer

from bench import condo_compute as compute
from bench import condo_labels as labels_
from bench import condo_report as report
from bench import condo_scenes as scenes_
from bench import condo_sweeps as sweeps
from bench.condo_report import KEYS, errors_of
from bench.condo_stages import PROTOCOL, Bench, setting_dir  # noqa: F401  (the bench's stages, re-exported)
from condo.errors import fail
from condo.progress import progress_bar
from server.training import MAX_ITERS

logger = logging.getLogger(__name__)

PRESETS = ("office-loop", "neighborhood", "pose-change", "demo", "smoke")
BUDGETS = (1.0, 0.5, 0.25, 0.125, 0.01)
TEACHERS = ("hloc", "retrieval", "noisy-gt", "gt")
REPLAY_FRACTIONS = (0.1, 0.25, 0.5, 1.0)
STAGES = ("train_only", "labels", "condo", "retrain_gt", "retrain_teacher")


def _number_list(option: str, text: str, upper: float, example: str) -> list[float]:
    """A comma-separated option of numbers in (0, upper], or exit 2 with a message."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        fail(f"{option} {text!r}: expected numbers separated by commas, e.g. {example}")
    if not all(0 < v <= upper for v in values):
        fail(f"{option} {text!r}: every value must be in (0, {upper:g}]")
    return values


def _ratio(a: dict, b: dict) -> dict:
    return {role: {k: a[role][k] / max(b[role][k], 1e-9) for k in KEYS} for role in ("train", "inference")}


def _seed_list(text: str) -> list[int]:
    try:
        seeds = [int(v) for v in text.split(",")]
    except ValueError:
        fail(f"--seeds {text!r}: expected integers separated by commas, e.g. 0,1")
    if len(set(seeds)) != len(seeds) or min(seeds) < 0:
        fail(f"--seeds {text!r}: seeds must be distinct and >= 0")
    return seeds


def measure(bench: Bench, teacher: str, retrain_teacher: bool, train_iterated: bool) -> dict[str, Any]:
    """The main table of one setting (one seed): Train-only, ConDo, Re-train with GT, compute, convergence."""
    from shared.checkpoint import read_manifest

    train_only_dir = bench.train_only()
    train_only = read_manifest(train_only_dir)
    labels = bench.teacher_labels(teacher)
    condo = bench.condo(teacher)
    retrain_gt = bench.retrain_gt()
    scratch = {"train_only": train_only, "retrain_gt": read_manifest(retrain_gt)}
    result: dict[str, Any] = {
        "seed": bench.seed, "teacher": teacher, "teacher_features": bench.teacher_features,
        "train_only": errors_of(condo["rounds"][0]["evaluation"]),
        "condo": errors_of(condo["rounds"][-1]["evaluation"]),
        "retrain_gt": errors_of(bench.evaluate(retrain_gt)),
        "budget_b": train_only["budget_b"],
        "teacher_accepted": {s: len(v) for s, v in labels.items()},
        "teacher_labels": labels_.quality(bench, teacher),
        "rounds": round_rows(condo),
    }
    if retrain_teacher:
        run = bench.retrain_teacher(teacher)
        result["retrain_teacher"] = errors_of(bench.evaluate(run))
        scratch["retrain_teacher"] = read_manifest(run)
    # iterated re-training: a converged Re-train from scratch after every step, by the same rule
    steps = len(condo["rounds"]) - 1
    if train_iterated:
        iterated = [read_manifest(retrain_gt if k == steps else
                                  bench.retrain(f"retrain_gt-after{k}", bench.ground_truth_after(k), {}))
                    ["iterations_run"] for k in range(1, steps + 1)]
    else:
        iterated = [bench.retrain_cap(bench.ground_truth_after(k)) for k in range(1, steps + 1)]
    result["compute"] = compute.comparison(condo["rounds"][1:], iterated, train_iterated)
    result["iterations"] = {name: m["iterations_run"] for name, m in scratch.items()} | {
        "condo": condo["iterations"],
        "best": {name: m["iterations"] for name, m in scratch.items()},
        "cap": {name: m["train_conf"]["max_iters"] for name, m in scratch.items()},
        "total": {"condo": result["compute"]["condo"], "retrain_iterated": result["compute"]["retrain_iterated"]}}
    result["converged"] = {name: compute.converged(m) for name, m in scratch.items()}
    result["lr_at_best"] = {name: compute.lr_at_best(m) for name, m in scratch.items()}
    result["improvement"] = _ratio(result["train_only"], result["condo"])
    if len(bench.scenes()) > 1:
        result["scenes"] = scenes_.table(bench, condo, retrain_gt)
    plot_dir = bench.models
    report.plot_rounds(condo, plot_dir / "rounds.png")
    report.plot_trajectories(bench, {"Train-only": train_only_dir, "ConDo": condo["final"]},
                             plot_dir / "trajectories.png")
    result["plots"] = [str(plot_dir / "rounds.png"), str(plot_dir / "trajectories.png")]
    return result


def round_rows(condo: dict) -> list[dict]:
    """Each round of `Bench.condo`'s run (round 0: Train-only): its step, iterations, N, labels, and the
    held-out errors after it, pooled and per scan."""
    return [{k: r.get(k, 0) for k in ("round", "scan", "iterations", "num_new", "num_labels")} |
            errors_of(r["evaluation"]) |
            {"scans": {s: {k: e[k] for k in KEYS} for s, e in r["evaluation"]["scans"].items()}}
            for r in condo["rounds"]]


def stage_only(bench: Bench, stage: str, teacher: str) -> dict[str, Any]:
    """Build one stage of the main table (`STAGES`), with what it needs, from the cache where it can; the
    stage's checkpoint and iterations (the labels' quality for ``labels``; and each round's errors for
    ``condo``)."""
    from shared.checkpoint import read_manifest

    out: dict[str, Any] = {"seed": bench.seed, "stage": stage}
    if stage == "train_only":
        path = bench.train_only()
    elif stage == "labels":
        out["teacher_labels"] = labels_.quality(bench, teacher)
        return out
    elif stage == "condo":
        condo = bench.condo(teacher)
        path, out["rounds"] = condo["final"], round_rows(condo)
    elif stage == "retrain_gt":
        path = bench.retrain_gt()
    else:
        path = bench.retrain_teacher(teacher)
    manifest = read_manifest(path)
    return out | {"checkpoint": str(path), "iterations": manifest["iterations"],
                  "iterations_run": manifest.get("iterations_run", manifest["iterations"])}


def claim_stages(stages: Path, data_dir: Path) -> None:
    """The stage caches under ``stages`` (map, labels, models) belong to one dataset: the first command to use
    them records the sha256 of its ``condo.json`` in ``stages/dataset.sha256``; a later command whose dataset
    differs (a preset rendered again after it changed, or another dataset under the same name) is refused
    with exit 2 rather than served stages built on the other one. Caches from before this record adopt the
    dataset they are used with next. A dataset without ``condo.json`` is not checked, and the check sees what
    ``condo.json`` records (scans, conditions, trajectories), not the images: a renderer change that leaves
    it as it was is not caught."""
    import hashlib

    from shared.durable import atomic_write, built

    manifest = data_dir / "condo.json"
    if not manifest.is_file():
        return
    digest = hashlib.sha256(manifest.read_bytes()).hexdigest()
    record = stages / "dataset.sha256"
    with built(record) as done:
        if not done:
            atomic_write(record, (digest + "\n").encode())
            return
    if record.read_text().strip() != digest:
        fail(f"{stages} holds stages built on another version of {data_dir} (its condo.json differs from the "
             f"one recorded in {record.name}); remove {stages} or pass another --work")


def render(preset: str, data_dir: Path, seed: int) -> None:
    """The preset's world and scans at ``data_dir``, rendered once: ``--stage`` runs started side by side (one
    per core) wait for the first one's render instead of drawing into the same folder together. A render
    of an older version of the preset (`server.data.synth.stale_render`) is refused, not reused."""
    from server.data.synth import generate, stale_render
    from shared.durable import built

    with built(data_dir, marker=data_dir / "condo.json") as done:
        if not done:
            with progress_bar(f"synth {preset} (seed {seed})", None) as update:
                generate(preset, data_dir, seed=seed, progress=lambda d, t: update(d, t))
            return
    why = stale_render(preset, seed, json.loads((data_dir / "condo.json").read_text()))
    if why is not None:  # the stages built on it are keyed by preset and seed too: a new --work redoes both
        fail(f"{data_dir}: {why}; pass another --work (or remove it and "
             f"{setting_dir(data_dir.parents[1], preset, seed)}, the stages built on it)")


def command(
    preset: str = typer.Option("office-loop", help="synthetic preset: " + " | ".join(PRESETS)),
    arch: str = typer.Option("posenet", help="posenet | posetransformer"),
    data: Path = typer.Option(None, "--data", help="any dataset in the 7-Scenes layout with scan roles instead"),
    seed: int = typer.Option(0, help="seed of the data, the held-out split and training"),
    teacher: str = typer.Option("hloc", help="teacher for the main table: " + " | ".join(TEACHERS)),
    teacher_features: str = typer.Option(None, "--teacher-features",
                                         help="local features of the map teachers (hloc, retrieval): "
                                              "xfeat+sift (the default: night and heavy snow) | sift | xfeat"),
    sweep: str = typer.Option(None, help="also run a sweep: budget | teacher | replay"),
    budgets: str = typer.Option(",".join(f"{m:g}" for m in BUDGETS),
                                help="budget multipliers of the budget sweep, comma-separated"),
    teachers: str = typer.Option(",".join(TEACHERS), help="teachers of the teacher sweep, comma-separated"),
    fractions: str = typer.Option(",".join(f"{f:g}" for f in REPLAY_FRACTIONS),
                                  help="replay-buffer sizes of the replay sweep (fractions of all data seen)"),
    work: Path = typer.Option(Path("runs/bench"), help="cache of every stage"),
    max_iters: int = typer.Option(MAX_ITERS, help="iteration cap of the from-scratch trainings"),
    backbone: str = typer.Option("small", help="small | resnet-tiny | lite0 | auto"),
    batch_size: int = typer.Option(32, "--batch-size", help="training batch of every model (rounds take "
                                                            "their parent's); iterations follow the budget rule"),
    threads: int = typer.Option(1, help="torch threads for training (2 only on otherwise idle cores)"),
    retrain_teacher: bool = typer.Option(False, "--retrain-teacher",
                                         help="also Re-train from scratch on S ∪ Δ with the teacher's labels"),
    train_iterated: bool = typer.Option(False, "--train-iterated",
                                        help="train the iterated Re-trains (one after every step) instead of "
                                             "counting their iterations by the budget rule"),
    track: bool = typer.Option(False, "--track", help="rounds learn from the labels the track check completes "
                                                     "(each scan one client at 2 Hz; docs/teacher.md)"),
    seeds: str = typer.Option(None, "--seeds", help="several seeds, comma-separated (e.g. 0,1): the main "
                                                    "table per seed, then mean and spread; overrides --seed"),
    stage: str = typer.Option(None, "--stage", help="build only this stage of the main table (and what it "
                                                    "needs), e.g. one per core: " + " | ".join(STAGES)),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Train-only vs ConDo vs Re-train with GT on held-out frames (paper Tables 1-2), with plots."""
    if arch not in ("posenet", "posetransformer"):
        fail(f"unknown arch {arch!r}")
    if teacher not in TEACHERS:
        fail(f"unknown teacher {teacher!r}; choose one of {', '.join(TEACHERS)}")
    if sweep not in (None, "budget", "teacher", "replay"):
        fail(f"unknown sweep {sweep!r}; choose budget, teacher or replay")
    if stage is not None and stage not in STAGES:
        fail(f"unknown stage {stage!r}; choose one of {', '.join(STAGES)}")
    if stage is not None and sweep is not None:
        fail("--stage builds one stage of the main table; run --sweep without --stage")
    from server.teacher.mapping import features_name  # cv2 and pycolmap: not at CLI start-up

    try:
        teacher_features = features_name(teacher_features)
    except ValueError as e:
        fail(f"--teacher-features: {e}")
    multipliers = _number_list("--budgets", budgets, 10, "1,0.125")
    sweep_teachers = teachers.split(",")
    if not set(sweep_teachers) <= set(TEACHERS):
        fail(f"--teachers {teachers!r}: choose from {', '.join(TEACHERS)}")
    replay_fractions = _number_list("--fractions", fractions, 1, "0.1,0.5")
    seed_list = _seed_list(seeds) if seeds is not None else [seed]
    if batch_size < 1:
        fail(f"--batch-size must be at least 1, not {batch_size}")
    if data is None and preset not in PRESETS:
        fail(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if data is not None and not data.is_dir():
        fail(f"{data} is not a directory")
    logging.basicConfig(level=logging.WARNING)
    results = []
    for s in seed_list:
        started = time.time()
        data_dir, name = data, data.name if data is not None else preset
        if data is None:  # each seed renders its own world and trajectories
            data_dir = work / "data" / f"{preset}-seed{s}"
            render(preset, data_dir, s)
        claim_stages(setting_dir(work, name, s), data_dir)
        bench = Bench(data_dir, setting_dir(work, name, s), arch, s,
                      {"max_iters": max_iters, "backbone": backbone, "threads": threads,
                       "batch_size": batch_size}, quiet=False, teacher_features=teacher_features, track=track)
        if stage is not None:
            done = {"preset": name, "arch": arch} | stage_only(bench, stage, teacher)
            results.append(done | {"seconds": {**bench.seconds, "total": round(time.time() - started, 1)}})
            continue
        result = {"preset": name, "arch": arch} | measure(bench, teacher, retrain_teacher, train_iterated)
        if sweep is not None:
            result.update(sweeps.run(bench, sweep, teacher, multipliers, sweep_teachers, replay_fractions))
        result["seconds"] = {**bench.seconds, "total": round(time.time() - started, 1)}
        (bench.models / "result.json").write_text(json.dumps(result, indent=2))
        results.append(result)
    if stage is not None:
        if as_json:
            typer.echo(json.dumps(results[0] if len(results) == 1 else results, indent=2))
            return
        for done in results:
            typer.echo(f"seed {done['seed']}: stage {stage} built" + (
                f": {done['checkpoint']} (best of {done['iterations_run']} iterations: {done['iterations']})"
                if "checkpoint" in done else ""))
        return
    out = results[0] if len(results) == 1 else report.over_seeds(results)
    if as_json:
        typer.echo(json.dumps(out, indent=2))
    elif len(results) == 1:
        report.print_table(out)
        report.console.print(f"plots: {', '.join(out['plots'])}")
    else:
        report.print_seeds(out)
