"""From the devkit's objects to the pipeline's types: sweeps by time, LiDAR -> ego points, boxes and classes.

Pure functions on what the devkit returns (`LidarFrame`, `LidarData`, `ObjectAnnotation`,
`Calibration`), so they are tested on a fabricated tree through the devkit itself.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from ..types import CLASS_NAMES, Boxes
from .config import ZodConfig


@dataclass
class ObjectCounts:
    """What became of the annotated objects of the frames read so far (per process)."""

    positive: int = 0  # a box of one of the three classes
    unclear: int = 0  # a box of one of the three classes, marked ignore because the object is unclear
    ignore_regions: int = 0  # other classes kept as don't-care boxes (one row per evaluated class)
    dropped: int = 0  # classes the class map drops
    no_3d_box: int = 0  # annotated in the camera only: no place in the bird's-eye view
    out_of_range: int = 0  # centre outside x_range / y_range
    by_class: dict[str, int] = field(default_factory=dict)  # ZOD superclass -> objects seen

    def add(self, other: ObjectCounts) -> None:
        for f in fields(self):
            if f.name != "by_class":
                setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))
        for key, value in other.by_class.items():
            self.by_class[key] = self.by_class.get(key, 0) + value


def key_and_past(sweeps: Sequence[Any], key: Any, num_past: int) -> list[Any]:
    """The keyframe sweep followed by the `num_past` newest sweeps strictly before it, newest first.

    Chosen by each sweep's `time`, whatever the order and the symmetry of the frame's sweep list (the
    devkit's `get_lidar_frames` takes the middle list element as the keyframe instead).
    """
    earlier = sorted((s for s in sweeps if s.time < key.time), key=lambda s: s.time, reverse=True)
    return [key, *earlier[:num_past]]


def lidar_points_to_ego(points: np.ndarray, intensity: np.ndarray, ego_from_lidar: np.ndarray) -> np.ndarray:
    """(N, 4) float32 x, y, z (ego frame: x forward, y left, z up) and intensity scaled to [0, 1]."""
    xyz = np.asarray(points, np.float64) @ ego_from_lidar[:3, :3].T + ego_from_lidar[:3, 3]
    out = np.empty((len(xyz), 4), np.float32)
    out[:, :3] = xyz
    out[:, 3] = np.asarray(intensity, np.float32) / 255.0
    return out


def yaw_of(rotation: np.ndarray) -> float:
    """Heading about +z of a box rotation matrix: the direction its length axis (local x) points in."""
    return math.atan2(float(rotation[1, 0]), float(rotation[0, 0]))


def subclass_of(obj: Any) -> str | None:
    """The devkit's subclass name (`Vehicle_Car`), or None when it cannot tell or the object is unclear
    (the devkit calls every unclear object's subclass "Unclear", whatever its class)."""
    if obj.unclear:
        return None
    try:
        return str(obj.subclass)
    except ValueError:  # the devkit raises when a subclass cannot be determined
        return None


def convert_objects(objects: Sequence[Any], calibration: Any, cfg: ZodConfig) -> tuple[Boxes, ObjectCounts]:
    """The frame's boxes in the ego frame, labelled and flagged by `cfg.class_map` (see ZodConfig).

    Raises ValueError when a 3D box holds a non-finite or non-positive value (a corrupt annotation).
    """
    from zod.constants import EGO

    counts = ObjectCounts()
    rows: list[tuple[np.ndarray, np.ndarray, float, int, bool]] = []
    for obj in objects:
        counts.by_class[obj.name] = counts.by_class.get(obj.name, 0) + 1
        target = cfg.target(obj.name, subclass_of(obj))
        if target == "drop":
            counts.dropped += 1
            continue
        if obj.box3d is None:
            counts.no_3d_box += 1
            continue
        box = obj.box3d.copy()
        box.convert_to(EGO, calibration)
        center, size = np.asarray(box.center, np.float64), np.asarray(box.size, np.float64)
        rotation = np.asarray(box.orientation.rotation_matrix, np.float64)
        if not (np.isfinite(center).all() and np.isfinite(size).all() and np.isfinite(rotation).all()):
            raise ValueError(f"object {obj.uuid}: its 3D box has a non-finite value")
        if not (size > 0).all():
            raise ValueError(f"object {obj.uuid}: its 3D box size {size.tolist()} is not positive")
        x, y = center[0], center[1]
        if not (cfg.x_range[0] <= x < cfg.x_range[1] and cfg.y_range[0] <= y < cfg.y_range[1]):
            counts.out_of_range += 1
            continue
        yaw = yaw_of(rotation)
        if target == "ignore":
            counts.ignore_regions += 1
            rows.extend((center, size, yaw, label, True) for label in range(len(CLASS_NAMES)))
        elif obj.unclear:
            counts.unclear += 1
            rows.append((center, size, yaw, CLASS_NAMES.index(target), True))
        else:
            counts.positive += 1
            rows.append((center, size, yaw, CLASS_NAMES.index(target), False))
    if not rows:
        return Boxes.empty(), counts
    center, size, yaw, label, ignore = zip(*rows, strict=True)
    return Boxes(np.stack(center), np.stack(size), np.asarray(yaw), np.asarray(label), np.asarray(ignore)), counts
