"""Backbone output shapes at both presets, the head's layout and initialisation, DLA-friendly dense ops."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from registry import ConfigError
from tp_plugin.data.types import CLASS_NAMES
from tp_plugin.models.backbone import PointPillarsBackbone
from tp_plugin.models.head import AnchorFreeHead, HeadOutput
from tp_plugin.registries import BACKBONES, HEADS, MODELS


@pytest.mark.parametrize(("preset", "c", "lw"), [("tiny", 16, (128, 128)), ("zod-120m", 64, (600, 400))])
def test_backbone_output_is_6c_at_half_resolution(preset: str, c: int, lw: tuple[int, int]) -> None:
    cfg = MODELS.preset_config("pointpillars", preset)["backbone"]
    backbone = BACKBONES.build(cfg).eval()
    assert backbone.in_channels == c and backbone.out_channels == 6 * c and backbone.stride == 2
    with torch.no_grad():
        out = backbone(torch.rand(1, c, *lw))
    assert out.shape == (1, 6 * c, lw[0] // 2, lw[1] // 2)


def test_backbone_layer_counts_and_filters_follow_the_config() -> None:
    b = PointPillarsBackbone(16, (3, 5, 5), (2, 2, 2), (16, 32, 64), (1, 2, 4), (32, 32, 32))
    convs = [[m for m in blk if isinstance(m, nn.Conv2d)] for blk in b.blocks]
    assert [len(cs) for cs in convs] == [4, 6, 6]  # one strided conv + layer_nums
    assert [cs[0].stride for cs in convs] == [(2, 2)] * 3
    assert [cs[-1].out_channels for cs in convs] == [16, 32, 64]
    ups = [blk[0] for blk in b.deblocks]
    assert [u.kernel_size for u in ups] == [(1, 1), (2, 2), (4, 4)]
    assert all(u.kernel_size == u.stride and u.padding == (0, 0) for u in ups)


def test_backbone_rejects_bad_inputs_and_configs() -> None:
    b = PointPillarsBackbone(16, (1, 1, 1), (2, 2, 2), (16, 32, 64), (1, 2, 4), (32, 32, 32))
    with pytest.raises(ValueError, match=r"\(B, 16, L, W\)"):
        b(torch.zeros(1, 8, 64, 64))
    with pytest.raises(ValueError, match="divisible by 8"):
        b(torch.zeros(1, 16, 60, 64))
    with pytest.raises(ConfigError, match="different strides"):
        BACKBONES.build({"type": "pointpillars_backbone", "upsample_strides": [1, 2, 2]})
    with pytest.raises(ConfigError, match="equal, non-zero length"):
        BACKBONES.build({"type": "pointpillars_backbone", "layer_nums": [3, 5]})


def test_head_layout_relu_size_and_class_prior_init() -> None:
    prior = (0.97, 0.02, 0.005, 0.005)
    head = AnchorFreeHead(32, class_prior=prior)
    out = head(torch.randn(2, 32, 10, 12) * 10)
    assert isinstance(out, HeadOutput)
    assert out.cls_logits.shape == (2, 1 + len(CLASS_NAMES), 10, 12)
    assert out.box.shape == (2, 8, 10, 12)
    assert (out.box[:, 3:6] >= 0).all()  # l, w, h through ReLU
    assert (out.box[:, [0, 1, 2, 6, 7]] < 0).any()  # the others are free
    probs = torch.softmax(head(torch.zeros(1, 32, 4, 4)).cls_logits, dim=1)
    torch.testing.assert_close(probs[0, :, 0, 0], torch.tensor(prior))
    with pytest.raises(ValueError, match=r"\(B, 32, H, W\)"):
        head(torch.zeros(2, 16, 4, 4))
    with pytest.raises(ConfigError, match="sum to 1"):
        HEADS.build({"type": "anchor_free_head", "class_prior": [0.5, 0.2, 0.2, 0.2]})
    with pytest.raises(ConfigError, match="needs 4 values"):
        HEADS.build({"type": "anchor_free_head", "class_prior": [0.5, 0.5]})


DLA_MODULES = (nn.Conv2d, nn.BatchNorm2d, nn.ReLU, nn.ConvTranspose2d)


@pytest.mark.parametrize("name", ["pointpillars", "mf_pointpillars"])
def test_dense_part_uses_only_dla_friendly_layers(name: str) -> None:
    model = MODELS.build(MODELS.preset_config(name, "tiny"))
    leaves = [m for m in model.dense.modules() if not list(m.children())]
    assert leaves and all(isinstance(m, DLA_MODULES) for m in leaves), {type(m).__name__ for m in leaves}
    for m in leaves:
        if isinstance(m, nn.ConvTranspose2d):
            assert m.kernel_size == m.stride and m.padding == (0, 0)
        if isinstance(m, nn.Conv2d) and not isinstance(m, nn.ConvTranspose2d):
            assert max(m.kernel_size) <= 3 and m.dilation == (1, 1) and m.groups == 1
