"""Session fixtures shared by every test package: the smoke dataset, a Train-only model on it, and a data dir
bootstrapped by the real commands."""

from __future__ import annotations

import hashlib
import os
import shutil
import uuid
from pathlib import Path

import pytest
from session import built_once, once_per_session

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
# few iterations at the default 160x120 input: a real but cheap Train-only model (about a minute on one core)
SMOKE_TRAIN_CONF = {"max_iters": 300, "batch_size": 16, "eval_every": 100, "patience": 3, "onnx": True}


def _generator_fingerprint() -> str:
    """The dataset cache is keyed by the generator's source, so a changed generator regenerates."""
    digest = hashlib.sha256()
    for path in sorted((REPO / "server" / "data" / "synth").glob("*.py")):
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


@pytest.fixture(scope="session")
def smoke_dataset(request) -> Path:
    """The smoke preset (seed 0), generated once per generator version into pytest's cache, which the test
    workers share (`session.built_once`)."""
    from server.data.synth import generate

    cache = Path(request.config.cache.mkdir(f"condo-smoke-{_generator_fingerprint()}"))
    return built_once(cache / "smoke", lambda path: generate("smoke", path, seed=0))


@pytest.fixture(scope="session")
def smoke_checkpoint(tmp_path_factory, smoke_dataset) -> Path:
    """A short Train-only posenet on the smoke training scans (read-only for tests: copy before writing)."""
    from server.data.scans import load_dataset
    from server.training.train import train_model

    def build(path: Path) -> None:
        train_model(load_dataset(smoke_dataset), "posenet", path / "v1", SMOKE_TRAIN_CONF)

    return once_per_session(tmp_path_factory, "smoke-ckpt", build) / "v1"


@pytest.fixture(scope="session")
def bootstrapped(tmp_path_factory, smoke_dataset) -> Path:
    """A data dir after `condo db upgrade` and `condo scene init smoke ... --max-iters 30 --features sift`
    (version 1), made once by real processes; read-only for tests (copy it: the worker tests' `data_dir`,
    `obs_helpers`)."""
    from processes import condo, condo_env

    def build(path: Path) -> None:
        env = condo_env(path / "data", "client-bootstrap", "admin-bootstrap")  # tokens live in the env
        condo("db", "upgrade", env=env)
        # SIFT, half the default teacher's CPU per label: these tests are about the server, not the teacher
        out = condo("scene", "init", "smoke", str(smoke_dataset), "--arch", "posenet", "--max-iters", "30",
                    "--features", "sift", env=env)
        assert "published version 1" in out.stdout

    return once_per_session(tmp_path_factory, "bootstrapped", build) / "data"


@pytest.fixture(scope="session")
def postgres_server():
    """A throwaway PostgreSQL server on loopback for the session (tests/pg/pg_server.py), started by the
    first test that asks for it. Skips without the binaries or psycopg, unless CONDO_REQUIRE_POSTGRES=1."""
    from pg.pg_server import REQUIRE_ENV, PostgresServer, unavailable_reason

    reason = unavailable_reason()
    if reason is not None:
        if os.environ.get(REQUIRE_ENV) == "1":
            pytest.fail(f"{REQUIRE_ENV}=1 but {reason}")
        pytest.skip(reason)
    server = PostgresServer().start()
    yield server
    server.stop()


# --- a headless Chromium for the browser checks (the demo report, the /admin page) ---------------------

# Where Debian, Ubuntu, Google's packages and Puppeteer's chrome-headless-shell put a headless Chromium
# (bench/report_screenshot.sh looks the same way).
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "headless_shell",
            "chrome-headless-shell")


def find_browser() -> str | None:
    """$CONDO_BROWSER if set, else the first of BROWSERS on PATH (bench/report_screenshot.sh looks the same way)."""
    if os.environ.get("CONDO_BROWSER"):
        return shutil.which(os.environ["CONDO_BROWSER"])
    return next((path for name in BROWSERS if (path := shutil.which(name))), None)


@pytest.fixture
def browser() -> str:
    """The headless browser; skipped without one, except under CONDO_REQUIRE_BROWSER=1 (CI), where it fails."""
    found = find_browser()
    if found is None:
        message = f"no headless Chromium on PATH (looked for {', '.join(BROWSERS)}): apt-get install -y chromium"
        if os.environ.get("CONDO_REQUIRE_BROWSER") == "1":
            pytest.fail(f"{message}; CONDO_REQUIRE_BROWSER=1 (.ci/run) does not allow skipping the browser check")
        pytest.skip(message)
    return found


@pytest.fixture(params=["sqlite", "postgres"])
def db_url(request, tmp_path) -> str:
    """A fresh database at head on the parametrised backend (the postgres case needs `postgres_server`)."""
    from server.core.db import upgrade

    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'data' / 'condo.db'}"
        upgrade(url)
        return url
    return request.getfixturevalue("postgres_server").migrated_database(f"t_{uuid.uuid4().hex[:12]}")
