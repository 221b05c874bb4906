"""Registered detectors. Importing this package registers them with tp_plugin.registries.MODELS."""

from .common import DenseDetector, PillarDetector, PillarDetectorConfig
from .mf_pointpillars import MFPointPillars, MFPointPillarsConfig
from .pointpillars import PointPillars, PointPillarsConfig

__all__ = [
    "DenseDetector",
    "MFPointPillars",
    "MFPointPillarsConfig",
    "PillarDetector",
    "PillarDetectorConfig",
    "PointPillars",
    "PointPillarsConfig",
]
