"""The `pointpillars` config and presets (torch-free: `tp list` and `tp show` read them)."""

from __future__ import annotations

from pydantic import model_validator

from .common_config import (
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


class PointPillarsConfig(PillarDetectorConfig):
    """Single-scan PointPillars: encoder point_dims must be 4."""

    @model_validator(mode="after")
    def _check_inputs(self) -> PointPillarsConfig:
        check_point_dims(self, 4, "x, y, z, intensity", "pointpillars")
        check_head_input(self, self.backbone.out_channels, "backbone")
        return self


PRESETS = {
    "zod-120m": {"n_points": 200_000, **channel_preset(64, encoder=dict(ZOD_120M_GRID))},
    "tiny": {"n_points": 16_384, **channel_preset(16, encoder=dict(TINY_GRID))},
    # N_t covers a paper-world keyframe inside the range (about 82k points): docs/training.md
    "lite-120m": {"n_points": 100_000, **channel_preset(LITE_120M_CHANNELS, encoder=dict(LITE_120M_GRID),
                                                       backbone=dict(LITE_120M_STRIDES))},
}
