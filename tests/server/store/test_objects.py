"""The object store interface (server.store.objects), each behaviour on both backends: `LocalStore` on a
temporary directory and `S3Store` against a real S3 HTTP server on loopback (moto's server process; why
that one: tests/server/store/conftest.py). The S3 cases skip when it cannot start, unless CONDO_REQUIRE_S3=1.
"""

from __future__ import annotations

import hashlib
import os

import pytest

from server.bootstrap import register_scene
from server.core.config import Settings
from server.core.db import Database, upgrade
from server.store import integrity, registry
from server.store.blobs import blob_path, put_blob
from server.store.objects import LocalStore, S3Store, open_store, s3_client, sha256_of


@pytest.fixture(params=["local", "s3"])
def settings(request, tmp_path) -> Settings:
    """Settings of each backend (the S3 one on a fresh bucket of the test server)."""
    if request.param == "local":
        return Settings(data_dir=tmp_path / "data", _env_file=None)
    endpoint, bucket = request.getfixturevalue("s3_endpoint"), request.getfixturevalue("s3_bucket")
    return Settings(data_dir=tmp_path / "data", store="s3", s3_bucket=bucket, s3_prefix="deploy/a",
                    s3_endpoint_url=endpoint, _env_file=None)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """A real, untrained posenet checkpoint of scene 'lab' (weights + manifest)."""
    from shared.checkpoint import save_checkpoint
    from shared.models.apr import build_model
    from shared.preprocess import default_conf

    out = tmp_path_factory.mktemp("ckpt") / "ckpt"
    save_checkpoint(build_model("posenet", backbone="small", scenes=["lab"], pretrained=False), out,
                    default_conf, onnx=False)
    return out


@pytest.fixture
def db_with_scene(settings):
    """A migrated SQLite database with scene 'lab' registered."""
    upgrade(settings.db_url)
    db = Database(settings.db_url)
    register_scene(db, "lab", settings.data_dir, teacher_kind="hloc", map_path=None, arch="posenet")
    yield db
    db.dispose()


@pytest.fixture
def store(settings):
    return open_store(settings, "blobs")


def test_put_then_get_returns_the_bytes(store):
    store.put("ab/cd/x.jpg", b"\xff\xd8 jpeg bytes")
    assert store.get("ab/cd/x.jpg") == b"\xff\xd8 jpeg bytes"
    info = store.stat("ab/cd/x.jpg")
    assert info.size == 13 and info.key == "ab/cd/x.jpg" and store.exists("ab/cd/x.jpg")


def test_a_missing_key_is_file_not_found(store):
    assert store.stat("no/such.jpg") is None and not store.exists("no/such.jpg")
    with pytest.raises(FileNotFoundError):
        store.get("no/such.jpg")
    with pytest.raises(FileNotFoundError):
        store.materialise("no/such.jpg")
    store.delete("no/such.jpg")  # deleting what is not there is not an error


def test_delete_removes_the_object(store):
    store.put("a/b.bin", b"1")
    store.delete("a/b.bin")
    assert not store.exists("a/b.bin")


def test_move_renames_the_object_and_a_missing_source_is_file_not_found(store):
    store.put("ab/x.jpg", b"bytes")
    store.move("ab/x.jpg", "ab/x.jpg.tomb")
    assert not store.exists("ab/x.jpg") and store.get("ab/x.jpg.tomb") == b"bytes"
    with pytest.raises(FileNotFoundError):
        store.move("ab/x.jpg", "ab/y.jpg")


def test_put_file_streams_a_file_and_sha256_matches(store, tmp_path):
    data = os.urandom(3 << 20)  # several read chunks
    (tmp_path / "w.pt").write_bytes(data)
    store.put_file("lab/v1/weights.pt", tmp_path / "w.pt")
    assert sha256_of(store, "lab/v1/weights.pt") == hashlib.sha256(data).hexdigest()


def test_list_and_children_see_one_prefix(store):
    for key in ("lab/v1/a", "lab/v1/b", "lab/v2/a", "other/v1/a"):
        store.put(key, key.encode())
    assert sorted(i.key for i in store.list("lab/")) == ["lab/v1/a", "lab/v1/b", "lab/v2/a"]
    assert store.children("lab") == {"v1", "v2"}
    assert store.children("nothing") == set()
    store.delete_prefix("lab/v1")
    assert sorted(i.key for i in store.list("")) == ["lab/v2/a", "other/v1/a"]


def test_materialise_gives_a_local_file_with_the_bytes(store, settings):
    store.put("ab/cd/x.png", b"png bytes")
    path = store.materialise("ab/cd/x.png")
    assert path.read_bytes() == b"png bytes"
    if settings.store == "s3":  # a download into the cache dir, not the data dir
        assert path.is_relative_to(settings.store_cache) and not path.is_relative_to(settings.blob_dir)
    else:
        assert path == settings.blob_dir / "ab/cd/x.png"


def test_a_stream_pinned_to_a_stale_etag_is_refused(store):
    store.put("k", b"old")
    etag = store.stat("k").etag
    store.put("k", b"new, longer")
    with pytest.raises(FileNotFoundError):
        b"".join(store.iter_bytes("k", etag=etag))
    assert b"".join(store.iter_bytes("k", etag=store.stat("k").etag)) == b"new, longer"


@pytest.mark.parametrize("key", ["", "/abs", "a/../b", "a\\b", "./a"])
def test_a_key_that_is_not_a_clean_relative_path_is_refused(store, key):
    with pytest.raises(ValueError):
        store.put(key, b"x")


def test_put_blob_is_content_addressed_and_idempotent(store):
    data = b"\xff\xd8" + os.urandom(100)
    sha, rel = put_blob(store, data, "image/jpeg")
    assert (sha, rel) == put_blob(store, data, "image/jpeg")
    assert rel == f"{sha[:2]}/{sha[2:4]}/{sha}.jpg" and store.get(rel) == data
    assert blob_path(store, rel).read_bytes() == data


def test_publish_dir_refuses_a_prefix_that_holds_objects(settings, tmp_path):
    models = open_store(settings, "models")
    models.put("lab/v1/manifest.json", b"{}")
    staging = models.staging_dir("lab") / ".tmp-x"
    staging.mkdir()
    (staging / "manifest.json").write_bytes(b"{}")
    with pytest.raises(OSError):
        models.publish_dir(staging, "lab/v1", last=("manifest.json",))


def test_publish_serves_and_checks_a_version_through_the_store(settings, db_with_scene, tiny_checkpoint):
    """registry.publish into the store, then what serving and the worker read back: the files, the
    signature, a local checkout; a tampered object is refused by the integrity check."""
    models = open_store(settings, "models")
    for expected in (1, 2):
        with db_with_scene.write() as s:
            row = registry.publish(s, models, "lab", tiny_checkpoint, parent=None,
                                   signing_key=settings.signing_key_path, create_key=True)
            s.expunge(row)
        assert row.version == expected
    assert models.children("lab") == {"v1", "v2"}
    weights = registry.file_key(row, "weights.pt")
    assert integrity.verified_object(models, weights, row.sha256) == models.stat(weights).etag
    assert models.get(registry.file_key(row, "manifest.sig"))
    local = registry.local_checkpoint(models, row)
    assert hashlib.sha256((local / "weights.pt").read_bytes()).hexdigest() == row.sha256
    models.put(weights, b"tampered")
    with pytest.raises(integrity.IntegrityError):
        integrity.verified_object(models, weights, row.sha256)
    with db_with_scene.session() as s:
        checked, bad = integrity.verify_all(s, models, open_store(settings, "blobs"))
    assert checked == 2 and [m.what for m in bad] == ["lab v2 weights.pt"]


def test_s3_settings_name_the_bucket_prefix_and_endpoint(s3_endpoint, s3_bucket, tmp_path):
    settings = Settings(data_dir=tmp_path, store="s3", s3_bucket=s3_bucket, s3_prefix="/team/condo/",
                        s3_endpoint_url=s3_endpoint, _env_file=None)
    store = open_store(settings, "models")
    assert isinstance(store, S3Store) and store.prefix == "team/condo/models/"
    store.put("lab/v1/x", b"1")
    keys = [o["Key"] for o in s3_client(s3_endpoint).list_objects_v2(Bucket=s3_bucket)["Contents"]]
    assert keys == ["team/condo/models/lab/v1/x"]


def test_s3_without_a_bucket_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="CONDO_S3_BUCKET"):
        open_store(Settings(data_dir=tmp_path, store="s3", _env_file=None), "blobs")


def test_local_is_the_default_and_keeps_the_data_dir_layout(tmp_path):
    settings = Settings(data_dir=tmp_path, _env_file=None)
    blobs, models = open_store(settings, "blobs"), open_store(settings, "models")
    assert isinstance(blobs, LocalStore) and blobs.root == settings.blob_dir and models.root == settings.model_dir
