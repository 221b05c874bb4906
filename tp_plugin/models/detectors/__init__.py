"""Registered detectors. Importing this package registers them with tp_plugin.registries.MODELS."""

from .common import DenseDetector, PillarDetector, PillarDetectorConfig
from .mf_pointpillars import MFPointPillars, MFPointPillarsConfig
from .pointpillars import PointPillars, PointPillarsConfig
from .timepillars import TimePillars, TimePillarsConfig, TimePillarsDense

__all__ = [
    "DenseDetector",
    "MFPointPillars",
    "MFPointPillarsConfig",
    "PillarDetector",
    "PillarDetectorConfig",
    "PointPillars",
    "PointPillarsConfig",
    "TimePillars",
    "TimePillarsConfig",
    "TimePillarsDense",
]
