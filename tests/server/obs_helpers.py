"""Helpers of the observability tests (tests/server/test_metrics.py, test_logging.py): real `condo`
processes, copies of the session's bootstrapped smoke scene (tests/conftest.py), Prometheus parsing."""

from __future__ import annotations

import shutil
from pathlib import Path

import processes
from processes import condo, start, stop  # noqa: F401  (re-exported for the tests)
from prometheus_client.parser import text_string_to_metric_families

from condo.demo.services import free_port, wait_for  # noqa: F401  (re-exported for the tests)

CLIENT, ADMIN, METRICS = "client-obs", "admin-obs", "metrics-obs"
def condo_env(data_dir: Path, **overrides: str) -> dict[str, str]:
    return processes.condo_env(data_dir, CLIENT, ADMIN, CONDO_METRICS_TOKEN=METRICS, **overrides)


def bootstrapped_copy(tmp_path_factory, bootstrapped: Path) -> Path:
    """A private copy of the session's bootstrapped data dir (`condo db upgrade` + `condo scene init smoke`)."""
    copy = tmp_path_factory.mktemp("obs-data") / "data"
    shutil.copytree(bootstrapped, copy)
    return copy


def samples(text: str) -> dict[tuple[str, tuple], float]:
    """Prometheus text -> {(sample name, sorted label pairs): value}."""
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


def value(parsed: dict, name: str, **labels: str) -> float | None:
    return parsed.get((name, tuple(sorted(labels.items()))))


def total(parsed: dict, name: str, **labels: str) -> float:
    """The sum of ``name`` over every series whose labels include ``labels``."""
    return sum(v for (n, pairs), v in parsed.items() if n == name and set(labels.items()) <= set(pairs))
