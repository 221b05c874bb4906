"""The Zenseact Open Dataset (ZOD Frames) through its official devkit, as `Frame`s like the synthetic world's.

Importing this package registers `type: "zod"` in DATASETS; the devkit itself (the `zod` extra) is
imported only when a dataset is built.
"""

from .config import DEFAULT_CLASS_MAP, MAX_PAST_SCANS, ZodConfig
from .convert import ObjectCounts, convert_objects, key_and_past, lidar_points_to_ego
from .dataset import ZodDataset, ZodError, ZodFrameError, build_zod

__all__ = [
    "DEFAULT_CLASS_MAP",
    "MAX_PAST_SCANS",
    "ObjectCounts",
    "ZodConfig",
    "ZodDataset",
    "ZodError",
    "ZodFrameError",
    "build_zod",
    "convert_objects",
    "key_and_past",
    "lidar_points_to_ego",
]
