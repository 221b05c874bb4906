"""Pieces shared by the pillar detectors: the encoder/dense split, the base config and its checks.

Every detector exposes
- ``model.encoder``: padded points (B, N_t, D) float32 + mask (B, N_t) -> BEV pseudo-image (B, C, L, W);
- ``model.dense``: BEV pseudo-image -> HeadOutput (backbone + head; DLA-friendly ops only);
so that ``model(points, mask) == model.dense(model.encoder(points, mask))``. The host-side
preprocessing (range filter, N_t matching, multi-scan aggregation) is ``model.prepare(frames)``,
made of the plain functions in tp_plugin.models.pillars and tp_plugin.models.inputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch
from torch import nn

from tp_plugin.data.types import BevGrid, Frame
from tp_plugin.registries import BACKBONES, ENCODERS, HEADS

from ..backbone import PointPillarsBackbone
from ..encoder import PillarFeatureEncoder
from ..head import AnchorFreeHead, HeadOutput
from ..inputs import frame_points
from ..pillars import SubsampleMode, collate, prepare_points
from ..protocol import FrameBatch, StateKind, TrainOutput
from .common_config import (  # noqa: F401  (re-exported)
    LITE_120M_CHANNELS,
    LITE_120M_GRID,
    LITE_120M_STRIDES,
    TINY_GRID,
    ZOD_120M_GRID,
    PillarDetectorConfig,
    channel_preset,
    check_head_input,
    check_point_dims,
)


class DenseDetector(nn.Module):
    """The dense (DLA) part of a single-frame detector: BEV pseudo-image -> backbone -> head."""

    def __init__(self, backbone: PointPillarsBackbone, head: AnchorFreeHead) -> None:
        super().__init__()
        if head.in_channels != backbone.out_channels:
            raise ValueError(f"head.in_channels ({head.in_channels}) must equal the backbone's "
                             f"output channels ({backbone.out_channels})")
        self.backbone = backbone
        self.head = head

    def forward(self, bev: torch.Tensor) -> HeadOutput:
        return self.head(self.backbone(bev))


def check_encoder_backbone(encoder: PillarFeatureEncoder, backbone: PointPillarsBackbone) -> None:
    """ValueError unless the backbone takes the encoder's channels and its strides divide the grid."""
    if backbone.in_channels != encoder.out_channels:
        raise ValueError(f"backbone.in_channels ({backbone.in_channels}) must equal the encoder's "
                         f"out_channels ({encoder.out_channels})")
    g, s = encoder.grid, backbone.total_stride
    if g.nx % s or g.ny % s:
        raise ValueError(f"the {g.nx} x {g.ny} pillar grid is not divisible by the backbone's total stride {s}")


class _DenseWithBackbone(Protocol):
    """A dense half that runs a pillar backbone (what `PillarGeometry` reads the output stride of)."""

    @property
    def backbone(self) -> PointPillarsBackbone: ...


class PillarGeometry:
    """The grids of a detector with `.encoder` (the pillar grid) and `.dense.backbone` (its output stride)."""

    encoder: PillarFeatureEncoder
    dense: _DenseWithBackbone

    @property
    def grid(self) -> BevGrid:
        """The pillar grid (L x W cells)."""
        return self.encoder.grid

    @property
    def head_grid(self) -> BevGrid:
        """The grid of the head maps, for decode: the pillar grid downsampled by the backbone stride."""
        return self.grid.downsampled(self.dense.backbone.stride)


class PillarDetector(PillarGeometry, nn.Module):
    """A single-pass pillar detector: encoder -> dense (backbone + head). Subclasses set the inputs.

    forward(points (B, N, D) float32, mask (B, N) bool) -> HeadOutput on the head grid
    (`head_grid`: the pillar grid downsampled by the backbone stride).
    """

    dense: DenseDetector

    def __init__(self, encoder: PillarFeatureEncoder, backbone: PointPillarsBackbone, head: AnchorFreeHead,
                 n_points: int = 200_000, num_scans: int = 1, subsample: SubsampleMode = "random") -> None:
        super().__init__()
        check_encoder_backbone(encoder, backbone)
        if n_points < 1:
            raise ValueError(f"n_points must be >= 1, got {n_points}")
        if num_scans < 1:
            raise ValueError(f"num_scans must be >= 1, got {num_scans}")
        self.encoder = encoder
        self.dense = DenseDetector(backbone, head)
        self.n_points = n_points
        self.num_scans = num_scans
        self.subsample: SubsampleMode = subsample

    @property
    def point_dims(self) -> int:
        return self.encoder.point_dims

    @property
    def time_lag(self) -> bool:
        """Whether the input points carry a fifth, time-lag column."""
        return self.point_dims == 5

    @property
    def state_kind(self) -> StateKind:
        """Single-pass: no state between scans."""
        return "none"

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> HeadOutput:
        return self.dense(self.encoder(points, mask))

    def forward_train(self, inputs: FrameBatch, state: None = None, grad_steps: int | None = None) -> TrainOutput:
        """TrainOutput with the one HeadOutput of the batch (state and grad_steps do not apply)."""
        if not isinstance(inputs, FrameBatch):
            raise ValueError(f"{type(self).__name__}.forward_train takes a FrameBatch (from prepare), got "
                             f"{type(inputs).__name__}")
        if state is not None:
            raise ValueError(f"{type(self).__name__} is single-pass and takes no state")
        return TrainOutput((self(inputs.points, inputs.mask),))

    def step(self, points: torch.Tensor, mask: torch.Tensor, transform6: torch.Tensor | np.ndarray | None = None,
             state: None = None) -> tuple[HeadOutput, None]:
        """One frame's input cloud (already aggregated for multi-scan models): (head maps, None)."""
        return self(points, mask), None

    def zero_state(self, batch: int) -> None:
        """Stateless: None."""
        return None

    def aux_loss(self, output: TrainOutput) -> torch.Tensor:
        """No auxiliary task: 0."""
        return torch.zeros((), device=output.heads[0].cls_logits.device)

    def frame_points(self, frame: Frame, num_scans: int | None = None) -> np.ndarray:
        """The raw (unfiltered) input cloud of one frame, (N, point_dims) float32."""
        return frame_points(frame, self.num_scans if num_scans is None else num_scans, self.time_lag)

    def prepare(self, frames: Sequence[Frame], training: bool = False, rng: np.random.Generator | None = None,
                num_scans: int | None = None) -> FrameBatch:
        """Frames -> FrameBatch(points (B, N_t, D), mask (B, N_t)): aggregate, filter, match N_t, collate.

        num_scans overrides how many scans a multi-scan model aggregates (default: its own).
        """
        if not frames:
            raise ValueError("prepare needs at least one frame")
        samples = [prepare_points(self.frame_points(f, num_scans), self.grid, self.n_points, self.point_dims,
                                  training, rng, self.subsample) for f in frames]
        return FrameBatch(*collate(samples))


# ---------------------------------------------------------------------------------------------
# config
# ---------------------------------------------------------------------------------------------
def build_components(cfg: PillarDetectorConfig) -> tuple[PillarFeatureEncoder, PointPillarsBackbone, AnchorFreeHead]:
    """Encoder, backbone and head built from their registries."""
    return ENCODERS.build(cfg.encoder), BACKBONES.build(cfg.backbone), HEADS.build(cfg.head)


