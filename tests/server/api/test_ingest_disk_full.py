"""A full disk (ENOSPC) while storing an upload: 507 JSON, nothing half-stored, and the retry works once
there is room. Real full filesystems: small tmpfs mounts (root only; skipped with the reason otherwise)."""

from __future__ import annotations

import subprocess
from contextlib import contextmanager
from pathlib import Path

import pytest
from api_helpers import ADMIN, CLIENT, client_auth, encode
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server.api.app import create_app
from server.bootstrap import register_scene
from server.core.config import Settings
from server.core.db import Database, upgrade
from server.store.tables import IdempotencyKey, Image, Job

URL = "/v1/scenes/lab/images"


@contextmanager
def tmpfs(path: Path, size: str):
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(directory: Path) -> Path:
    """Write a filler file until the filesystem refuses a byte more."""
    filler = directory / "filler"
    with open(filler, "wb", buffering=0) as f:
        for chunk in (1 << 16, 1 << 12, 1 << 9, 1):
            try:
                while True:
                    f.write(b"\0" * chunk)
            except OSError:
                pass
    return filler


def files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def rows(db: Database) -> tuple[int, int, int]:
    with db.session() as s:
        return tuple(s.scalar(select(func.count()).select_from(t)) for t in (Image, Job, IdempotencyKey))


def assert_507(r):
    assert r.status_code == 507, r.text
    body = r.json()
    assert body["error"] == "insufficient_storage" and body["detail"]


def _app(data_dir: Path) -> tuple[Settings, Database, TestClient]:
    settings = Settings(data_dir=data_dir, client_tokens=CLIENT, admin_token=ADMIN, _env_file=None)
    upgrade(settings.db_url)
    db = Database(settings.db_url)
    register_scene(db, "lab", data_dir, teacher_kind="hloc", map_path=None, arch="posenet")
    return settings, db, TestClient(create_app(settings, db))


def refused_then_stored(client: TestClient, db: Database, key: str, make_room, left=lambda: None) -> None:
    """A keyed upload on a full disk is 507 with nothing stored (``left()`` checks the files); once
    ``make_room()`` ran, the same request is stored whole."""
    headers = {**client_auth(), "Content-Type": "image/jpeg", "Idempotency-Key": key}
    jpeg = encode(".jpg", width=160, height=120)
    assert_507(client.post(URL, content=jpeg, headers=headers))
    left()
    assert rows(db) == (0, 0, 0)  # no image row, no job, the key freed
    make_room()
    retry = client.post(URL, content=jpeg, headers=headers)
    assert retry.status_code == 201, retry.text
    assert rows(db) == (1, 1, 1)


def test_blob_disk_full_is_507_and_stores_nothing(tmp_path):
    settings, db, client = _app(tmp_path / "data")
    with tmpfs(settings.blob_dir, "1m") as blobs, client:
        filler = fill(blobs)

        def only_the_filler():
            assert files(blobs) == ["filler"]  # no temporary file, no partial blob

        refused_then_stored(client, db, "full-1", filler.unlink, left=only_the_filler)
    db.dispose()


def test_database_disk_full_is_507_and_commits_nothing(tmp_path):
    data = tmp_path / "data"
    with tmpfs(data, "8m"), tmpfs(data / "blobs", "4m"):
        settings, db, client = _app(data)
        with client:
            assert client.post(URL, content=encode(".jpg", seed=1), headers=client_auth() |
                               {"Content-Type": "image/jpeg"}).status_code == 201
            with db.engine.connect() as conn:  # empty the WAL so the next commit must grow a file
                conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
            filler = fill(data)
            jpeg = encode(".jpg", seed=2)
            r = client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg"})
            assert_507(r)
            filler.unlink()
            assert rows(db) == (1, 1, 0)  # only the first upload
            assert not [f for f in files(data) if ".tmp-" in f]
            retry = client.post(URL, content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg"})
            assert retry.status_code == 201, retry.text
            assert rows(db) == (2, 2, 0)
        db.dispose()


def test_a_disk_full_found_by_the_blob_sync_is_507_and_commits_nothing(tmp_path, monkeypatch):
    """A blob is written without fsync and made durable by a syncfs shared with concurrent uploads; on
    a delayed-allocation filesystem ENOSPC surfaces only there. The row must not commit before it."""
    import errno

    from server.store.objects import LocalStore

    def full(self):
        raise OSError(errno.ENOSPC, "No space left on device (at writeback)")

    _, db, client = _app(tmp_path / "data")
    with client:
        monkeypatch.setattr(LocalStore, "sync", full)
        refused_then_stored(client, db, "sync-1", monkeypatch.undo)
    db.dispose()
