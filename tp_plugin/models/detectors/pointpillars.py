"""`pointpillars`: the single-scan baseline (dynamic pillars, PointPillars backbone, anchor-free head)."""

from __future__ import annotations

from tp_plugin.registries import MODELS

from ..backbone import PointPillarsBackbone
from ..encoder import PillarFeatureEncoder
from ..head import AnchorFreeHead
from ..pillars import SubsampleMode
from .common import (
    PillarDetector,
    build_components,
)
from .pointpillars_config import PRESETS, PointPillarsConfig


class PointPillars(PillarDetector):
    """One LiDAR scan (x, y, z, intensity) -> HeadOutput. See PillarDetector for the contract."""

    def __init__(self, encoder: PillarFeatureEncoder, backbone: PointPillarsBackbone, head: AnchorFreeHead,
                 n_points: int = 200_000, subsample: SubsampleMode = "random") -> None:
        if encoder.point_dims != 4:
            raise ValueError(f"pointpillars takes 4 point columns (x, y, z, intensity), "
                             f"the encoder expects {encoder.point_dims}")
        super().__init__(encoder, backbone, head, n_points, num_scans=1, subsample=subsample)


@MODELS.register("pointpillars", config=PointPillarsConfig, presets=PRESETS,
                 summary="PointPillars with dynamic pillars and an anchor-free head, one scan")
def build_pointpillars(cfg: PointPillarsConfig) -> PointPillars:
    encoder, backbone, head = build_components(cfg)
    return PointPillars(encoder, backbone, head, n_points=cfg.n_points, subsample=cfg.subsample)
