"""Session fixtures: the smoke preset (shared, generated once) and the teacher maps built from it by the CLI
(SIFT, XFeat, XFeat + SIFT = the default), each once per session.

The map leaves out the training scans' held-out frames (the default of `condo teacher build-map`), so those
frames are honest
queries: clean images the map has never seen.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
from session import once_per_session  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from server.data.scans import Dataset, load_dataset, split  # noqa: E402


@pytest.fixture(scope="session")
def smoke_dir(smoke_dataset) -> Path:
    """The shared smoke preset (tests/conftest.py: generated once per generator version, cached)."""
    return smoke_dataset


@pytest.fixture(scope="session")
def smoke(smoke_dir) -> Dataset:
    return load_dataset(smoke_dir)


@pytest.fixture(scope="session")
def smoke_map(smoke_dir, tmp_path_factory) -> Path:
    """The smoke map with SIFT features (`build-map --features sift`; the default is xfeat+sift)."""
    return _build_map(smoke_dir, tmp_path_factory, "sift")


@pytest.fixture(scope="session")
def heldout_frames(smoke):
    """Held-out frames of the training scans (clean conditions, not in the map)."""
    return split(smoke, seed=0).heldout


def _build_map(smoke_dir: Path, tmp_path_factory, features: str | None) -> Path:
    """`condo teacher build-map` once per session (shared by the test workers: tests/conftest.py)."""
    from condo.cli import app

    def build(path: Path) -> None:
        result = CliRunner().invoke(app, ["teacher", "build-map", str(smoke_dir), "--out", str(path / "smoke.npz"),
                                          *(["--features", features] if features else [])])
        assert result.exit_code == 0, result.output

    return once_per_session(tmp_path_factory, "map-" + (features or "default").replace("+", "-"), build) / "smoke.npz"


@pytest.fixture(scope="session")
def xfeat_map(smoke_dir, tmp_path_factory) -> Path:
    """The smoke map with XFeat features (`build-map --features xfeat`)."""
    return _build_map(smoke_dir, tmp_path_factory, "xfeat")


@pytest.fixture(scope="session")
def combined_map(smoke_dir, tmp_path_factory) -> Path:
    """The smoke map of `build-map` without `--features`, so of the default, xfeat+sift: an XFeat map and a
    SIFT map in one file."""
    return _build_map(smoke_dir, tmp_path_factory, None)


@pytest.fixture(scope="session")
def night(smoke):
    """Every 4th frame of smoke's night scan (it breaks SIFT)."""
    scan = smoke.by_role("inference")[1]
    assert scan.conditions["time"] == "night"
    return scan.frames[::4]
