"""Data layer: typed scans, boxes and frames; transforms; data sources (the synthetic world, recorded drives).

Importing this package registers the built-in datasets (`synthetic`, `zod`) in tp_plugin.registries.DATASETS.
"""

from .drive import DriveError, DriveIssue, DriveScan, RecordedDrive, ScanFileError, estimate_ground_z
from .synthetic import LidarConfig, SyntheticConfig, SyntheticDataset, build_synthetic
from .transforms import pose_from_xy_yaw, reduce_to_2d, relative_transform, transform_points
from .types import CLASS_NAMES, BevGrid, Boxes, Frame, FrameError, Scan, Sequence, class_id
from .zod import ZodConfig, ZodDataset, ZodError, ZodFrameError

__all__ = [
    "CLASS_NAMES",
    "BevGrid",
    "Boxes",
    "DriveError",
    "DriveIssue",
    "DriveScan",
    "Frame",
    "FrameError",
    "LidarConfig",
    "RecordedDrive",
    "Scan",
    "ScanFileError",
    "Sequence",
    "SyntheticConfig",
    "SyntheticDataset",
    "ZodConfig",
    "ZodDataset",
    "ZodError",
    "ZodFrameError",
    "build_synthetic",
    "class_id",
    "estimate_ground_z",
    "pose_from_xy_yaw",
    "reduce_to_2d",
    "relative_transform",
    "transform_points",
]
