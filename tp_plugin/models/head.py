"""Anchor-free detection head (the paper's section 3.3.4): one prediction per cell, 1x1 convs only.

Outputs (the maps `tp_plugin.postprocess.decode` reads and `dense.onnx` returns, docs/export.md):
- ``cls_logits`` (B, 1 + K, H, W): raw logits, channel 0 background, channel k + 1 = CLASS_NAMES[k].
  Softmax belongs to decode and the loss, not to the network.
- ``box`` (B, 8, H, W): dx, dy (offset of the centre from the cell centre, m), z (m), l, w, h
  (m, through ReLU), sin(yaw), cos(yaw). No angle classification; atan2 is post-processing.

Initialisation (documented choice, the paper's section 4.1.1 "bias initialisation"): the class
conv starts with tiny weights and bias log(prior), so the initial softmax equals `class_prior`,
the expected share of background / Vehicle / VulnerableVehicle / Pedestrian cells. The default
prior (0.99, 0.007, 0.001, 0.002) is an estimate for 0.4 m head cells on ZOD-like scenes; pass the
measured frequencies of your targets. Every cell therefore starts as confident background (no
boxes on an untrained model) and the first updates do not have to learn the imbalance. The size
conv's bias starts at `size_bias` (1 m) so its ReLU begins in the linear, non-zero-gradient regime.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import nn

from tp_plugin.data.types import CLASS_NAMES
from tp_plugin.registries import HEADS

from .head_config import DEFAULT_CLASS_PRIOR, AnchorFreeHeadConfig, check_class_prior

BOX_CHANNELS = ("dx", "dy", "z", "l", "w", "h", "sin_yaw", "cos_yaw")


class HeadOutput(NamedTuple):
    """Raw head maps; see the module docstring for the channel layout."""

    cls_logits: torch.Tensor
    box: torch.Tensor


class AnchorFreeHead(nn.Module):
    """Features (B, C, H, W) -> HeadOutput(cls_logits (B, 1 + K, H, W), box (B, 8, H, W))."""

    def __init__(self, in_channels: int, num_classes: int = len(CLASS_NAMES),
                 class_prior: Sequence[float] = DEFAULT_CLASS_PRIOR, size_bias: float = 1.0) -> None:
        super().__init__()
        check_class_prior(class_prior, num_classes)
        self.in_channels = in_channels
        self.num_classes = num_classes
        self.cls = nn.Conv2d(in_channels, 1 + num_classes, 1)
        self.loc = nn.Conv2d(in_channels, 3, 1)  # dx, dy, z
        self.size = nn.Conv2d(in_channels, 3, 1)  # l, w, h before ReLU
        self.rot = nn.Conv2d(in_channels, 2, 1)  # sin, cos
        for conv in (self.cls, self.loc, self.size, self.rot):
            nn.init.normal_(conv.weight, std=0.01)
            assert conv.bias is not None  # every conv here is built with a bias
            nn.init.zeros_(conv.bias)
        assert self.cls.bias is not None and self.size.bias is not None
        with torch.no_grad():
            self.cls.bias.copy_(torch.log(torch.tensor(class_prior, dtype=torch.float32)))
            self.size.bias.fill_(size_bias)

    def forward(self, x: torch.Tensor) -> HeadOutput:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"head input must have shape (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        box = torch.cat([self.loc(x), torch.relu(self.size(x)), self.rot(x)], dim=1)
        return HeadOutput(self.cls(x), box)


@HEADS.register("anchor_free_head", config=AnchorFreeHeadConfig,
                summary="anchor-free 1x1-conv head: background + 3 class logits, dx dy z, ReLU l w h, sin cos")
def build_anchor_free_head(cfg: AnchorFreeHeadConfig) -> AnchorFreeHead:
    return AnchorFreeHead(cfg.in_channels, cfg.num_classes, cfg.class_prior, cfg.size_bias)
