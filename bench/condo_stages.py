"""The stages of `condo bench condo`, each cached under ``--work``: Train-only, the teacher's map and labels,
ConDo's rounds over the reveal schedule and the from-scratch Re-trains (`Bench`).

A rerun with the same settings only redoes what is missing, so a sweep reuses the Train-only model, the map
and the labels. The cache is keyed by names (arch, backbone, cap, teacher, budget, fraction) and by
`PROTOCOL`, not by the full training conf; the folder records which dataset it was built on
(`bench.condo.claim_stages`: another version of it is refused). Each stage checks and fills its cache
under an exclusive lock (`shared.durable.built`), so two commands on one ``--work`` (``--stage``, one per
core) never train the same stage twice: the second waits for the first and reads its result.
"""

from __future__ import annotations

import functools
import json
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from bench import condo_compute as compute
from bench import condo_labels as labels_
from bench import condo_scenes as scenes_
from condo.progress import progress_bar
from shared.durable import built

# bumped whenever what a stage may see changes, so no cache of an older protocol is reused
# (2: the teacher's map holds no held-out frame; ConDo's S is Train-only's S, validation chunks excluded;
#  3: N = revealed images, a fixed-size replay buffer, Re-train capped by the budget rule, new scenes;
#  4: early stopping may end neither Train-only nor a Re-train before half its cap; amended since: not before
#     its learning rate has annealed to 20 %, and a cached model of the half-cap floor is reused only where
#     it ran past the new floor, which makes it the same run: `Bench._from_scratch`)
PROTOCOL = 4


def setting_dir(work: Path, data_name: str, seed: int) -> Path:
    """The cache of one dataset and seed: its map and labels, and one folder per model setting."""
    return work / f"{data_name}-seed{seed}-p{PROTOCOL}"


class Bench:
    """One benchmark setting: a dataset, an architecture, a work directory of cached stages."""

    def __init__(self, data_dir: Path, work: Path, arch: str, seed: int, train_conf: dict, quiet: bool,
                 teacher_features: str | None = None, track: bool = False):
        from server.data.scans import load_dataset, split
        from server.teacher.mapping import features_name

        # local features of the map teachers (hloc, retrieval); an unknown name fails here, before any stage runs
        self.teacher_features = features_name(teacher_features)
        self.track = track  # the rounds learn from the labels the track check leaves (`track_rows`)

        self.dataset = load_dataset(data_dir)
        self.work, self.arch, self.seed, self.quiet = work, arch, seed, quiet
        self.split = split(self.dataset, self.scenes(), seed)  # what each stage may see, for every method
        self.new_scenes = self.scenes()[1:]  # scenes Train-only does not learn (bench/condo_scenes.py)
        self.train_conf = {"seed": seed, "split_seed": seed, **train_conf}
        self.work.mkdir(parents=True, exist_ok=True)
        self.seconds: dict[str, float] = {}

    @property
    def models(self) -> Path:
        """Where this setting's trained stages live: named by what shapes a model (architecture, backbone,
        iteration cap, batch when not the default 32), so a rerun with another cap trains anew instead of
        reusing a stale stage. The map and the teacher's labels depend on none of these and are shared one
        level up."""
        batch = self.train_conf.get("batch_size", 32)
        return self.work / (f"{self.arch}-{self.train_conf['backbone']}-cap{self.train_conf['max_iters']}"
                            + (f"-b{batch}" if batch != 32 else ""))

    # --- data -------------------------------------------------------------------------------------------
    def scenes(self) -> list[str]:
        return self.dataset.scenes if self.arch == "posetransformer" else self.dataset.scenes[:1]

    def labelled(self, scenes: list[str] | None = None):
        """S: the same labelled frames Train-only and Re-train learn from (validation chunks held back),
        of the given scenes (default: all the bench's scenes)."""
        from server.training.samples import samples_from_frames

        return samples_from_frames([f for f in self.split.train if scenes is None or f.scene in scenes])

    def inference_scans(self):
        return [s for s in self.dataset.scans if s.role == "inference" and s.scene in self.scenes()]

    def steps(self) -> list[tuple[str, Any]]:
        """The reveal schedule: inference scans, and each new scene before its own (bench/condo_scenes.py)."""
        return scenes_.schedule(self.inference_scans(), self.scenes(), self.new_scenes)

    def ground_truth_after(self, k: int | None = None) -> list:
        """S ∪ Δ with ground truth once the first ``k`` steps are revealed (None: all of them)."""
        from server.training.samples import samples_from_frames

        steps = self.steps()[:k]
        scenes = self.scenes()[:1] + [what for kind, what in steps if kind == "scene"]
        revealed = [f for kind, what in steps if kind == "scan" for f in self.split.revealed_of(what.name)]
        return self.labelled(scenes) + samples_from_frames(revealed)

    @property
    def features_suffix(self) -> str:
        """What the map teachers' caches add to their names: their features, except SIFT's, whose caches keep
        the names they had before the features were a choice."""
        return "" if self.teacher_features == "sift" else f"-{self.teacher_features}"

    def teacher_key(self, teacher: str) -> str:
        """The cache name of a teacher's labels and rounds: its kind (+ the features of a map teacher)."""
        from server.teacher.teachers import MAP_TEACHERS

        return teacher + (self.features_suffix if teacher in MAP_TEACHERS else "")

    def label_key(self, teacher: str) -> str:
        """The cache name of what learns from a teacher's labels (rounds, Re-train on them): `teacher_key`,
        + ``-track`` when the track completes them first (``-track-reject`` when the check only rejects,
        `server.teacher.track.default_conf`). The labels' own cache is the same either way."""
        from server.teacher.track import default_conf

        return self.teacher_key(teacher) + ("" if not self.track else
                                            "-track" if default_conf["complete"] else "-track-reject")

    def map_path(self, scene: str) -> Path:
        return self.work / f"map-{scene}{self.features_suffix}.npz"

    # --- stages -----------------------------------------------------------------------------------------
    @contextmanager
    def timer(self, name: str):
        started = time.time()
        yield
        self.seconds[name] = round(self.seconds.get(name, 0.0) + time.time() - started, 1)

    def train_only(self) -> Path:
        """The baseline, trained to convergence: early stopping may not end it before its learning rate has
        annealed (`condo_compute.min_iters`). One noisy validation run once stopped office-loop posenet at 2000
        of 6000 iterations (best 1200, training-scan median 1.52 m; 0.56 m where it ran to 5200)."""
        from server.training.train import train_model

        out = self.models / "train_only"
        cap = self.train_conf["max_iters"]
        conf = {"min_iters": compute.min_iters(cap, self._warmup()), **self.train_conf,
                "scene": self.scenes()[0]}  # later scenes are new scenes

        def train():
            with progress_bar(f"Train-only {self.arch}", cap, not self.quiet) as update, self.timer("train_only"):
                train_model(self.dataset, self.arch, out, conf, update)

        return self._from_scratch(out, conf["min_iters"], train)

    def _warmup(self) -> int:
        from server.training.train import default_conf

        return self.train_conf.get("warmup_iters", default_conf["warmup_iters"])

    @staticmethod
    def _from_scratch(out: Path, min_iters: int, train) -> Path:
        """A from-scratch model's stage: ``train()`` unless ``out`` holds a model today's early-stopping floor
        would train too (`condo_compute.reusable`); one trained under an older floor that stopped before
        today's is kept beside it as ``NAME.floorN`` and trained again."""
        from shared.checkpoint import read_manifest

        with built(out, out / "manifest.json") as done:
            cached = read_manifest(out) if done else None
            if cached is not None and not compute.reusable(cached, min_iters):
                out.rename(out.with_name(f"{out.name}.floor{cached['train_conf']['min_iters']}"))
                cached = None
            if cached is None:
                train()
        return out

    def teacher_labels(self, teacher: str) -> dict[str, list]:
        """Accepted teacher labels of each inference scan's learnable frames (rows cached as JSON)."""
        from server.training.samples import Sample
        from shared.geometry import Pose

        raw = labels_.track_rows(self, teacher) if self.track else self.teacher_rows(teacher)
        out = {}
        for scan in self.inference_scans():
            frames = {f.index: f for f in scan.frames}
            out[scan.name] = [Sample(frames[r["frame"]].image_path, Pose(r["t"], r["q"]), scan.scene, "teacher",
                                      scan.name)
                              for r in raw[scan.name] if r["accepted"]]
        return out

    @functools.cache  # noqa: B019  (one Bench per command; the rows are read once per teacher)
    def teacher_rows(self, teacher: str) -> dict[str, list[dict]]:
        """`evaluate_teacher`'s rows per inference scan: the labels and, against ground truth, their quality."""
        cache = self.work / f"labels-{self.teacher_key(teacher)}.json"
        with built(cache) as done:
            if not done:
                labels_.label(self, teacher, cache)
            labels_.claim_labels(self, teacher, cache, fresh=not done)
        return json.loads(cache.read_text())

    def evaluate(self, ckpt: Path) -> dict:
        """Held-out errors pooled over the scenes the checkpoint has a head for."""
        from server.training.evaluate import evaluate_dataset
        from shared.checkpoint import load_checkpoint

        model, manifest = load_checkpoint(ckpt)
        scenes = [s for s in self.scenes() if s in model.scenes]
        return evaluate_dataset(model, self.dataset, manifest["preprocess"], self.seed, scenes=scenes)

    @functools.cache  # noqa: B019  (a sweep row that is the main run is evaluated once)
    def condo(self, teacher: str, multiplier: float = 1.0, replay_fraction: float = 1.0) -> dict[str, Any]:
        """One round per step of the reveal schedule; evaluation after each (paper Fig. 7).

        N (the budget) is the number of images a step reveals, also those the teacher rejects. The bounded
        replay buffer is the paper's: a fixed capacity, ``fraction`` of all samples the run will have fed it
        (S, then each step's labels). A buffer of fraction 1 samples exactly as the unbounded S ∪ Δ does, so
        it is the unbounded run; likewise the full budget. So a sweep's default row is the main run, by its tag."""
        from server.training.replay import ReservoirBuffer
        from server.training.rounds import run_round
        from server.training.samples import samples_from_frames
        from shared.checkpoint import read_manifest

        tag = f"condo-{self.label_key(teacher)}" + (f"-budget{multiplier:g}" if multiplier != 1 else "") + \
            (f"-replay{replay_fraction:g}" if replay_fraction != 1 else "")
        labels = self.teacher_labels(teacher)
        parent = self.train_only()
        labelled, pool = self.labelled(self.scenes()[:1]), []
        steps = [(kind, what, labels[what.name] if kind == "scan" else
                  samples_from_frames([f for f in self.split.train if f.scene == what])) for kind, what in self.steps()]
        buffer = None
        if replay_fraction != 1:
            total = len(labelled) + sum(len(new) for _, _, new in steps)
            buffer = ReservoirBuffer.for_stream(replay_fraction, total, seed=self.seed)
            buffer.update(labelled)
        rounds = [{"round": 0, "scan": None, "iterations": 0, "checkpoint": parent,
                   "evaluation": self.evaluate(parent)}]
        for k, (kind, what, new) in enumerate(steps, start=1):
            name = scenes_.step_name((kind, what))
            num_new = len(new) if kind == "scene" else len(self.split.revealed_of(what.name))
            out = self.models / tag / f"round-{k}"
            if buffer is not None:
                buffer.update(new)
                data, extra = list(buffer.items), []
            elif kind == "scene":
                labelled = labelled + new
                data, extra = labelled, pool
            else:
                pool = pool + new
                data, extra = labelled, pool
            with built(out, out / "manifest.json") as done:
                if not done:
                    with progress_bar(f"ConDo {tag} round {k} ({name})", None, not self.quiet) as update:
                        conf = {"budget_multiplier": multiplier, "seed": self.seed + k,
                                "threads": self.train_conf.get("threads", 1)}
                        with self.timer(tag):
                            run_round(parent, data, extra, num_new, out, conf, update)
            rounds.append({"round": k, "scan": name, "num_new": num_new, "num_labels": len(new),
                           "num_samples": len(data) + len(extra), "checkpoint": out,
                           "iterations": read_manifest(out)["iterations"], "evaluation": self.evaluate(out)})
            parent = out
        return {"final": parent, "rounds": rounds, "iterations": sum(r["iterations"] for r in rounds)}

    def retrain_sets(self, samples: list) -> tuple[list, list]:
        """(what a Re-train from scratch on ``samples`` trains on, what it early-stops on): S's validation
        chunks (ground truth) and the samples in the inference scans' validation chunks, with the labels
        they carry (so Re-train with teacher labels never early-stops on ground truth of Δ)."""
        from server.training.samples import samples_from_frames

        held_back = {f.image_path for f in self.split.revealed_validation}
        scenes = {s.scene for s in samples}
        return ([s for s in samples if s.image_path not in held_back],
                samples_from_frames([f for f in self.split.validation if f.scene in scenes]) +
                [s for s in samples if s.image_path in held_back])

    def retrain_cap(self, samples: list) -> int:
        """The budget rule's iterations for a converged Re-train on ``samples`` (bench/condo_compute.py)."""
        from shared.checkpoint import read_manifest

        train_only = read_manifest(self.train_only())
        return compute.retrain_cap(train_only["budget_b"], len(self.retrain_sets(samples)[0]),
                                   self.train_conf.get("batch_size", train_only["batch_size"]),
                                   train_only["iterations"])

    def retrain(self, tag: str, samples: list, conf: dict) -> Path:
        """From scratch on S ∪ Δ, capped by the budget rule unless ``conf`` sets ``max_iters``.

        Early stopping may not end it before the iteration at which Train-only converged, nor before its
        learning rate has annealed (the care Train-only gets): more data should not need fewer iterations; a
        noisy validation dip once stopped a posetransformer Re-train at 3000 where its Train-only had needed
        5200, and the half-cap floor let office-loop posenet Re-trains stop at 6800 of 13 334 at half the base
        rate, with training scans worse than Train-only's (docs/results.md)."""
        from server.training.train import train_samples
        from shared.checkpoint import read_manifest

        out = self.models / tag
        floor = read_manifest(self.train_only())["iterations"]  # Train-only first: never under this stage's lock
        cap = conf["max_iters"] if "max_iters" in conf else self.retrain_cap(samples)
        conf = {"min_iters": compute.min_iters(cap, self._warmup(), floor), **conf, "max_iters": cap}

        def train():
            train_set, validation = self.retrain_sets(samples)
            with progress_bar(f"Re-train {tag}", cap, not self.quiet) as update, self.timer(tag):
                train_samples(train_set, validation, out, {**self.train_conf, **conf, "arch": self.arch}, update)

        return self._from_scratch(out, conf["min_iters"], train)

    def retrain_gt(self) -> Path:
        """Re-train with GT, the upper bound: from scratch on S ∪ Δ with ground truth for every revealed frame."""
        return self.retrain("retrain_gt", self.ground_truth_after(), {})

    def retrain_teacher(self, teacher: str) -> Path:
        """From scratch on S ∪ Δ with the teacher's labels (``--retrain-teacher``)."""
        pool = [x for scan_labels in self.teacher_labels(teacher).values() for x in scan_labels]
        return self.retrain(f"retrain_teacher-{self.label_key(teacher)}", self.labelled() + pool, {})

    def ground_truth_pool(self) -> list:
        """Δ with ground truth: every revealed frame of every inference scan."""
        from server.training.samples import samples_from_frames

        return samples_from_frames(self.split.revealed)
