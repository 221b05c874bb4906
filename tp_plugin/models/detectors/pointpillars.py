"""`pointpillars`: the single-scan baseline (dynamic pillars, PointPillars backbone, anchor-free head)."""

from __future__ import annotations

from pydantic import model_validator

from tp_plugin.registries import MODELS

from ..backbone import PointPillarsBackbone
from ..encoder import PillarFeatureEncoder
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


class PointPillars(PillarDetector):
    """One LiDAR scan (x, y, z, intensity) -> HeadOutput. See PillarDetector for the contract."""

    def __init__(self, encoder: PillarFeatureEncoder, backbone: PointPillarsBackbone, head: AnchorFreeHead,
                 n_points: int = 200_000, subsample: SubsampleMode = "random") -> None:
        if encoder.point_dims != 4:
            raise ValueError(f"pointpillars takes 4 point columns (x, y, z, intensity), "
                             f"the encoder expects {encoder.point_dims}")
        super().__init__(encoder, backbone, head, n_points, num_scans=1, subsample=subsample)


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


@MODELS.register("pointpillars", config=PointPillarsConfig, presets=PRESETS,
                 summary="PointPillars with dynamic pillars and an anchor-free head, one scan")
def build_pointpillars(cfg: PointPillarsConfig) -> PointPillars:
    encoder, backbone, head = build_components(cfg)
    return PointPillars(encoder, backbone, head, n_points=cfg.n_points, subsample=cfg.subsample)
