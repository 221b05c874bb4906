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
from typing import Any, Protocol

import numpy as np
import torch
from pydantic import Field, model_validator
from torch import nn

from registry import Component, ConfigModel
from tp_plugin.data.types import BevGrid, Frame
from tp_plugin.registries import BACKBONES, ENCODERS, HEADS

from ..backbone import PointPillarsBackbone, PointPillarsBackboneConfig
from ..budget import detector_problems
from ..encoder import DynamicPillarsConfig, PillarFeatureEncoder
from ..head import AnchorFreeHead, AnchorFreeHeadConfig, HeadOutput
from ..inputs import frame_points
from ..pillars import SubsampleMode, collate, prepare_points
from ..protocol import FrameBatch, StateKind, TrainOutput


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
class PillarDetectorConfig(ConfigModel):
    """Base config of the pillar detectors: N_t and the encoder, backbone and head components.

    The components are configured explicitly (no hidden derivation); the validator checks that
    they fit together: channels match, the grid divides by the backbone's strides.
    """

    n_points: int = Field(200_000, ge=1, description="N_t: points per sample after matching")
    subsample: SubsampleMode = Field("random", description="how a cloud above N_t is thinned: 'random' "
                                     "(uniform) or 'range_aware' (near points first, far objects keep theirs)")
    encoder: Component[DynamicPillarsConfig, ENCODERS] = Field(default={"type": "dynamic_pillars"},
                                                               validate_default=True)
    backbone: Component[PointPillarsBackboneConfig, BACKBONES] = Field(default={"type": "pointpillars_backbone"},
                                                                       validate_default=True)
    head: Component[AnchorFreeHeadConfig, HEADS] = Field(default={"type": "anchor_free_head"}, validate_default=True)

    @model_validator(mode="after")
    def _check_encoder_backbone(self) -> PillarDetectorConfig:
        enc, bb = self.encoder, self.backbone
        if bb.in_channels != enc.out_channels:
            raise ValueError(f"backbone.in_channels ({bb.in_channels}) must equal encoder.out_channels "
                             f"({enc.out_channels})")
        grid, s = enc.grid, bb.total_stride
        if grid.nx % s or grid.ny % s:
            raise ValueError(
                f"the pillar grid {grid.nx} x {grid.ny} (x_range {enc.x_range}, y_range {enc.y_range}, "
                f"cell {enc.cell_size} m) is not divisible by the backbone's total stride {s}"
            )
        problems = detector_problems(self)  # every activation must fit one tensor (tp_plugin.models.budget)
        if problems:
            raise ValueError("; ".join(problems))
        return self


def check_point_dims(cfg: Any, expected: int, columns: str, model: str) -> None:
    """ValueError unless the encoder takes `expected` point columns (named in `columns`)."""
    if cfg.encoder.point_dims != expected:
        raise ValueError(f"encoder.point_dims must be {expected} ({columns}) for {model}, "
                         f"got {cfg.encoder.point_dims}")


def check_head_input(cfg: Any, channels: int, source: str) -> None:
    """ValueError unless the head config takes `channels` (the output of `source`)."""
    if cfg.head.in_channels != channels:
        raise ValueError(f"head.in_channels ({cfg.head.in_channels}) must equal the {source}'s output "
                         f"channels ({channels})")


def build_components(cfg: PillarDetectorConfig) -> tuple[PillarFeatureEncoder, PointPillarsBackbone, AnchorFreeHead]:
    """Encoder, backbone and head built from their registries."""
    return ENCODERS.build(cfg.encoder), BACKBONES.build(cfg.backbone), HEADS.build(cfg.head)


def channel_preset(channels: int, **extra: Any) -> dict[str, Any]:
    """Overrides that set the paper's widths for C channels: filters [C, 2C, 4C], upsample [2C] x 3, head 6C."""
    c = channels
    return {
        "encoder": {"out_channels": c, **extra.pop("encoder", {})},
        "backbone": {"in_channels": c, "num_filters": [c, 2 * c, 4 * c], "num_upsample_filters": [2 * c] * 3,
                     **extra.pop("backbone", {})},
        "head": {"in_channels": 6 * c, **extra.pop("head", {})},
        **extra,
    }


LITE_120M_GRID = {"x_range": [0.0, 120.0], "y_range": [-40.0, 40.0], "z_range": [-3.0, 5.0], "cell_size": 0.4}
LITE_120M_STRIDES = {"layer_strides": [2, 2, 1], "upsample_strides": [1, 2, 2]}
"""`lite-120m`: the paper's range on 0.4 m pillars (300 x 200); total stride 4 divides the grid, head on 0.8 m."""
LITE_120M_CHANNELS = 16
ZOD_120M_GRID = {"x_range": [0.0, 120.0], "y_range": [-40.0, 40.0], "z_range": [-3.0, 5.0], "cell_size": 0.2}
TINY_GRID = {"x_range": [0.0, 25.6], "y_range": [-12.8, 12.8], "z_range": [-3.0, 5.0], "cell_size": 0.2}
