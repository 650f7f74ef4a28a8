"""Fixtures of the worker tests: a bootstrapped data dir (`condo db upgrade` + `condo scene init`) on the
smoke dataset (the session fixture `smoke_dataset` of tests/conftest.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from worker_helpers import MAX_ITERS, condo, condo_env


@pytest.fixture(scope="session")
def bootstrapped(tmp_path_factory, smoke_dataset) -> Path:
    """A data dir after `condo db upgrade` and `condo scene init smoke ... --max-iters 30` (version 1)."""
    data_dir = tmp_path_factory.mktemp("bootstrapped") / "data"
    env = condo_env(data_dir)
    condo("db", "upgrade", env=env)
    out = condo("scene", "init", "smoke", str(smoke_dataset), "--arch", "posenet", "--max-iters", str(MAX_ITERS),
                env=env)
    assert "published version 1" in out.stdout
    return data_dir


@pytest.fixture
def data_dir(bootstrapped, tmp_path) -> Path:
    """A private copy of the bootstrapped data dir (scene rows point at the shared, read-only dataset)."""
    copy = tmp_path / "data"
    shutil.copytree(bootstrapped, copy)
    return copy
