"""The fast training step (``step="fast"``): its folded colour jitter is the step-by-step definition (and,
written row-wise for the CPU, exactly the broadcasting form's floats), and its optimizer stays multi-tensor
(foreach) AdamW after loading a state saved by the other step."""

import cv2
import numpy as np
import pytest
import torch

from server.training.samples import Sample
from server.training.train import default_conf
from server.training.trainer import Trainer, color_jitter_tensor
from shared.geometry import Pose
from shared.models.apr import build_model

MEAN = torch.tensor(default_conf["preprocess"]["mean"], dtype=torch.float32).view(1, 3, 1, 1)
STD = torch.tensor(default_conf["preprocess"]["std"], dtype=torch.float32).view(1, 3, 1, 1)


def test_the_folded_jitter_equals_brightness_contrast_saturation_clamp_then_normalize():
    images = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (6, 3, 24, 32), dtype=np.uint8))
    out = color_jitter_tensor(images, torch.Generator().manual_seed(5), 0.4, MEAN, STD)
    b, c, s = torch.rand(3, 6, 1, 1, 1, generator=torch.Generator().manual_seed(5)) * 0.8 + 0.6  # same draws
    x = images.float() * b                                  # brightness
    m = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - m) * c + m                                     # contrast about the image mean
    gray = x.mean(dim=1, keepdim=True)
    x = (gray + (x - gray) * s).clamp(0, 255)               # saturation about the gray image
    torch.testing.assert_close(out, (x - MEAN) / STD, atol=1e-5, rtol=1e-5)
    assert out.is_contiguous(memory_format=torch.channels_last)


def test_the_row_wise_jitter_is_bit_for_bit_the_broadcasting_form():
    # the broadcasting form (per-channel constants, a grey image, a mean over channels broadcast in
    # channels-last memory) is slow on the CPU; the shipped form must give exactly its floats
    images = torch.from_numpy(np.random.default_rng(1).integers(0, 256, (8, 120, 160, 3), dtype=np.uint8))
    images = images.permute(0, 3, 1, 2)  # channels-last memory, as `ImageCache.batch_tensor` gives
    out = color_jitter_tensor(images, torch.Generator().manual_seed(7), 0.4, MEAN, STD)
    b, c, s = torch.rand(3, 8, 1, 1, 1, generator=torch.Generator().manual_seed(7)) * 0.8 + 0.6
    x = images.to(dtype=torch.float32, memory_format=torch.channels_last)
    gray = x.mean(dim=1, keepdim=True)
    offset = (1 - c) * b * gray.mean(dim=(2, 3), keepdim=True)
    x = torch.addcmul(offset, x, s * c * b).add_(gray.mul_((1 - s) * c * b)).clamp_(0, 255)
    assert torch.equal(out, x.sub_(MEAN).div_(STD))


def test_the_image_cache_gives_the_fast_step_rgb_pixels_in_channels_last_memory(tmp_path):
    trainer, _ = _trainer("fast", tmp_path)
    rng = np.random.default_rng(2)
    paths = []
    for i in range(3):  # every channel different, so a BGR/RGB mix-up shows
        paths.append(tmp_path / f"random{i}.png")
        cv2.imwrite(str(paths[-1]), rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))
    images = trainer.cache.batch_tensor(paths)
    assert images.shape == (3, 3, 120, 160) and images.dtype == torch.uint8
    assert images.is_contiguous(memory_format=torch.channels_last)
    bgr = np.stack([cv2.imread(str(p)) for p in paths])  # already 160x120: the cache does not resize them
    assert torch.equal(images, torch.from_numpy(bgr[..., ::-1].copy()).permute(0, 3, 1, 2))
    assert np.array_equal(trainer.cache.batch(paths), bgr)  # the reference step's BGR: the same pixels,
    assert len(trainer.cache._rgb) == 3                      # from the one copy the cache keeps of each image


def test_the_jitter_refuses_images_that_are_not_uint8():
    with pytest.raises(TypeError, match="uint8"):
        color_jitter_tensor(torch.zeros(1, 3, 4, 4), torch.Generator(), 0.4, MEAN, STD)


def _trainer(step: str, tmp_path) -> tuple[Trainer, list[Sample]]:
    samples = []
    for i in range(4):
        path = tmp_path / f"{i}.png"
        cv2.imwrite(str(path), np.full((120, 160, 3), 40 * i, np.uint8))
        samples.append(Sample(path, Pose(np.array([i, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0])), "scene"))
    torch.manual_seed(0)
    model = build_model("posenet", backbone="resnet-tiny", scenes=["scene"], pretrained=False)
    return Trainer(model, default_conf["preprocess"], {**default_conf, "step": step}), samples


def test_the_fast_step_keeps_its_foreach_optimizer_after_loading_a_reference_steps_state(tmp_path):
    reference, samples = _trainer("reference", tmp_path)
    reference.step(samples, 1e-3)
    reference.save_state(tmp_path)
    fast, _ = _trainer("fast", tmp_path)
    assert fast.load_state(tmp_path)
    assert all(g["foreach"] and not g["fused"] for g in fast.optimizer.param_groups)
    assert torch.equal(fast.optimizer.state_dict()["state"][0]["exp_avg"],
                       reference.optimizer.state_dict()["state"][0]["exp_avg"])  # the moments carried over
    before = next(fast.model.parameters()).detach().clone()
    fast.step(samples, 1e-3)
    assert not torch.equal(next(fast.model.parameters()), before)


def test_the_fast_step_leaves_subnormal_arithmetic_as_it_found_it(tmp_path):
    # denormals are flushed during the step only: left on, the flag would change every later float
    # computation of the process (here: hypothesis refuses to generate floats in a test run after training)
    tiny = np.array([np.finfo(np.float64).tiny])
    assert (tiny / 2)[0] > 0
    fast, samples = _trainer("fast", tmp_path)
    fast.step(samples, 1e-3)
    assert (tiny / 2)[0] > 0
