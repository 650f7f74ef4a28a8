"""Test artifacts built once and read by every pytest-xdist worker (`make test` runs two)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from shared.durable import built


def built_once(path: Path, build) -> Path:
    """``path`` as ``build(path)`` fills it, built by whichever process takes its lock first (`built`); the
    others wait, then read the finished directory. ``PATH.done`` marks it finished, so a build torn by a
    dying worker (its lock is released when the process ends) is built again by the next one."""
    done = path.with_name(path.name + ".done")
    with built(path, done) as finished:
        if not finished:
            shutil.rmtree(path, ignore_errors=True)
            path.mkdir(parents=True)
            build(path)
            done.touch()
    return path


def once_per_session(tmp_path_factory, name: str, build) -> Path:
    """A directory ``build(path)`` fills once for the whole test session: under pytest-xdist in the session's
    common temp dir (the parent of every worker's basetemp), shared by the workers (`built_once`); without
    it in this process's temp dir. Read-only for tests, as every session fixture."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        path = tmp_path_factory.mktemp(name)
        build(path)
        return path
    return built_once(tmp_path_factory.getbasetemp().parent / name, build)
