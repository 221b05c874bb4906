"""The `mf_pointpillars` config and presets (torch-free: `tp list` and `tp show` read them)."""

from __future__ import annotations

from pydantic import Field, model_validator

from registry import Component
from tp_plugin.registries import ENCODERS

from ..encoder_config import DynamicPillarsConfig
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


class MFPointPillarsConfig(PillarDetectorConfig):
    """Multi-frame PointPillars: encoder point_dims must be 5 (the time-lag column)."""

    num_scans: int = Field(3, ge=2, description="key scan + past scans aggregated per sample")
    encoder: Component[DynamicPillarsConfig, ENCODERS] = Field(default={"type": "dynamic_pillars", "point_dims": 5},
                                                               validate_default=True)

    @model_validator(mode="after")
    def _check_inputs(self) -> MFPointPillarsConfig:
        check_point_dims(self, 5, "x, y, z, intensity, time_lag", "mf_pointpillars")
        check_head_input(self, self.backbone.out_channels, "backbone")
        return self


PRESETS = {
    "zod-120m": {"n_points": 200_000, "num_scans": 3,
                 **channel_preset(64, encoder={**ZOD_120M_GRID, "point_dims": 5})},
    "tiny": {"n_points": 16_384, "num_scans": 3, **channel_preset(16, encoder={**TINY_GRID, "point_dims": 5})},
    # N_t covers three aggregated paper-world scans inside the range (about 229k points): docs/training.md
    "lite-120m": {"n_points": 250_000, "num_scans": 3,
                  **channel_preset(LITE_120M_CHANNELS, encoder={**LITE_120M_GRID, "point_dims": 5},
                                   backbone=dict(LITE_120M_STRIDES))},
}
