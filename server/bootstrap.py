"""Bootstrapping a scene (`condo scene init`): teacher map + Train-only model, published as version 1.

Each stage skips work already done (map file present, checkpoint manifest present), so an interrupted
init is simply run again.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from server.core.config import Settings
from server.core.db import Database
from server.store import registry
from server.store.objects import model_store
from server.store.tables import ModelVersionRow, Scene, stored_path

logger = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "arch": "posenet",
    "teacher": "hloc",  # server.teacher.teachers.TEACHERS
    "teacher_conf": {},  # passed to load_teacher
    "map_conf": {},  # passed to build_map
    "train_conf": {},  # passed to train_model (max_iters, backbone, seed, ...)
    "track": None,  # the rounds' track check (`server.teacher.track` overrides, {} = its defaults); None: off
}


class SceneError(ValueError):
    """A scene that cannot be created as asked."""


def register_scene(db: Database, name: str, dataset_dir: Path, *, teacher_kind: str, map_path: Path | None,
                   arch: str, teacher_conf: dict | None = None, conf: dict | None = None,
                   split_seed: int = 0, settings: Settings | None = None) -> Scene:
    """Insert (or update) the scene row: where its dataset, teacher and map are.

    With ``settings`` the paths are stored relative to ``settings.datasets_dir`` (dataset) and
    ``settings.data_dir`` (map) when they lie under them, so every host with the same settings (a shared
    volume mounted at the same place, or not) finds them; without, or outside those roots, absolute."""
    def keep(path: Path, root: Path | None) -> str:
        return stored_path(path, root) if root is not None else str(Path(path).resolve())

    dataset_root = settings.datasets_dir if settings is not None else None
    data_dir = settings.data_dir if settings is not None else None
    with db.write() as s:
        row = s.get(Scene, name)
        if row is None:
            row = Scene(name=name)
            s.add(row)
        row.dataset_dir = keep(dataset_dir, dataset_root)
        row.teacher_kind, row.arch = teacher_kind, arch
        row.map_path = keep(map_path, data_dir) if map_path else ""
        row.teacher_conf, row.conf = dict(teacher_conf or {}), dict(conf or {})
        row.split_seed = split_seed
        s.flush()
        s.expunge(row)
        return row


def init_scene(settings: Settings, db: Database, name: str, dataset_dir: Path,
               conf: dict[str, Any] | None = None, progress=None) -> ModelVersionRow:
    """Build the map and the Train-only model of scene ``name`` of a labelled dataset; publish v1."""
    from server.data.scans import load_dataset
    from server.teacher.teachers import MAP_TEACHERS, build_map
    from server.training.train import train_model

    conf = {**default_conf, **(conf or {})}
    dataset = load_dataset(Path(dataset_dir))
    if name not in dataset.scenes:
        if len(dataset.scenes) == 1:
            logger.info("dataset scene %r served as scene %r", dataset.scenes[0], name)
        else:
            raise SceneError(f"{dataset_dir} has scenes {dataset.scenes}, not {name!r}")
    data_scene = name if name in dataset.scenes else dataset.scenes[0]
    with db.session() as s:
        if registry.versions(s, name):
            raise SceneError(f"scene {name!r} already has published versions; it is initialised")

    scene_dir = settings.scene_dir / name
    scene_dir.mkdir(parents=True, exist_ok=True)
    split_seed = int(conf["train_conf"].get("split_seed", 0))  # one split for the map, S, validation and the gate
    map_path = None
    if conf["teacher"] in MAP_TEACHERS:
        map_path = scene_dir / "teacher-map.npz"
        if not map_path.is_file():
            logger.info("building the teacher map of %s", name)
            map_path = Path(build_map(dataset, map_path, scene=data_scene, conf=conf["map_conf"],
                                      split_seed=split_seed))
    ckpt_dir = scene_dir / "train-only"
    if not (ckpt_dir / "manifest.json").is_file():
        logger.info("training the Train-only %s model of %s", conf["arch"], name)
        train_model(dataset, conf["arch"], ckpt_dir,
                    {"scene": data_scene, **conf["train_conf"], "split_seed": split_seed}, progress)
    register_scene(db, name, dataset.root, teacher_kind=conf["teacher"], map_path=map_path, arch=conf["arch"],
                   teacher_conf=conf["teacher_conf"], split_seed=split_seed,
                   conf={"data_scene": data_scene} | ({"track": conf["track"]} if conf["track"] is not None else {}),
                   settings=settings)
    from shared.checkpoint import read_manifest

    metrics = read_manifest(ckpt_dir).get("metrics", {})
    with db.write() as s:
        row = registry.publish(s, model_store(settings), name, ckpt_dir, parent=None, metrics=metrics,
                               signing_key=settings.signing_key_path, create_key=settings.signing_key is None)
        s.expunge(row)
    return row

