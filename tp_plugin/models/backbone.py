"""PointPillars-style 2D backbone (the paper's section 3.3.2).

Three downsampling blocks (a strided 3x3 Conv-BN-ReLU, then `layer_nums[i]` 3x3 Conv-BN-ReLU) and
three upsampling blocks (ConvTranspose2d with kernel == stride and no padding, BN, ReLU) brought to
one resolution and concatenated on channels. Defaults: layers [3, 5, 5], filters [C, 2C, 4C],
strides [2, 2, 2], upsample strides [1, 2, 4], upsample filters [2C, 2C, 2C]: (C, L, W) ->
(6C, L/2, W/2). Only Conv2d, BatchNorm2d, ReLU, ConvTranspose2d (k == s) and Concat: DLA-friendly.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from tp_plugin.registries import BACKBONES

from .backbone_config import PointPillarsBackboneConfig, downsample_factor, output_stride


def conv_bn_relu(in_ch: int, out_ch: int, stride: int = 1) -> list[nn.Module]:
    """3x3 Conv (padding 1, no bias) + BatchNorm2d + ReLU."""
    return [nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(out_ch, eps=1e-3, momentum=0.01), nn.ReLU(inplace=True)]


class PointPillarsBackbone(nn.Module):
    """BEV pseudo-image (B, C_in, L, W) -> multi-scale features (B, sum(upsample_filters), L/s, W/s).

    s = `stride` = layer_strides[0] / upsample_strides[0]; every branch must land on it.
    """

    def __init__(
        self,
        in_channels: int = 64,
        layer_nums: Sequence[int] = (3, 5, 5),
        layer_strides: Sequence[int] = (2, 2, 2),
        num_filters: Sequence[int] = (64, 128, 256),
        upsample_strides: Sequence[int] = (1, 2, 4),
        num_upsample_filters: Sequence[int] = (128, 128, 128),
    ) -> None:
        super().__init__()
        n = len(layer_nums)
        if not (len(layer_strides) == len(num_filters) == len(upsample_strides) == len(num_upsample_filters) == n):
            raise ValueError("layer_nums, layer_strides, num_filters, upsample_strides and "
                             "num_upsample_filters must have the same length")
        self.stride = output_stride(layer_strides, upsample_strides)
        self.total_stride = downsample_factor(layer_strides)
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        ch = in_channels
        for i in range(n):
            layers = conv_bn_relu(ch, num_filters[i], layer_strides[i])
            for _ in range(layer_nums[i]):
                layers += conv_bn_relu(num_filters[i], num_filters[i])
            self.blocks.append(nn.Sequential(*layers))
            up = upsample_strides[i]
            self.deblocks.append(nn.Sequential(
                nn.ConvTranspose2d(num_filters[i], num_upsample_filters[i], up, stride=up, bias=False),
                nn.BatchNorm2d(num_upsample_filters[i], eps=1e-3, momentum=0.01), nn.ReLU(inplace=True)))
            ch = num_filters[i]
        self.in_channels = in_channels
        self.out_channels = sum(num_upsample_filters)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"backbone input must have shape (B, {self.in_channels}, L, W), got {tuple(x.shape)}")
        if x.shape[2] % self.total_stride or x.shape[3] % self.total_stride:
            raise ValueError(f"backbone input L x W must be divisible by {self.total_stride}, got {tuple(x.shape[2:])}")
        ups = []
        for block, deblock in zip(self.blocks, self.deblocks, strict=True):
            x = block(x)
            ups.append(deblock(x))
        return torch.cat(ups, dim=1)


@BACKBONES.register("pointpillars_backbone", config=PointPillarsBackboneConfig,
                    summary="PointPillars 2D CNN: 3 strided Conv-BN-ReLU blocks + ConvTranspose upsampling, concat")
def build_pointpillars_backbone(cfg: PointPillarsBackboneConfig) -> PointPillarsBackbone:
    return PointPillarsBackbone(cfg.in_channels, cfg.layer_nums, cfg.layer_strides, cfg.num_filters,
                                cfg.upsample_strides, cfg.num_upsample_filters)
