"""The demo's results: held-out error of every published version, plots, and an HTML page showing both.

Evaluation follows the paper's protocol (`server.training.evaluate.evaluate_dataset`, held-out chunks of
every scan, the server's split seed) on each published version's checkpoint as the registry stored it.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Any

KEYS = ("median_m", "median_deg", "mean_m", "mean_deg")


def evaluate_versions(dataset, checkpoints: dict[int, Path], split_seed: int = 0) -> dict[int, dict[str, Any]]:
    """{version: evaluate_dataset(...)} plus the held-out predictions of the inference scans (plots)."""
    from server.data.scans import split_scan
    from server.training.evaluate import evaluate_dataset, predict
    from server.training.samples import ImageCache
    from shared.checkpoint import load_checkpoint

    out: dict[int, dict[str, Any]] = {}
    cache = None
    for version, ckpt in sorted(checkpoints.items()):
        model, manifest = load_checkpoint(ckpt)
        cache = cache or ImageCache(manifest["preprocess"])
        result = evaluate_dataset(model, dataset, manifest["preprocess"], split_seed, cache=cache)
        tracks = {}
        for scan in dataset.scans:
            if scan.name in result["scans"]:
                _, held = split_scan(scan, split_seed)
                t, _ = predict(model, held, manifest["preprocess"], cache=cache)
                tracks[scan.name] = t.tolist()
        out[version] = {**result, "predicted_t": tracks}
    return out


def table_rows(evaluations: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per version: pooled train / inference errors (the numbers the demo prints and checks)."""
    rows = []
    for version, e in sorted(evaluations.items()):
        rows.append({"version": version, "label": "Train-only" if version == 1 else f"v{version}",
                     "train": {k: e["train"][k] for k in (*KEYS, "n")},
                     "inference": {k: e["inference"][k] for k in (*KEYS, "n")},
                     "scans": {s: {k: v[k] for k in (*KEYS, "n", "role")} for s, v in e["scans"].items()}})
    return rows


def print_table(rows: list[dict[str, Any]], console) -> None:
    from rich.table import Table

    table = Table(title="held-out error per published version (m / deg)")
    for col in ("version", "train median", "train mean", "inference median", "inference mean"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(r["label"], *(_cell(r[role], stat) for role in ("train", "inference")
                                    for stat in ("median", "mean")))
    console.print(table)


def _cell(e: dict[str, float], stat: str) -> str:
    m, d = e[f"{stat}_m"], e[f"{stat}_deg"]
    return "n/a" if math.isnan(m) else f"{m:.2f} / {d:.1f}"


def plot_errors(rows: list[dict[str, Any]], path: Path) -> Path:
    """Held-out median position error of every scan for each published version (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    xs = range(len(rows))
    for scan, first in rows[0]["scans"].items():
        ys = [r["scans"][scan]["median_m"] for r in rows]
        ax.plot(xs, ys, marker="o", linestyle="-" if first["role"] == "inference" else "--",
                label=f"{scan} ({first['role']})")
    ax.set_xticks(list(xs), [r["label"] for r in rows])
    ax.set_yscale("log")
    ax.set_xlabel("published version")
    ax.set_ylabel("held-out median position error (m)")
    ax.set_title("ConDo demo: error per scan for each version")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_trajectories(dataset, evaluations: dict[int, dict[str, Any]], path: Path, split_seed: int = 0) -> Path:
    """Top-down (x, y) held-out positions of each inference scan: true, Train-only and the last version."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from server.data.scans import split_scan

    first, last = min(evaluations), max(evaluations)
    shown = [first] if first == last else [first, last]
    scans = [s for s in dataset.by_role("inference") if s.name in evaluations[first]["predicted_t"]]
    fig, axes = plt.subplots(1, max(1, len(scans)), figsize=(4.5 * max(1, len(scans)), 4.5), squeeze=False)
    for ax, scan in zip(axes[0], scans, strict=False):
        _, held = split_scan(scan, split_seed)
        true = np.stack([f.pose.t for f in held])
        whole = np.stack([f.pose.t for f in scan.frames])
        ax.plot(whole[:, 0], whole[:, 1], "-", color="0.8", linewidth=1, label="whole scan")
        ax.plot(true[:, 0], true[:, 1], "k.", markersize=6, label="held out (true)")
        for version, style in zip(shown, ("x", "o"), strict=False):
            t = np.asarray(evaluations[version]["predicted_t"][scan.name])
            ax.plot(t[:, 0], t[:, 1], style, markersize=5, alpha=0.8,
                    label="Train-only (v1)" if version == 1 else f"v{version}")
            for a, b in zip(true, t, strict=True):  # each prediction tied to its true position
                ax.plot([a[0], b[0]], [a[1], b[1]], "-", color="grey", linewidth=0.4, alpha=0.5)
        ax.set_title(f"{scan.name}: {scan.description}" if getattr(scan, "description", "") else scan.name,
                     fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7)
    fig.suptitle("held-out positions, top-down: predicted vs true", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_html(summary: dict[str, Any], report_dir: Path) -> Path:
    """index.html: the table, the plots, the rounds and the dashboard JSON (static; a plot that does not load
    logs a console error, which bench/report_screenshot.sh checks)."""
    esc = html.escape
    rows = summary["table"]
    head = "".join(f"<th>{h}</th>" for h in ("version", "train median", "train mean", "inference median",
                                              "inference mean"))
    body = "".join("<tr><td>" + esc(r["label"]) + "</td>" + "".join(
        f"<td>{esc(_cell(r[role], stat))}</td>" for role in ("train", "inference") for stat in ("median", "mean"))
        + "</tr>" for r in rows)
    rounds = "".join(
        f"<tr><td>{esc(str(r.get('scan')))}</td><td>{r.get('id')}</td><td>{esc(str(r.get('state')))}</td>"
        f"<td>{r.get('num_new')}</td><td>{r.get('iterations')}</td><td>{esc(str(r.get('version')))}</td>"
        f"<td>{esc(str(r.get('reason', '')))}</td></tr>" for r in summary["rounds"])
    on_error = "console.error('report error: cannot load ' + this.src)"
    plots = "".join(f'<figure><img src="{esc(p)}" alt="{esc(p)}" onerror="{on_error}">'
                    f'<figcaption>{esc(p)}</figcaption></figure>' for p in summary["plots"])
    dashboard = esc(json.dumps(summary["dashboard"], indent=2))
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>condo demo report</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1100px; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
th, td {{ border: 1px solid #bbb; padding: 4px 10px; text-align: right; }}
th {{ background: #eee; }} td:first-child {{ text-align: left; }}
img {{ max-width: 100%; border: 1px solid #ddd; }}
pre {{ background: #f6f6f6; padding: 1em; max-height: 30em; overflow: auto; font-size: 12px; }}
</style></head><body>
<h1>condo demo: {esc(summary['preset'])} (seed {summary['seed']})</h1>
<p>Held-out error (metres / degrees) of every published version; version 1 is the Train-only model.
{summary['uploads']['accepted']} images uploaded by {summary['clients']} clients, every one of them in the
pool: {esc(str(summary['uploads']['all_in_pool']))}. Wall time {summary['seconds']['total']:.0f} s.</p>
<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>
<h2>Rounds (one per revealed inference scan)</h2>
<table><thead><tr><th>scan</th><th>round</th><th>state</th><th>new images</th><th>iterations</th>
<th>version</th><th>gate</th></tr></thead><tbody>{rounds}</tbody></table>
<h2>Plots</h2>{plots}
<h2>Admin dashboard (GET /v1/admin/dashboard)</h2><pre>{dashboard}</pre>
</body></html>
"""
    path = Path(report_dir) / "index.html"
    path.write_text(page)
    return path
