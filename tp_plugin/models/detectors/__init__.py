"""Registered detectors (tp_plugin.models.catalog registers them with tp_plugin.registries.MODELS).

The names below are imported from their modules on first access, so importing a torch-free module of
this package (the `*_config` modules) imports no torch.
"""

from tp_plugin._lazy import lazy_exports

__getattr__, __all__ = lazy_exports(__name__, {
    "DenseDetector": "common",
    "MFPointPillars": "mf_pointpillars",
    "MFPointPillarsConfig": "mf_pointpillars_config",
    "PillarDetector": "common",
    "PillarDetectorConfig": "common_config",
    "PointPillars": "pointpillars",
    "PointPillarsConfig": "pointpillars_config",
    "TimePillars": "timepillars",
    "TimePillarsConfig": "timepillars_config",
    "TimePillarsDense": "timepillars",
})
