"""Session artifacts shared by the pytest-xdist workers (`make test` runs two): built once, read by all."""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def once_per_session(tmp_path_factory, name: str, build) -> Path:
    """A directory ``build(path)`` fills once for the whole test session. Under pytest-xdist the workers share
    it: the first to take the lock file builds it in the session's common temp dir (the parent of every
    worker's basetemp), the others wait on the lock, then read the finished directory (a worker that died
    mid-build left no ``.done``, so the next one rebuilds). Read-only for tests, as every session fixture."""
    import fcntl

    if not os.environ.get("PYTEST_XDIST_WORKER"):
        path = tmp_path_factory.mktemp(name)
        build(path)
        return path
    path = tmp_path_factory.getbasetemp().parent / name
    with open(f"{path}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file is closed, also if this worker dies
        if not (path / ".done").is_file():
            shutil.rmtree(path, ignore_errors=True)
            path.mkdir()
            build(path)
            (path / ".done").touch()
    return path
