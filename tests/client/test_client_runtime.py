"""ONNX Runtime and torch run the same checkpoint to the same pose (the client may use either)."""

from __future__ import annotations

import numpy as np
import pytest

from client.runtime import ModelLoadError, load_runtime
from shared.checkpoint import read_manifest
from shared.preprocess import preprocess


@pytest.mark.parametrize("arch", ["posenet", "posetransformer"])
def test_onnx_and_torch_agree_to_1e_4(arch, checkpoints, checkpoint_factory, image_bgr):
    ckpt = checkpoints[0] if arch == "posenet" else checkpoint_factory(3, arch)
    manifest = read_manifest(ckpt)
    rng = np.random.default_rng(1)
    batch = np.stack([preprocess(image_bgr, manifest["preprocess"]),
                      preprocess(rng.integers(0, 256, image_bgr.shape, dtype=np.uint8), manifest["preprocess"])])
    t_onnx, q_onnx = load_runtime(ckpt, manifest, conf={"backend": "onnx"}).run(batch)
    t_torch, q_torch = load_runtime(ckpt, manifest, conf={"backend": "torch"}).run(batch)
    t_eager, q_eager = load_runtime(ckpt, manifest, conf={"backend": "torch", "torch_jit": False}).run(batch)
    assert t_onnx.shape == (2, 3) and q_onnx.shape == (2, 4)
    np.testing.assert_allclose(t_onnx, t_torch, atol=1e-4)
    np.testing.assert_allclose(q_onnx, q_torch, atol=1e-4)
    np.testing.assert_allclose(t_eager, t_torch, atol=1e-5)  # the frozen TorchScript path changes nothing
    np.testing.assert_allclose(q_eager, q_torch, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(q_onnx, axis=1), 1.0, atol=1e-5)
    assert (q_onnx[:, 0] >= 0).all() and (q_torch[:, 0] >= 0).all()


def test_auto_prefers_onnx_runtime(checkpoints):
    assert load_runtime(checkpoints[0], read_manifest(checkpoints[0])).backend == "onnx"


def test_auto_falls_back_to_torch_without_an_onnx_file(checkpoint_factory):
    ckpt = checkpoint_factory(4, onnx=False)
    assert load_runtime(ckpt, read_manifest(ckpt)).backend == "torch"
    with pytest.raises(ModelLoadError, match="no model.onnx"):
        load_runtime(ckpt, read_manifest(ckpt), conf={"backend": "onnx"})


def test_unknown_backend_is_a_clear_error(checkpoints):
    with pytest.raises(ValueError, match="unknown backend"):
        load_runtime(checkpoints[0], read_manifest(checkpoints[0]), conf={"backend": "tensorrt"})


def test_a_scene_the_model_has_no_head_for_is_refused(checkpoints):
    manifest = {**read_manifest(checkpoints[0]), "scenes": ["s", "other"]}
    with pytest.raises(ValueError, match="not for 'third'"):
        load_runtime(checkpoints[0], manifest, scene="third")
