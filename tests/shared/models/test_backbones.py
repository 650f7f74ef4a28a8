"""Backbones: the common shape contract, the ONNX graph a client runs, and a checkpoint loading with the
backbone its manifest names."""

import numpy as np
import onnxruntime as ort
import pytest
import torch

from shared.checkpoint import export_onnx, load_checkpoint, read_manifest, save_checkpoint
from shared.models.apr import build_model
from shared.models.backbones import BACKBONES, ResNetTiny, SqueezeExcite
from shared.preprocess import default_conf as preprocess


@pytest.mark.parametrize("name", ["small", "resnet-tiny", "resnet-tiny-in", "resnet-tiny-se", "resnet-lean"])
def test_a_backbone_maps_images_to_a_stride_32_map_of_out_channels(name):
    backbone = BACKBONES[name](pretrained=False).eval()
    with torch.no_grad():
        y = backbone(torch.randn(2, 3, 120, 160))
    assert y.shape == (2, backbone.out_channels, 4, 5)


def test_resnet_tiny_refuses_an_unknown_option_and_mismatched_stages():
    with pytest.raises(ValueError, match="unknown ResNetTiny option"):
        ResNetTiny(depth=3)
    with pytest.raises(ValueError, match="one entry per stage"):
        ResNetTiny(widths=(16, 32), blocks=(0,))
    with pytest.raises(ValueError, match="one entry per stage"):
        ResNetTiny(se=(0, 1))


def test_the_patch_stem_replaces_the_first_two_stages_with_one_stride_4_conv():
    lean = BACKBONES["resnet-lean"]()
    stem = lean.features[0]
    assert (stem.kernel_size, stem.stride, stem.padding, stem.out_channels) == ((4, 4), (4, 4), (0, 0), 32)
    with torch.no_grad():
        assert lean.features[:3](torch.randn(1, 3, 120, 160)).shape == (1, 32, 30, 40)  # no 80x60 map
    gates = [m for m in lean.modules() if isinstance(m, SqueezeExcite)]
    assert [g.expand.out_channels for g in gates] == [80, 160]


def test_a_stem_or_stage_count_that_breaks_stride_32_is_refused():
    with pytest.raises(ValueError, match="unknown stem"):
        ResNetTiny(stem="patch8")
    with pytest.raises(ValueError, match="not stride 32"):
        ResNetTiny(stem="patch4")  # five 3x3 stages after a stride-4 stem: stride 64
    with pytest.raises(ValueError, match="not stride 32"):
        ResNetTiny(widths=(16, 32, 64, 96), blocks=(0, 0, 0, 0), se=(0, 0, 0, 0))


def test_resnet_tiny_se_gates_the_channels_of_the_last_two_stages_blocks_only():
    gates = [m for m in BACKBONES["resnet-tiny-se"]().modules() if isinstance(m, SqueezeExcite)]
    assert [g.expand.out_channels for g in gates] == [96, 192]
    assert not any(isinstance(m, SqueezeExcite) for m in ResNetTiny().modules())  # old checkpoints' layout


def test_resnet_tiny_in_is_blind_to_a_global_gain_and_offset_of_its_input():
    backbone = ResNetTiny(normalize_input=True).eval()
    x = torch.randn(2, 3, 120, 160)
    with torch.no_grad():
        torch.testing.assert_close(backbone(3 * x + 1), backbone(x), atol=1e-4, rtol=1e-4)
        plain = ResNetTiny().eval()  # without the option the gain and offset change the features
        assert not torch.allclose(plain(3 * x + 1), plain(x), atol=1e-2)


@pytest.mark.parametrize("arch, backbone", [("posenet", "resnet-tiny"), ("posetransformer", "resnet-tiny"),
                                            ("posenet", "resnet-tiny-in"), ("posenet", "resnet-tiny-se"),
                                            ("posetransformer", "resnet-tiny-se"), ("posenet", "resnet-lean"),
                                            ("posetransformer", "resnet-lean")])
def test_resnet_tiny_exports_an_onnx_graph_that_matches_torch(tmp_path, arch, backbone):
    torch.manual_seed(0)
    model = build_model(arch, backbone=backbone, scenes=["scene"], pretrained=False).eval()
    export_onnx(model, tmp_path / "model.onnx", preprocess)
    x = torch.randn(3, 3, preprocess["height"], preprocess["width"])
    with torch.no_grad():
        t, q = model(x, "scene")
    session = ort.InferenceSession(str(tmp_path / "model.onnx"), providers=["CPUExecutionProvider"])
    t_onnx, q_onnx = session.run(None, {"image": x.numpy()})
    np.testing.assert_allclose(t_onnx, t.numpy(), atol=1e-4)
    np.testing.assert_allclose(np.abs(q_onnx), np.abs(torch.nn.functional.normalize(q, dim=-1).numpy()), atol=1e-4)


@pytest.mark.parametrize("backbone", ["small", "resnet-tiny", "resnet-tiny-se", "resnet-lean"])
def test_a_checkpoint_loads_with_the_backbone_its_manifest_names(tmp_path, backbone):
    torch.manual_seed(0)
    model = build_model("posenet", backbone=backbone, scenes=["scene"], pretrained=False).eval()
    save_checkpoint(model, tmp_path, preprocess, onnx=False)
    assert read_manifest(tmp_path)["model"]["backbone"] == backbone  # not left to the default
    loaded, _ = load_checkpoint(tmp_path)
    x = torch.randn(2, 3, 120, 160)
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(loaded(x), model(x), strict=True))
    assert type(loaded.backbone) is BACKBONES[backbone]
