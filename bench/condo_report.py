"""What `condo bench condo` shows of a result: the console tables (Table 1 with convergence flags and the
compute comparison, Table 2 per scene, mean and spread over seeds) and the figures (paper Fig. 5 and 7)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from condo import plots
from condo.progress import console

KEYS = ("median_m", "median_deg", "mean_m", "mean_deg")
METHODS = ("train_only", "condo", "retrain_gt", "retrain_teacher")


def errors_of(evaluation: dict) -> dict:
    """The four pooled numbers of each role (train, inference) of an evaluation."""
    return {role: {k: evaluation[role][k] for k in KEYS} for role in ("train", "inference")}


def plot_rounds(result: dict, path: Path) -> None:
    """Held-out median position error of every scan after each round (paper Fig. 7)."""
    rounds = result["rounds"]
    errors = {scan: (e["role"], [r["evaluation"]["scans"][scan]["median_m"] for r in rounds])
              for scan, e in rounds[0]["evaluation"]["scans"].items()}
    steps = ["Train-only"] + [f"after {r['scan']}" for r in rounds[1:]]
    plots.plot_errors(steps, errors, path, "ConDo: error per scan after each round")


def plot_trajectories(bench: Any, checkpoints: dict[str, Path], path: Path) -> None:
    """Held-out positions of the inference scans, top-down, predicted vs true (paper Fig. 5)."""
    from server.training.evaluate import predict
    from shared.checkpoint import load_checkpoint

    models = {name: load_checkpoint(p) for name, p in checkpoints.items()}
    panels = []
    for scan in bench.inference_scans():
        if not all(scan.scene in model.scenes for model, _ in models.values()):
            continue  # a new scene Train-only has no head for (bench/condo_scenes.py)
        held = bench.split.heldout_of(scan.name)
        panels.append({
            "title": scan.name + (f": {scan.description}" if scan.description else ""),
            "whole": [f.pose.t for f in scan.frames], "true": [f.pose.t for f in held],
            "predicted": {name: predict(model, held, manifest["preprocess"])[0]
                          for name, (model, manifest) in models.items()}})
    plots.plot_trajectories(panels, path)


def _cells(e: dict) -> list[str]:
    return [f"{e[r]['median_m']:.2f} / {e[r]['median_deg']:.1f}" if s == "median" else
            f"{e[r]['mean_m']:.2f} / {e[r]['mean_deg']:.1f}"
            for r in ("train", "inference") for s in ("median", "mean")]


def _iterations(result: dict, name: str) -> str:
    it = result["iterations"]
    if name not in it.get("best", {}):
        return str(it.get(name, 0))
    flag = "" if result["converged"][name] else ", NOT CONVERGED (best within 10 % of cap)"
    lr = result["lr_at_best"][name]
    return f"{it[name]} run, best {it['best'][name]}, lr there {lr:g}x, cap {it['cap'][name]}{flag}"


def over_seeds(results: list[dict]) -> dict[str, Any]:
    """Mean and spread (population standard deviation, min, max) of the main table over seeds."""
    out: dict[str, Any] = {"preset": results[0]["preset"], "arch": results[0]["arch"],
                           "seeds": [r["seed"] for r in results], "runs": results}
    for stat, fn in (("mean", np.mean), ("std", np.std), ("min", np.min), ("max", np.max)):
        out[stat] = {m: {role: {k: float(fn([r[m][role][k] for r in results])) for k in KEYS}
                         for role in ("train", "inference")}
                     for m in METHODS + ("improvement",) if all(m in r for r in results)}
    out["converged"] = {m: all(r["converged"][m] for r in results) for m in results[0]["converged"]}
    out["compute_ratio"] = {stat: float(fn([r["compute"]["ratio"] for r in results]))
                            for stat, fn in (("mean", np.mean), ("std", np.std))}
    return out


def print_seeds(out: dict) -> None:
    from rich.table import Table

    table = Table(title=f"held-out error, {out['preset']} / {out['arch']}, mean ± std over seeds "
                        f"{', '.join(map(str, out['seeds']))} (position m)")
    for col in ("method", "train median", "train mean", "inference median", "inference mean", "converged"):
        table.add_column(col)
    for m in out["mean"]:
        mean, std = out["mean"][m], out["std"][m]
        unit = "x" if m == "improvement" else ""
        table.add_row(m, *(f"{mean[r][k]:.2f}{unit} ± {std[r][k]:.2f}" for r in ("train", "inference")
                           for k in ("median_m", "mean_m")),
                      "" if m not in out["converged"] else ("yes" if out["converged"][m] else "NO"))
    console.print(table)
    ratio = out["compute_ratio"]
    console.print(f"iterated re-training / ConDo rounds, iterations: {ratio['mean']:.2f}x ± {ratio['std']:.2f}")


def print_scenes(result: dict) -> None:
    """Table 2: per scene, Train-only, before its inference scans (new scenes), ConDo, Re-train with GT."""
    from rich.table import Table

    table = Table(title="per scene, held-out inference scans median / mean m (training scans median m)")
    for col in ("scene", "Train-only", "new scene: before its scans", "ConDo", "Re-train with GT"):
        table.add_column(col)
    for scene, row in result["scenes"].items():
        table.add_row(scene + (" (new)" if row["new"] else ""), *(
            "–" if row.get(k) is None else f"{row[k]['inference']['median_m']:.2f} / "
            f"{row[k]['inference']['mean_m']:.2f} ({row[k]['train']['median_m']:.2f})"
            for k in ("train_only", "before", "condo", "retrain_gt")))
    console.print(table)


def print_compute(result: dict) -> None:
    from rich.table import Table

    c = result["compute"]
    table = Table(title=f"compute: ConDo round vs a converged Re-train after the same reveal "
                        f"(iterations, from {c['retrain_iterations_from']})")
    for col in ("round", "revealed", "ConDo", "iterated Re-train", "ratio"):
        table.add_column(col)
    for r in c["rounds"]:
        table.add_row(str(r["round"]), r["scan"], str(r["condo"]), str(r["retrain"]), f"{r['ratio']:.1f}x")
    table.add_row("total", "", str(c["condo"]), str(c["retrain_iterated"]), f"{c['ratio']:.1f}x")
    console.print(table)


def print_table(result: dict) -> None:
    from rich.table import Table

    table = Table(title=f"held-out error, {result['preset']} / {result['arch']} (seed {result['seed']})")
    for col in ("method", "train median m / °", "train mean m / °", "inference median m / °",
                "inference mean m / °", "iterations"):
        table.add_column(col)
    for name in METHODS:
        if name in result:
            table.add_row(name, *_cells(result[name]), _iterations(result, name))
    imp = result["improvement"]
    table.add_row("improvement (Train-only / ConDo)", *(f"{imp[r][k]:.1f}x" for r in ("train", "inference")
                                                        for k in ("median_m", "mean_m")), "")
    console.print(table)
    print_compute(result)
    if "scenes" in result:
        print_scenes(result)
    # (setting, ConDo's errors, Re-train with GT's at equal iterations or None)
    sweeps = [(f"budget {r['budget']:g} ({r['iterations']} it)", r["condo"], r["retrain_gt"])
              for r in result.get("budget_sweep", [])]
    sweeps += [(f"teacher {k}", v, None) for k, v in result.get("teacher_sweep", {}).items()]
    sweeps += [(f"replay {k}", v, None) for k, v in result.get("replay_sweep", {}).items()]
    if sweeps:
        table = Table(title="sweep: held-out inference-scan error, median / mean m")
        for col in ("setting", "ConDo", "Re-train with GT, equal iterations"):
            table.add_column(col)
        for name, *errors in sweeps:
            table.add_row(name, *(f"{e['inference']['median_m']:.2f} / {e['inference']['mean_m']:.2f}" if e else ""
                                  for e in errors))
        console.print(table)
