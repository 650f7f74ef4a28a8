"""`condo bench teacher --calibrate`: the label gate calibrated on held-out *conditions* (issue 15).

1. Record: every (every n-th) query of every inference condition through the teacher with the gate wide open,
   keeping the evidence the gate reads (inliers, inlier ratio, PnP position std, reprojection p90, candidate
   spread) and the ground-truth error; one JSON file per condition (and one for the negatives) under
   ``DATA/teacher-calibration/``, so refits are instant. A file is reused only for the same map, resolution,
   frames and query conf (the defaults included).
2. Leave one condition out: for each condition C, `label_quality.fit` on the other conditions plus the
   negatives, then C's accepted / wrong-accepted with those thresholds.
3. Precision / recall per condition of one score swept alone (each evidence in turn), and its figure.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from server.teacher import label_quality
from server.teacher.label_quality import Evidence, Sample

# 2: rows carry refine_position_std_m; 3: the header carries the whole query conf (defaults included)
CACHE_FORMAT = {"format": "condo-teacher-calibration", "version": 3}
# Wide open, but with the candidate-spread check on (never failing) so that the spread is computed.
RECORD_GATE = {"min_keypoints": 1, "min_retrieval_matches": 0, "min_matches": 4, "min_inliers": 0,
               "min_inlier_ratio": 0.0, "max_position_std_m": None, "max_reprojection_px": None,
               "max_candidate_spread_m": 1e9, "refine_required": False, "max_refine_shift_m": None,
               "max_refine_position_std_m": None, "max_refine_candidate_spread_m": None}
# One score each, oriented so that higher means "more likely right"; None (not computed) scores lowest.
SCORES = {
    "inliers": lambda e: e.num_inliers,
    "inlier_ratio": lambda e: e.inlier_ratio,
    "-position_std_m": lambda e: None if e.position_std_m is None else -e.position_std_m,
    "-reprojection_px": lambda e: None if e.reprojection_px is None else -e.reprojection_px,
    "-candidate_spread_m": lambda e: None if e.candidate_spread_m is None else -e.candidate_spread_m,
    "-refine_shift_m": lambda e: None if e.refine_shift_m is None else -e.refine_shift_m,
    "-refine_position_std_m": lambda e: None if e.refine_position_std_m is None else -e.refine_position_std_m,
    "-refine_candidate_spread_m": lambda e: None if e.refine_candidate_spread_m is None else
    -e.refine_candidate_spread_m,
}
EVIDENCE_KEYS = tuple(Evidence.__dataclass_fields__)


def _digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _json_safe(value):
    return None if isinstance(value, float) and not np.isfinite(value) else value


def cached_rows(path: Path, header: dict, measure, refresh: bool = False) -> list[dict]:
    """Rows from ``path`` when its header equals ``header``, else ``measure()`` written there (atomically)."""
    if not refresh and path.is_file():
        try:
            stored = json.loads(path.read_text())
        except ValueError:  # a torn or foreign file: measure again
            stored = {}
        if isinstance(stored, dict) and stored.get("header") == header:
            return stored["rows"]
    rows = [{**{k: _json_safe(v) for k, v in r.items()}, "found": r["error_m"] is not None} for r in measure()]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"header": header, "rows": rows}, indent=1))
    tmp.replace(path)
    return rows


def _report(progress, label: str):
    return None if progress is None else (lambda done, total: progress(label, done, total))


def record(scene_map, map_file: Path, scans, every: int, intrinsics, width: int, height: int,
           negatives: int, cache_dir: Path, refresh: bool = False, progress=None,
           conf: dict | None = None, start: int = 0) -> tuple[dict, list[dict]]:
    """Open-gate rows per condition ({condition: rows}) and for the negatives, from the cache when it fits
    (``conf``: hloc query overrides, part of the cache header)."""
    from bench.teacher_measure import measure, measure_negatives, negative_images
    from server.teacher import hloc

    conf = dict(conf or {})
    gate = dict(RECORD_GATE)
    if conf.get("gate", {}).get("max_refine_candidate_spread_m") is not None:  # candidate H: computed, never failing
        gate["max_refine_candidate_spread_m"] = 1e9
    # The effective conf, defaults included (as JSON reads it back): a changed default measures again.
    query = json.loads(json.dumps(hloc.merge_conf({**conf, "gate": gate})))
    base = {**CACHE_FORMAT, "map": _digest(map_file), "resolution": [width, height], "query": query}
    by_condition = {}
    for scan in scans:
        frames = scan.frames[start::every]
        header = {**base, "scan": scan.name, "frames": [f.index for f in frames]}
        path = cache_dir / f"{scan.name.replace('/', '_')}.json"

        def run(f=frames, s=scan.name):
            return measure(scene_map, f, intrinsics, width, height, _report(progress, s), gate=gate, conf=conf)

        by_condition[f"{scan.name}: {scan.description}"] = cached_rows(path, header, run, refresh)
    header = {**base, "negatives": negatives}
    negative_rows = cached_rows(cache_dir / f"negatives-{negatives}.json", header, lambda: measure_negatives(
        scene_map, negative_images(negatives), intrinsics, _report(progress, "negatives"), gate=gate,
        conf=conf), refresh)
    return by_condition, negative_rows


def samples(rows: list[dict], condition: str, wrong_m: float, wrong_deg: float) -> list[Sample]:
    """Rows as fit samples: wrong = off by more than wrong_m or wrong_deg; None where no pose was found."""
    out = []
    for r in rows:
        evidence = Evidence(**{k: r.get(k) for k in EVIDENCE_KEYS})
        if not r["found"]:
            wrong = None
        else:  # a negative's error is infinite, stored as null
            wrong = r["error_m"] is None or r["error_m"] > wrong_m or r["error_deg"] > wrong_deg
        out.append(Sample(condition, evidence, wrong))
    return out


def outcome(group: list[Sample], conf: dict) -> dict:
    """Accepted and wrong-accepted of one condition under the gate ``conf``."""
    accepted = [s for s in group if s.wrong is not None and label_quality.judge(s.evidence, conf) is None]
    wrong = sum(bool(s.wrong) for s in accepted)
    return {"n": len(group), "accepted": len(accepted), "wrong": wrong,
            "accepted_rate": len(accepted) / max(1, len(group)), "wrong_accepted_rate": wrong / max(1, len(accepted))}


def leave_one_out(by_condition: dict[str, list[Sample]], negatives: list[Sample],
                  max_wrong_rate: float = 0.01, grid: dict | None = None) -> dict:
    """For each condition: the gate fitted on all the others (plus the negatives) and its outcome there; beside
    it the gate fitted on that condition itself (plus the negatives), the most its evidence can separate."""
    report = {}
    for held_out, group in by_condition.items():
        fit_set = [s for c, g in by_condition.items() if c != held_out for s in g] + negatives
        fitted = label_quality.fit(fit_set, max_wrong_rate, grid)
        conf = {**label_quality.default_conf, **fitted["conf"]}
        alone = label_quality.fit(group + negatives, max_wrong_rate, grid)  # in-sample: the best C allows
        report[held_out] = {"fitted": fitted["conf"], "feasible_on_fit_set": fitted["feasible"],
                            "held_out": outcome(group, conf), "negatives": outcome(negatives, conf),
                            "fitted_on_itself": {"conf": alone["conf"], "feasible": alone["feasible"],
                                                 "outcome": outcome(group, {**label_quality.default_conf,
                                                                            **alone["conf"]})}}
    return report


def pr_curve(group: list[Sample], score) -> dict:
    """Precision (right / accepted) against recall (right accepted / right poses found) as the threshold on
    ``score`` sweeps over its observed values, loosest last; average precision summarises the curve, and the
    recall at precision >= 0.99 is what one threshold on that score keeps within the 1 % wrong bound."""
    found = [(score(s.evidence), not s.wrong) for s in group if s.wrong is not None]
    found = [(v, right) for v, right in found if v is not None]
    total_right = sum(right for _, right in found)
    thresholds = sorted({v for v, _ in found}, reverse=True)
    precision, recall = [], []
    for t in thresholds:
        kept = [right for v, right in found if v >= t]
        precision.append(sum(kept) / len(kept))
        recall.append(sum(kept) / max(1, total_right))
    ap, last = 0.0, 0.0
    for p, r in zip(precision, recall, strict=True):
        ap, last = ap + p * (r - last), r
    at_99 = max((r for p, r in zip(precision, recall, strict=True) if p >= 0.99), default=0.0)
    return {"thresholds": thresholds, "precision": precision, "recall": recall,
            "average_precision": ap if total_right else None, "recall_at_precision_0.99": at_99,
            "right": total_right, "wrong": len(found) - total_right}


def plot_pr(curves: dict[str, dict[str, dict]], path: Path, title: str) -> Path:
    """One panel per score, one precision/recall line per condition."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scores = list(next(iter(curves.values())))
    fig, axes = plt.subplots(1, len(scores), figsize=(3.4 * len(scores), 3.6), squeeze=False, sharey=True)
    lowest = 1.0
    for ax, score in zip(axes[0], scores, strict=True):
        for condition, by_score in curves.items():
            c = by_score[score]
            if c["recall"]:
                lowest = min(lowest, min(c["precision"]))
                ax.step(c["recall"], c["precision"], where="post", label=condition.split(": ", 1)[-1][:28])
        ax.set_title(score, fontsize=9)
        ax.set_xlabel("recall (right poses kept)")
        ax.set_xlim(0, 1.02)
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylim(max(0.0, lowest - 0.05), 1.01)
    axes[0][0].set_ylabel("precision (1 - wrong-accepted)")
    axes[0][0].legend(fontsize=6, loc="lower left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def calibrate(by_condition_rows: dict[str, list[dict]], negative_rows: list[dict], wrong_m: float,
              wrong_deg: float, max_wrong_rate: float = 0.01, candidate: dict | None = None) -> dict:
    """The whole report: default gate, leave-one-condition-out, the gate fitted on everything, PR curves;
    with ``candidate`` (overrides of the default thresholds) also that gate's outcome per condition."""
    by_condition = {c: samples(rows, c, wrong_m, wrong_deg) for c, rows in by_condition_rows.items()}
    negatives = samples(negative_rows, "negatives", float("-inf"), float("-inf"))  # every pose is wrong
    everything = label_quality.fit([s for g in by_condition.values() for s in g] + negatives, max_wrong_rate)
    fitted_all = {**label_quality.default_conf, **everything["conf"]}
    curves = {c: {name: pr_curve(g, fn) for name, fn in SCORES.items()} for c, g in by_condition.items()}
    report = {
        "wrong_threshold_m": wrong_m, "wrong_threshold_deg": wrong_deg, "max_wrong_rate": max_wrong_rate,
        "default_gate": {c: outcome(g, label_quality.default_conf) for c, g in by_condition.items()}
        | {"negatives": outcome(negatives, label_quality.default_conf)},
        "leave_one_condition_out": leave_one_out(by_condition, negatives, max_wrong_rate),
        "fitted_on_all": {"conf": everything["conf"], "feasible": everything["feasible"],
                          "outcome": {c: outcome(g, fitted_all) for c, g in by_condition.items()}
                          | {"negatives": outcome(negatives, fitted_all)}},
        "pr": curves,
        # median CPU per query of the recorded rows (one localization each, the gate open)
        "cpu_ms_per_query": {c: float(np.median([r["cpu_ms"] for r in rows])) for c, rows in by_condition_rows.items()
                             if rows},
    }
    if candidate:
        gate = {**label_quality.default_conf, **candidate}
        report["candidate_gate"] = {"conf": candidate, "outcome": {c: outcome(g, gate) for c, g in by_condition.items()}
                                    | {"negatives": outcome(negatives, gate)}}
    return report


SHORT = {"min_inliers": "inliers>=", "min_inlier_ratio": "ratio>=", "max_position_std_m": "std<=",
         "max_reprojection_px": "reproj<=", "max_candidate_spread_m": "spread<=", "max_refine_shift_m": "shift<=",
         "max_refine_position_std_m": "refined std<="}


def short(conf: dict) -> str:
    """Thresholds in a table cell: only those that are on."""
    return " ".join(f"{SHORT.get(k, k + '=')}{v:g}" for k, v in conf.items() if v)


def command(scene_map, map_file: Path, scans, intrinsics, every: int, width: int, height: int, negatives: int,
            cache_dir: Path, wrong_m: float, wrong_deg: float, plot: Path | None, refresh: bool,
            as_json: bool, conf: dict | None = None, start: int = 0, candidate: dict | None = None) -> None:
    """`condo bench teacher --calibrate`: record (or reuse), fit, report, plot."""
    import typer

    from condo.progress import console, progress_bar

    total = sum(len(s.frames[start::every]) for s in scans) + 3 * negatives
    done = {}
    with progress_bar("gate evidence (cached per condition)", total) as update:
        def progress(label: str, n: int, _total: int) -> None:
            done[label] = n
            update(sum(done.values()), total)

        by_condition, negative_rows = record(scene_map, map_file, scans, every, intrinsics, width, height,
                                             negatives, cache_dir, refresh, progress, conf, start)
    report = calibrate(by_condition, negative_rows, wrong_m, wrong_deg, candidate=candidate)
    plot = plot or cache_dir / "teacher-gate-pr.png"
    plot_pr(report["pr"], plot, f"label gate precision / recall per condition ({Path(map_file).name}, "
                                f"{width}x{height}, every {every}; wrong > {wrong_m:.3f} m or {wrong_deg:g}°)")
    report = {"map": str(map_file), "resolution": [width, height], "every": every, "start": start,
              "conf": conf or {},
              "cache": str(cache_dir),
              "plot": str(plot), **report}
    if as_json:
        typer.echo(json.dumps(report, indent=2))
        return
    from rich.table import Table

    t = Table(title=f"leave one condition out (fit: wrong-accepted <= {100 * report['max_wrong_rate']:g} % in every "
                    f"other condition and the negatives; wrong: > {wrong_m:.3f} m or > {wrong_deg:g}°)")
    for col in ("held-out condition", "default gate", "fitted on the others", "held out: accepted / wrong",
                "negatives", "fitted on itself: accepted / wrong"):
        t.add_column(col)
    for c, r in report["leave_one_condition_out"].items():
        d, h, a = report["default_gate"][c], r["held_out"], r["fitted_on_itself"]["outcome"]
        t.add_row(c, f"{100 * d['accepted_rate']:.1f} % / {d['wrong']}",
                  short(r["fitted"]) + ("" if r["feasible_on_fit_set"] else " (infeasible)"),
                  f"{100 * h['accepted_rate']:.1f} % / {h['wrong']} ({100 * h['wrong_accepted_rate']:.1f} %)",
                  f"{r['negatives']['accepted']} / {r['negatives']['n']}",
                  f"{100 * a['accepted_rate']:.1f} % / {a['wrong']} ({short(r['fitted_on_itself']['conf'])})")
    console.print(t)
    if candidate:
        t = Table(title=f"the default gate and the candidate ({short(candidate)}) on the same evidence")
        for col in ("condition", "default: accepted / wrong", "candidate: accepted / wrong"):
            t.add_column(col)
        for c, o in report["candidate_gate"]["outcome"].items():
            d = report["default_gate"][c]
            t.add_row(c, *(f"{100 * x['accepted_rate']:.1f} % / {x['wrong']} ({100 * x['wrong_accepted_rate']:.1f} %)"
                           for x in (d, o)))
        console.print(t)
    fitted = report["fitted_on_all"]
    console.print(f"fitted on all conditions: {fitted['conf']}" + ("" if fitted["feasible"] else " (infeasible)"))
    t = Table(title="one score swept alone: average precision / recall at precision >= 0.99 (recall: right "
                    "poses kept)")
    t.add_column("condition")
    for name in SCORES:
        t.add_column(name, justify="right")
    for c, by_score in report["pr"].items():
        t.add_row(c, *("-" if v["average_precision"] is None else
                       f"{v['average_precision']:.3f} / {v['recall_at_precision_0.99']:.2f}"
                       for v in by_score.values()))
    console.print(t)
    console.print(f"figure: {plot}; evidence cached in {cache_dir}")
