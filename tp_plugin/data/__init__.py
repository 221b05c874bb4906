"""Data layer: typed scans, boxes and frames; transforms; data sources (the synthetic world, recorded drives).

Importing this package registers the built-in datasets (`synthetic`, `zod`) in tp_plugin.registries.DATASETS,
lazily: their builders, configs and presets are named (`Registry.register_lazy`), so listing them imports
no numpy or pydantic; the first lookup of one (showing, validating, building it) imports its package, whose
own registration of the real builder takes the lazy entry's place. The names below are imported from
their submodules on first access (`tp_plugin.data.types` for `BevGrid`, say), not by this package.
"""

from typing import TYPE_CHECKING

from tp_plugin._lazy import lazy_exports
from tp_plugin.registries import DATASETS

if TYPE_CHECKING:  # the names for type checkers; at run time __getattr__ imports them
    from .drive import DriveError, DriveIssue, DriveScan, RecordedDrive, ScanFileError, estimate_ground_z  # noqa: F401
    from .synthetic import LidarConfig, SyntheticConfig, SyntheticDataset, build_synthetic  # noqa: F401
    from .transforms import pose_from_xy_yaw, reduce_to_2d, relative_transform, transform_points  # noqa: F401
    from .types import CLASS_NAMES, BevGrid, Boxes, Frame, FrameError, Scan, Sequence, class_id  # noqa: F401
    from .zod import ZodConfig, ZodDataset, ZodError, ZodFrameError  # noqa: F401

_EXPORTS = {
    **dict.fromkeys(("DriveError", "DriveIssue", "DriveScan", "RecordedDrive", "ScanFileError", "estimate_ground_z"),
                    "drive"),
    **dict.fromkeys(("LidarConfig", "SyntheticConfig", "SyntheticDataset", "build_synthetic"), "synthetic"),
    **dict.fromkeys(("pose_from_xy_yaw", "reduce_to_2d", "relative_transform", "transform_points"), "transforms"),
    **dict.fromkeys(("CLASS_NAMES", "BevGrid", "Boxes", "Frame", "FrameError", "Scan", "Sequence", "class_id"),
                    "types"),
    **dict.fromkeys(("ZodConfig", "ZodDataset", "ZodError", "ZodFrameError"), "zod"),
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)

DATASETS.register_lazy(
    "synthetic", "tp_plugin.data.synthetic.dataset:build_synthetic",
    config="tp_plugin.data.synthetic.config:SyntheticConfig", presets="tp_plugin.data.synthetic.config:PRESETS",
    preset_names=("fast", "paper"),
    summary="embedded synthetic LiDAR world: moving road users, clutter, ray-cast spinning LiDAR")
DATASETS.register_lazy(
    "zod", "tp_plugin.data.zod.dataset:build_zod",
    config="tp_plugin.data.zod.config:ZodConfig", presets="tp_plugin.data.zod.config:PRESETS",
    preset_names=("full", "mini"),
    summary="Zenseact Open Dataset (ZOD Frames) through the official devkit: keyframe + 10 past sweeps")
