"""The sweeps of `condo bench condo` (``--sweep``): budget (paper Table 4: ConDo vs Re-train with GT at equal
iterations), teacher (Table 5) and replay-buffer size (Fig. 6: a fixed-size reservoir holding that fraction of all the
samples the run will have seen, `ReservoirBuffer.for_stream`). Each reuses the bench's cached stages."""

from __future__ import annotations

from typing import Any

from bench import condo_labels as labels_
from bench.condo_report import errors_of


def run(bench: Any, sweep: str, teacher: str, multipliers: list[float], teachers: list[str],
        fractions: list[float]) -> dict[str, Any]:
    """The sweep's part of the bench JSON (``budget_sweep``, ``teacher_sweep`` or ``replay_sweep``)."""
    out: dict[str, Any] = {}
    if sweep == "budget":
        out["budget_sweep"] = []
        for m in multipliers:
            run = bench.condo(teacher, multiplier=m)
            equal = bench.retrain(f"retrain_gt-{run['iterations']}it", bench.ground_truth_after(),
                                  {"max_iters": run["iterations"], "early_stop": False})
            out["budget_sweep"].append({"budget": m, "iterations": run["iterations"],
                                        "condo": errors_of(run["rounds"][-1]["evaluation"]),
                                        "retrain_gt": errors_of(bench.evaluate(equal))})
    elif sweep == "teacher":
        out["teacher_sweep"] = {}
        for kind in teachers:
            run = bench.condo(kind)
            out["teacher_sweep"][kind] = {**errors_of(run["rounds"][-1]["evaluation"]),
                                          "labels": labels_.quality(bench, kind)}
    elif sweep == "replay":
        out["replay_sweep"] = {}
        for f in fractions:
            run = bench.condo(teacher, replay_fraction=f)
            out["replay_sweep"][f"{f:g}"] = errors_of(run["rounds"][-1]["evaluation"])
    return out
