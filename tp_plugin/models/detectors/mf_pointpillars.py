"""`mf_pointpillars`: the naive multi-frame baseline (the paper's "MF PointPillars").

The key scan and its past scans are moved into the key's ego frame before pillarization and get a
time-lag column (seconds since each scan), so the network is PointPillars with point_dims = 5.
"""

from __future__ import annotations

from pydantic import Field, model_validator

from registry import Component
from tp_plugin.registries import ENCODERS, MODELS

from ..backbone import PointPillarsBackbone
from ..encoder import DynamicPillarsConfig, PillarFeatureEncoder
from ..head import AnchorFreeHead
from ..pillars import SubsampleMode
from .common import (
    LITE_120M_CHANNELS,
    LITE_120M_GRID,
    LITE_120M_STRIDES,
    TINY_GRID,
    ZOD_120M_GRID,
    PillarDetector,
    PillarDetectorConfig,
    build_components,
    channel_preset,
    check_head_input,
    check_point_dims,
)


class MFPointPillars(PillarDetector):
    """`num_scans` aggregated, motion-compensated scans (x, y, z, intensity, time_lag) -> HeadOutput."""

    def __init__(self, encoder: PillarFeatureEncoder, backbone: PointPillarsBackbone, head: AnchorFreeHead,
                 n_points: int = 200_000, num_scans: int = 3, subsample: SubsampleMode = "random") -> None:
        if encoder.point_dims != 5:
            raise ValueError(f"mf_pointpillars takes 5 point columns (x, y, z, intensity, time_lag), "
                             f"the encoder expects {encoder.point_dims}")
        if num_scans < 2:
            raise ValueError(f"mf_pointpillars needs num_scans >= 2, got {num_scans}")
        super().__init__(encoder, backbone, head, n_points, num_scans=num_scans, subsample=subsample)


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


@MODELS.register("mf_pointpillars", config=MFPointPillarsConfig, presets=PRESETS,
                 summary="multi-frame PointPillars: 3 motion-compensated scans with a time-lag channel")
def build_mf_pointpillars(cfg: MFPointPillarsConfig) -> MFPointPillars:
    encoder, backbone, head = build_components(cfg)
    return MFPointPillars(encoder, backbone, head, n_points=cfg.n_points, num_scans=cfg.num_scans,
                          subsample=cfg.subsample)
