"""`condo serve`, `condo worker`, `condo db upgrade`, `condo scene init`: run and set up the server."""

from __future__ import annotations

import json
import os
from pathlib import Path

import typer

from condo.commands.ml import check_model_options
from condo.commands.teacher import check_features
from condo.errors import fail, requires
from condo.progress import deferred_progress_bar, stage
from condo.settings import server_settings
from server.training import MAX_ITERS

db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)
scene_app = typer.Typer(help="Scenes the server serves.", no_args_is_help=True)


def _logging(level: str, fmt: str = "text") -> None:
    """stderr logs: text, or one JSON object per line with request / worker ids (CONDO_LOG_FORMAT=json)."""
    from server.core.logging import configure

    configure(level, fmt)


def serve(host: str = typer.Option("127.0.0.1", help="interface to bind"),
          port: int = typer.Option(8000, help="TCP port"),
          workers: int = typer.Option(1, help="server processes sharing the port (uvicorn workers); each has "
                                             "its own group-commit writer, the database orders their writes"),
          log_level: str = typer.Option("info")) -> None:
    """Run the HTTP API (uvicorn). Needs a database at head: run `condo db upgrade` first."""
    if workers < 1:
        fail(f"--workers must be at least 1, not {workers}")
    with requires("server"):
        import uvicorn

        from server.api.app import create_app
        from server.core.config import server_options
        from server.core.db import DatabaseNotAtHead

    settings = server_settings()
    _logging(log_level, settings.log_format)
    try:
        app = create_app(settings)  # also with several workers: a bad database is refused before they start
    except DatabaseNotAtHead as e:
        fail(str(e))
    # json: uvicorn's own loggers (access lines included) go through our root handler, not its config
    extra = {"log_config": None} if settings.log_format == "json" else {}
    if workers == 1:
        uvicorn.run(app, host=host, port=port, log_level=log_level.lower(), **server_options(), **extra)
        return
    app.state.db.dispose()  # only the check's: each worker process opens its own
    os.environ[_WORKER_LOG_LEVEL] = log_level  # read by `worker_app` in each spawned process
    uvicorn.run(f"{__name__}:worker_app", factory=True, workers=workers, host=host, port=port,
                log_level=log_level.lower(), **server_options(), **extra)


_WORKER_LOG_LEVEL = "CONDO_SERVE_LOG_LEVEL"


def worker_app():
    """The app of one of `condo serve --workers N`'s processes (uvicorn imports this in each)."""
    from server.api.app import create_app

    settings = server_settings()
    _logging(os.environ.get(_WORKER_LOG_LEVEL, "info"), settings.log_format)
    return create_app(settings)


def worker(log_level: str = typer.Option("info"),
           healthcheck: bool = typer.Option(False, "--healthcheck",
                                            help="exit 0 if a worker beat in the last 60 s, else 1")) -> None:
    """Run the background worker: label uploads, run budgeted rounds, publish gated versions."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy is imported (see docs/server.md)
    import signal
    import threading

    with requires("server"):
        from server.core.db import DatabaseNotAtHead
        from server.worker import Worker, worker_alive

    if healthcheck:
        raise typer.Exit(0 if worker_alive(server_settings()) else 1)

    settings = server_settings()
    _logging(log_level, settings.log_format)
    try:  # pycolmap's glog installs a failure handler on SIGTERM at import: import it first, then ours wins
        import pycolmap  # noqa: F401
    except ImportError:
        pass
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        w = Worker(settings)
    except DatabaseNotAtHead as e:
        fail(str(e))
    try:
        w.run(stop)
    except KeyboardInterrupt:
        pass


@db_app.command("upgrade")
def db_upgrade(revision: str = typer.Argument("head", help="target revision")) -> None:
    """Create or migrate the database named by CONDO_DATABASE_URL (default: SQLite in CONDO_DATA_DIR)."""
    with requires("server"):
        from server.core.db import Database, current_revision, upgrade

    settings = server_settings()
    _logging("info", settings.log_format)
    upgrade(settings.db_url, revision)
    db = Database(settings.db_url)
    typer.echo(f"database at revision {current_revision(db.engine)}")
    db.dispose()


SCENE_NAME = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}"


def check_teacher(kind: str, conf_text: str) -> dict:
    """The teacher kind and its JSON settings, checked the way the worker will load them (exit 2 if not).

    Teachers that need a map (hloc, retrieval) are only checked by name: their map is built by init."""
    with requires("server"):
        from server.teacher.teachers import MAP_TEACHERS, TEACHERS, TeacherError, load_teacher

    if kind not in TEACHERS:
        fail(f"unknown teacher {kind!r}; choose one of {', '.join(TEACHERS)}")
    try:
        conf = json.loads(conf_text)
    except json.JSONDecodeError as e:
        fail(f"--teacher-conf is not JSON: {e}")
    if not isinstance(conf, dict):
        fail(f"--teacher-conf must be a JSON object, not {conf_text!r}")
    if kind not in MAP_TEACHERS:
        try:
            load_teacher(kind, conf=conf)
        except (TeacherError, ValueError, OSError) as e:
            fail(f"teacher {kind!r}: {e}")
    return conf


@scene_app.command("init")
def scene_init(scene: str = typer.Argument(..., help="scene name (the URL path segment)"),
               data_dir: Path = typer.Argument(..., help="labelled dataset (7-Scenes layout / condo.json)"),
               arch: str = typer.Option("posenet", help="posenet | posetransformer"),
               max_iters: int = typer.Option(MAX_ITERS, help="cap of the initial training's iterations"),
               backbone: str = typer.Option("small", help="small | resnet-tiny | lite0 | auto"),
               teacher: str = typer.Option("hloc", help="teacher kind: hloc | retrieval | external | ..."),
               teacher_conf: str = typer.Option("{}", help="teacher settings as JSON"),
               features: str = typer.Option(None, "--features", help="local features of the teacher's map and its "
                                            "queries: xfeat+sift (the default: labels night and heavy snow) | sift "
                                            "(half the CPU per label, fails at night) | xfeat; docs/teacher.md"),
               seed: int = typer.Option(0, help="seed of training and of the held-out split"),
               track: bool = typer.Option(False, "--track", help="rounds check each label against the same "
                                          "client's neighbouring labels in time (uploads with client_id and "
                                          "captured_at): off-track labels corrected, refused frames between good "
                                          "ones filled, the rest rejected; docs/teacher.md, 'the track check'"),
               as_json: bool = typer.Option(False, "--json", help="print the published version as JSON")) -> None:
    """Build the scene's teacher map and Train-only model, and publish it as version 1.

    Every argument is checked before any work starts; progress goes to stderr (also with --json)."""
    import re

    if not re.fullmatch(SCENE_NAME, scene):
        fail(f"scene name {scene!r}: use letters, digits, '_', '-', '.' (at most 64)")
    check_model_options(arch, backbone, max_iters)
    tconf = check_teacher(teacher, teacher_conf)
    features = check_features(features)
    if not data_dir.is_dir():
        fail(f"{data_dir} is not a directory")
    with requires("server"):
        from server.bootstrap import SceneError, init_scene
        from server.core.db import Database, DatabaseNotAtHead, check_at_head
        from server.data.scans import DatasetError
        from server.teacher.teachers import MAP_TEACHERS

    settings = server_settings()
    _logging("info", settings.log_format)  # init_scene logs each stage (map, Train-only, publish) on stderr
    db = Database(settings.db_url)
    try:
        check_at_head(db.engine)
        stage(f"scene {scene}: " + (f"{teacher} teacher map, then " if teacher in MAP_TEACHERS else "")
              + f"Train-only {arch} ({max_iters} iterations at most), then publish version 1")
        with deferred_progress_bar(f"Train-only {arch}") as update:
            row = init_scene(settings, db, scene, data_dir,
                             {"arch": arch, "teacher": teacher, "teacher_conf": tconf,
                              "map_conf": {"features": features},
                              "train_conf": {"max_iters": max_iters, "backbone": backbone, "seed": seed,
                                             "split_seed": seed}, "track": {} if track else None},
                             progress=update)
    except (DatabaseNotAtHead, SceneError, DatasetError, ValueError) as e:
        fail(str(e))
    finally:
        db.dispose()
    if as_json:
        typer.echo(json.dumps({"scene": scene, "version": row.version, "sha256": row.sha256, "arch": arch,
                               "backbone": backbone, "teacher": teacher,
                               "features": features if teacher in MAP_TEACHERS else None}, indent=2))
    else:
        typer.echo(f"scene {scene}: published version {row.version} (sha256 {row.sha256})")


def register(app: typer.Typer) -> None:
    from condo.commands import admin_local

    db_app.command("backup")(admin_local.backup)
    app.command("serve")(serve)
    app.command("worker")(worker)
    app.add_typer(db_app, name="db")
    app.add_typer(scene_app, name="scene")
