"""`mf_pointpillars`: the naive multi-frame baseline (the paper's "MF PointPillars").

The key scan and its past scans are moved into the key's ego frame before pillarization and get a
time-lag column (seconds since each scan), so the network is PointPillars with point_dims = 5.
"""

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
from .mf_pointpillars_config import PRESETS, MFPointPillarsConfig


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


@MODELS.register("mf_pointpillars", config=MFPointPillarsConfig, presets=PRESETS,
                 summary="multi-frame PointPillars: 3 motion-compensated scans with a time-lag channel")
def build_mf_pointpillars(cfg: MFPointPillarsConfig) -> MFPointPillars:
    encoder, backbone, head = build_components(cfg)
    return MFPointPillars(encoder, backbone, head, n_points=cfg.n_points, num_scans=cfg.num_scans,
                          subsample=cfg.subsample)
