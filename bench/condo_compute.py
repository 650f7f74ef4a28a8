"""What `condo bench condo` spends: the budget rule for re-training from scratch, convergence flags and the
paper's compute comparison (ConDo's rounds next to iterated re-training).

- **Re-train's cap** follows the budget rule a round follows: ``b·|S ∪ Δ| / batch`` iterations (``b`` from
  Train-only's manifest: iterations to converge per labelled image), and never below Train-only's own
  convergence point (more data should not need fewer iterations). Early stopping ends it as it ends
  Train-only, with that point as its floor.
- **Early stopping waits until the learning rate has annealed** to ``ANNEALED`` of its base rate (about 74 %
  of the cap), for Train-only and every Re-train alike: the learning rate follows a cosine over the cap, so
  a model stopped before that was taken at a high rate. Protocol 4 waited for half the cap, which let a
  Re-train with twice Train-only's cap stop just past it at half the base rate (docs/evaluation.md).
- **Converged**: a from-scratch model whose best checkpoint is within 10 % of its cap may have been cut
  short by the cap; the bench flags it (``converged: false``) instead of calling it an upper bound.
- **The learning rate at the best checkpoint** (``lr_at_best``, a fraction of the base rate) says how far the
  cosine had annealed where early stopping took the model: 0.05 at the cap. A Re-train stopped just past its
  floor (half a cap twice Train-only's) was taken at about half the base rate, where Train-only, stopped
  near its cap, was taken annealed; the flag makes that visible beside ``converged``.
- **Iterated re-training** is what a deployment without ConDo would pay: after every revealed scan, a
  converged Re-train from scratch on everything revealed so far, its iterations by the same rule.
"""

from __future__ import annotations

import math
from typing import Any

NEAR_CAP = 0.1  # a best checkpoint within this fraction of the cap: not shown to have converged
ANNEALED = 0.2  # early stopping waits until the learning rate has decayed to this fraction of its base rate


def retrain_cap(budget_b: float, num_samples: int, batch_size: int, floor: int) -> int:
    """Iterations a from-scratch training on ``num_samples`` images may run: the budget rule, at least ``floor``."""
    return max(math.ceil(budget_b * num_samples / batch_size), int(floor))


def min_iters(cap: int, warmup: int, floor: int = 0) -> int:
    """The iteration before which early stopping may not end a from-scratch training capped at ``cap``: where
    its cosine has annealed to ``ANNEALED`` of the base rate, and at least ``floor`` (a Re-train's: Train-only's
    convergence point)."""
    from server.training.trainer import annealed_at

    return max(annealed_at(cap, warmup, ANNEALED), int(floor))


def reusable(manifest: dict[str, Any], min_iters_now: int) -> bool:
    """Whether a cached from-scratch model is the run today's rule would train: trained with today's floor; or
    under a lower one and it ran past today's anyway (the floor only decides whether a stop before it is
    allowed, so such a run made every decision today's rule makes, with the same seed and data; under a
    higher floor, today's rule might have stopped it sooner); or without early stopping (it ran its cap)."""
    conf = manifest["train_conf"]
    return (conf["min_iters"] == min_iters_now or not conf.get("early_stop", True)
            or conf["min_iters"] < min_iters_now <= manifest["iterations_run"])


def converged(manifest: dict[str, Any]) -> bool:
    """Whether a from-scratch training's best checkpoint came clearly before its iteration cap."""
    cap = manifest["train_conf"]["max_iters"]
    return manifest["iterations"] < (1 - NEAR_CAP) * cap


def lr_at_best(manifest: dict[str, Any]) -> float:
    """The learning rate of a from-scratch training at its best checkpoint, as a fraction of its base rate."""
    from server.training.trainer import lr_at

    conf = manifest["train_conf"]
    return round(lr_at(manifest["iterations"], conf["max_iters"], 1.0, conf["warmup_iters"]), 3)


def comparison(rounds: list[dict], retrain_iterations: list[int], trained: bool) -> dict[str, Any]:
    """ConDo's iterations per round next to a converged Re-train after the same reveal (``compute``).

    ``rounds``: the bench's rounds after round 0 (``iterations`` each); ``retrain_iterations``: one per
    round, by the rule (``trained`` False) or run (True)."""
    per_round = [{"round": r["round"], "scan": r["scan"], "condo": r["iterations"], "retrain": n,
                  "ratio": round(n / max(r["iterations"], 1), 2)}
                 for r, n in zip(rounds, retrain_iterations, strict=True)]
    condo, retrain = sum(r["condo"] for r in per_round), sum(retrain_iterations)
    return {"rounds": per_round, "condo": condo, "retrain_iterated": retrain,
            "ratio": round(retrain / max(condo, 1), 2),
            "retrain_iterations_from": "training" if trained else "the budget rule"}
