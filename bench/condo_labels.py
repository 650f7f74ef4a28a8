"""The teacher's labels in `condo bench condo`: labelling every inference scan's learnable frames (the
`labels` stage, cached by `Bench.teacher_rows`), their quality against ground truth, and the track check
over them (`server.teacher.track`; each scan stands for one client)."""

from __future__ import annotations

import json
from pathlib import Path

from condo.progress import progress_bar
from shared.durable import built

NOISY_GT = {"sigma_m": 0.3, "sigma_deg": 1.5}  # per axis; about 0.5 m and 2.6° off, many times hloc's error


def teacher_conf(teacher: str) -> dict:
    """The bench's overrides of a teacher's own conf (`load_teacher`)."""
    return {"allow_ground_truth": True, **(NOISY_GT if teacher == "noisy-gt" else {})} if "gt" in teacher else {}


def teacher_record(bench, teacher: str) -> dict:
    """What a teacher's labels depend on besides the dataset and the frames, per scene of ``bench``: the
    teacher's effective conf, defaults included, and a map teacher's map build conf (read from the map's
    header, None while there is no map), as JSON reads them back."""
    from server.teacher.scenemap import read_header
    from server.teacher.teachers import MAP_TEACHERS, effective_conf

    def map_conf(scene: str):
        path = bench.map_path(scene)
        if teacher not in MAP_TEACHERS or not path.is_file():
            return None
        header = read_header(path)
        return {"conf": header.get("conf"), "refine": (header.get("refine") or {}).get("conf")}

    return json.loads(json.dumps({scene: {"conf": effective_conf(teacher, teacher_conf(teacher)),
                                          "map": map_conf(scene)} for scene in bench.scenes()}))


def claim_labels(bench, teacher: str, cache: Path, fresh: bool) -> None:
    """Labels cached at ``cache`` were made by the teacher as it is configured now. Their teacher is recorded
    beside them (``….teacher.json``, per scene) when they are made (``fresh``), or the first time they are
    used after (labels from before this record adopt the teacher they are used with next, and a scene not yet
    recorded is added); a later command whose teacher conf, or map conf, differs for one of its scenes (a
    changed default, e.g. `server.teacher.hloc.default_conf`) exits 2 instead of learning from labels
    another teacher made. Call it under the labels' `built` lock."""
    from condo.errors import fail
    from shared.durable import atomic_write

    record, now = cache.with_suffix(".teacher.json"), teacher_record(bench, teacher)
    stored = {} if fresh or not record.is_file() else json.loads(record.read_text())["scenes"]
    merged = dict(stored)
    for scene, entry in now.items():
        old = stored.get(scene)
        if old is None:
            merged[scene] = entry
            continue
        same_map = None in (old["map"], entry["map"]) or old["map"] == entry["map"]  # None: no map (yet)
        if old["conf"] != entry["conf"] or not same_map:
            key = bench.label_key(teacher)
            fail(f"{cache} holds labels that another teacher conf made for scene {scene!r} (recorded in "
                 f"{record.name}); remove it, {record.name} and what learnt from them (the condo-{key}* and "
                 f"retrain_teacher-{key} folders under {cache.parent}), or pass another --work")
        if old["map"] is None:
            merged[scene] = entry  # the same conf, its map now known
    if merged != stored:
        atomic_write(record, json.dumps({"teacher": teacher, "scenes": merged}, indent=1).encode())


def label(bench, teacher: str, cache: Path) -> None:
    """Label every inference scan's learnable frames of ``bench`` (a `Bench`) with ``teacher`` (its map
    built first) into ``cache``."""
    from server.teacher.accuracy import evaluate_teacher
    from server.teacher.teachers import MAP_TEACHERS, build_map, load_teacher
    from shared.durable import atomic_write

    key = bench.teacher_key(teacher)
    rows: dict[str, list] = {}
    for scene in bench.scenes():
        map_path = None
        if teacher in MAP_TEACHERS:
            map_path = bench.map_path(scene)
            with built(map_path) as done:
                if not done:
                    with progress_bar(f"map {scene}", None, not bench.quiet) as update, bench.timer("map"):
                        build_map(bench.dataset, map_path, scene, {"features": bench.teacher_features},
                                  progress=update, split_seed=bench.seed)
        model = load_teacher(teacher, map_path=map_path, dataset=bench.dataset, conf=teacher_conf(teacher))
        for scan in [s for s in bench.inference_scans() if s.scene == scene]:
            learn = bench.split.revealed_of(scan.name)
            with progress_bar(f"label {scan.name} ({key})", len(learn), not bench.quiet) as update:
                with bench.timer("teacher"):
                    summary = evaluate_teacher(model, learn, bench.dataset.intrinsics,
                                               bench.dataset.scene_extent_m[scene], progress=update)
            rows[scan.name] = summary["rows"]
    atomic_write(cache, json.dumps(rows).encode())


def quality(bench, teacher: str) -> dict:
    """Accepted / wrong-accepted rates and errors of the cached labels, all inference scans together, and
    per scan under ``scans`` (each condition's rates: the teacher's goals are per condition); the same
    after the track check under ``track`` (rejecting off-track labels) and ``track_complete`` (the track
    completing them; both `track_rows`)."""
    from server.teacher.accuracy import summarize_labels

    def rates(rows: list[dict]) -> dict:
        return {k: v for k, v in summarize_labels(rows).items() if k not in ("ms_per_query", "cpu_ms_per_query")}

    def summary(per_scan: dict[str, list[dict]]) -> dict:
        return rates([r for rows in per_scan.values() for r in rows]) | {
            "scans": {scan: rates(rows) for scan, rows in per_scan.items()}}

    return summary(bench.teacher_rows(teacher)) | {
        "track": summary(track_rows(bench, teacher, {"complete": False})),
        "track_complete": summary(track_rows(bench, teacher, {"complete": True}))}


def track_rows(bench, teacher: str, conf: dict | None = None) -> dict[str, list[dict]]:
    """`Bench.teacher_rows` after the track check (`server.teacher.track.complete` with ``conf``; by default
    what `condo scene init --track` does, and so what `condo bench condo --track` learns from; each scan is
    one client whose frames are captured every `FRAME_INTERVAL_S`): a corrected or filled row carries the
    track's pose, ``"track"`` (its kind) and its error against ground truth, judged as `evaluate_teacher`
    judges a label; an off-track label without a track pose (every one, reject-only) becomes a rejection.
    Frames the frame gate found blank (``too_few_features``) are not filled."""
    import numpy as np

    from server.data.synth.trajectory import FRAME_INTERVAL_S
    from server.teacher.accuracy import pose_quality
    from server.teacher.track import REASON, complete, fillable
    from shared.geometry import Pose

    out, labels = {}, bench.teacher_rows(teacher)
    for scan in bench.inference_scans():
        rows = labels[scan.name]
        truth = {f.index: f.pose for f in scan.frames}
        extent = bench.dataset.scene_extent_m[scan.scene]
        kinds, positions, quats = complete(
            np.array([r["frame"] * FRAME_INTERVAL_S for r in rows]),
            np.array([r.get("t", [np.nan] * 3) for r in rows], dtype=np.float64),
            np.array([r.get("q", [1.0, 0.0, 0.0, 0.0]) for r in rows], dtype=np.float64),
            np.array([r["accepted"] for r in rows]),
            np.array([not r["accepted"] and fillable(r["reason"]) for r in rows]), extent, conf)
        done = []
        for r, kind, t, q in zip(rows, kinds, positions, quats, strict=True):
            r = dict(r)
            if kind is None and r["accepted"]:
                r["accepted"], r["reason"] = False, REASON
            elif kind in ("corrected", "filled"):
                r.update(accepted=True, reason=None, track=kind, **pose_quality(Pose(t, q), truth[r["frame"]], extent))
            done.append(r)
        out[scan.name] = done
    return out
