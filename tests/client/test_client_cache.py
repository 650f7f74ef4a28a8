"""The model cache holds only verified versions and starts from the newest one that still verifies."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from client.cache import CacheError, ModelCache
from shared.checkpoint import read_manifest


def version_info(ckpt: Path, version: int) -> dict:
    manifest = read_manifest(ckpt)
    return {"scene": "s", "version": version, "sha256": manifest["weights_sha256"], "created": "",
            "parent": None, "metrics": {}, "files": manifest["files"], "manifest": manifest}


def stage(cache: ModelCache, ckpt: Path) -> Path:
    staging = cache.staging_dir()
    for name in ("weights.pt", "model.onnx"):
        shutil.copyfile(ckpt / name, staging / name)
    return staging


def test_installed_version_is_listed_and_verifies(tmp_path, checkpoints):
    cache = ModelCache(tmp_path, "s")
    directory = cache.install(stage(cache, checkpoints[0]), version_info(checkpoints[0], 3))
    assert directory.name == "v00000003" and cache.versions() == [3]
    found_dir, info = cache.newest_verified()
    assert found_dir == directory and info["version"] == 3


def test_tampered_staging_is_refused_and_never_listed(tmp_path, checkpoints):
    cache = ModelCache(tmp_path, "s")
    staging = stage(cache, checkpoints[0])
    with open(staging / "weights.pt", "r+b") as f:
        f.seek(1000)
        f.write(b"\x00\x01\x02\x03")
    with pytest.raises(CacheError, match="sha256"):
        cache.install(staging, version_info(checkpoints[0], 1))
    assert cache.versions() == [] and cache.newest_verified() is None


def test_newest_corrupted_version_is_removed_and_the_previous_one_used(tmp_path, checkpoints):
    cache = ModelCache(tmp_path, "s")
    cache.install(stage(cache, checkpoints[0]), version_info(checkpoints[0], 1))
    newest = cache.install(stage(cache, checkpoints[1]), version_info(checkpoints[1], 2))
    (newest / "model.onnx").write_bytes(b"rotten")
    directory, info = cache.newest_verified()
    assert info["version"] == 1 and not newest.exists()


def test_prune_keeps_the_newest_versions(tmp_path, checkpoints):
    cache = ModelCache(tmp_path, "s", {"keep_versions": 2})
    for version in (1, 2, 3):
        cache.install(stage(cache, checkpoints[version % 2]), version_info(checkpoints[version % 2], version))
    assert cache.versions() == [2, 3]


def test_unfinished_downloads_are_not_versions(tmp_path, checkpoints):
    cache = ModelCache(tmp_path, "s")
    stage(cache, checkpoints[0])  # a crash mid-download leaves this behind
    assert ModelCache(tmp_path, "s").versions() == []


@pytest.mark.parametrize("scene", ["", "../etc", "a/b", "x" * 200])
def test_unsafe_scene_names_are_refused(tmp_path, scene):
    with pytest.raises(ValueError, match="invalid scene name"):
        ModelCache(tmp_path, scene)
