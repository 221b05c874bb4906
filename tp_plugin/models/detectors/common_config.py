"""The config of the pillar detectors, its checks and the presets' grids.

Torch-free: `tp list` and `tp show` read it.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field, model_validator

from registry import Component, ConfigModel
from tp_plugin.registries import BACKBONES, ENCODERS, HEADS

from ..backbone_config import PointPillarsBackboneConfig
from ..budget import detector_problems
from ..encoder_config import DynamicPillarsConfig
from ..head_config import AnchorFreeHeadConfig
from ..sampling import SubsampleMode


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
