"""Fixtures of the worker tests: a private copy of the session's bootstrapped data dir (`condo db upgrade` +
`condo scene init` on the smoke dataset: the session fixture `bootstrapped` of tests/conftest.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest


@pytest.fixture
def data_dir(bootstrapped, tmp_path) -> Path:
    """A private copy of the bootstrapped data dir (scene rows point at the shared, read-only dataset)."""
    copy = tmp_path / "data"
    shutil.copytree(bootstrapped, copy)
    return copy
