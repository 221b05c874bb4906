"""Typed containers shared by the whole pipeline: scans, boxes, frames, sequences and the BEV grid.

Frames follow ZOD's ego convention: x forward, y left, z up, metres; yaw in radians about +z,
0 along +x. Poses are 4x4 float64 matrices mapping ego coordinates into a world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from .grid import CLASS_NAMES, BevGrid, class_id

__all__ = ["CLASS_NAMES", "BevGrid", "Boxes", "Frame", "FrameError", "Scan", "Sequence", "centred_in", "class_id",
           "dataset_index"]

class FrameError(ValueError):
    """One frame of a dataset cannot be read: `frame_id` names it, `path` the file at fault (if one is)."""

    def __init__(self, frame_id: str, message: str, path: str | None = None) -> None:
        where = f" ({path})" if path else ""
        super().__init__(f"frame {frame_id}: {message}{where}")
        self.frame_id = frame_id
        self.path = path


def dataset_index(index: int, length: int) -> int:
    """A map-style dataset's index as a non-negative int (negative counts from the end), or a clear error."""
    if not isinstance(index, (int, np.integer)) or isinstance(index, bool):
        raise TypeError(f"dataset index must be an integer, got {type(index).__name__}")
    i = int(index) + length if index < 0 else int(index)
    if not 0 <= i < length:
        raise IndexError(f"index {index} is out of range: the dataset has {length} frames")
    return i


def centred_in(center: np.ndarray, x_range: tuple[float, float], y_range: tuple[float, float]) -> np.ndarray:
    """Whether each (N, >= 2) centre lies in the region x in [x0, x1), y in [y0, y1): the annotation rule of
    every dataset and grid here (upper bounds open, so adjacent regions never share a box)."""
    cx, cy = center[:, 0], center[:, 1]
    return (cx >= x_range[0]) & (cx < x_range[1]) & (cy >= y_range[0]) & (cy < y_range[1])


@dataclass
class Scan:
    """One LiDAR sweep: points (N, D) float32 with columns x, y, z, intensity[, extra...] in the ego frame."""

    points: np.ndarray
    timestamp: float
    pose: np.ndarray  # (4, 4) float64, world <- ego
    # (N,) int16 laser (ring) index of each point, 0 the lowest beam, when the source knows it (the synthetic
    # world does; recorded drives and ZOD do not): beam subsampling in training reads it
    beam: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float32)
        self.pose = np.asarray(self.pose, dtype=np.float64)
        if self.points.ndim != 2 or self.points.shape[1] < 4:
            raise ValueError(f"Scan.points must have shape (N, >=4), got {self.points.shape}")
        if self.pose.shape != (4, 4):
            raise ValueError(f"Scan.pose must have shape (4, 4), got {self.pose.shape}")
        if self.beam is not None:
            self.beam = np.asarray(self.beam, dtype=np.int16)
            if self.beam.shape != (len(self.points),):
                raise ValueError(f"Scan.beam must have shape ({len(self.points)},), got {self.beam.shape}")


@dataclass(init=False)  # the __init__ below fills `ignore` and `track_id` when they are not given
class Boxes:
    """M 3D boxes in one frame. `score` is set for predictions, None for ground truth."""

    center: np.ndarray  # (M, 3) float64: x, y, z of the box centre
    size: np.ndarray  # (M, 3) float64: length (along heading), width, height
    yaw: np.ndarray  # (M,) float64
    label: np.ndarray  # (M,) int64 class id into CLASS_NAMES
    ignore: np.ndarray  # (M,) bool, all False when not given
    track_id: np.ndarray  # (M,) int64, -1 when unknown (all -1 when not given)
    score: np.ndarray | None  # (M,) float64, predictions only

    def __init__(self, center: ArrayLike, size: ArrayLike, yaw: ArrayLike, label: ArrayLike,
                 ignore: ArrayLike | None = None, track_id: ArrayLike | None = None,
                 score: ArrayLike | None = None) -> None:
        self.center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
        m = len(self.center)
        self.size = np.asarray(size, dtype=np.float64).reshape(m, 3)
        self.yaw = np.asarray(yaw, dtype=np.float64).reshape(m)
        self.label = np.asarray(label, dtype=np.int64).reshape(m)
        self.ignore = np.zeros(m, dtype=bool) if ignore is None else np.asarray(ignore, bool).reshape(m)
        self.track_id = (
            np.full(m, -1, dtype=np.int64) if track_id is None else np.asarray(track_id, np.int64).reshape(m)
        )
        self.score = None if score is None else np.asarray(score, dtype=np.float64).reshape(m)

    def __len__(self) -> int:
        return len(self.center)

    @classmethod
    def empty(cls, with_score: bool = False) -> Boxes:
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64),
                   score=np.zeros(0) if with_score else None)

    def select(self, mask: np.ndarray) -> Boxes:
        """The subset picked by a boolean mask or an index array."""
        return Boxes(
            self.center[mask], self.size[mask], self.yaw[mask], self.label[mask],
            self.ignore[mask], self.track_id[mask], None if self.score is None else self.score[mask],
        )


@dataclass
class Frame:
    """An annotated keyframe: its scan, up to K past scans (newest first) and the keyframe's boxes."""

    key: Scan
    past: list[Scan] = field(default_factory=list)
    boxes: Boxes = field(default_factory=Boxes.empty)
    frame_id: str = ""


@dataclass
class Sequence:
    """Consecutive scans of one drive, oldest first, with boxes where annotated (None elsewhere)."""

    scans: list[Scan]
    boxes: list[Boxes | None]
    sequence_id: str = ""

    def __post_init__(self) -> None:
        if len(self.scans) != len(self.boxes):
            raise ValueError(f"Sequence has {len(self.scans)} scans but {len(self.boxes)} box entries")
