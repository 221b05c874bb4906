"""Global point-cloud augmentation, applied identically to every scan of a sample, its poses and boxes.

One augmentation is a 4x4 matrix about the ego origin, A = T(shift) @ scale * R_z(yaw) @ F, with
F = diag(1, -1, 1) when the sample is flipped in y (else the identity) and T a translation in x and y.
Every scan's ego-frame points become p' = A p and every pose P (world <- ego) becomes P' = P A^-1, so

- a relative transform T = inv(P_now) P_prev becomes A T A^-1, still a rigid motion (the scale and
  the flip cancel), and a static world point stays static across the augmented scans;
- a box centre c becomes A c, its yaw +yaw for the rotation and its negation for the flip, its size
  times the scale.

The augmented poses themselves are not rigid (they carry 1/scale and the flip); use them through
relative transforms, as the models do. Intensity and any extra point columns are unchanged.

A rotation about the sensor's vertical axis is exact for a spinning LiDAR (its rays are symmetric in
azimuth), and the render cache keeps the disc of points, and the boxes, that any rotation of the
annotated region needs; training cuts the boxes to the pillar grid after the transform (batches.py).

Point-level augmentation (point_augment.py: beam subsampling, point dropout) and ground-truth sampling
(gt_sampling.py) are configured here too and applied by `augment_frame`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from pydantic import Field

from registry import ConfigModel
from tp_plugin.data.transforms import transform_points
from tp_plugin.data.types import Boxes, Frame, Scan

from .gt_sampling import GtSamplingConfig, ObjectBank, paste_objects
from .point_augment import PointAugmentConfig, augment_points


class AugmentConfig(ConfigModel):
    """Augmentation of a training sample: ground-truth sampling, then flip in y, yaw rotation, scale and
    translation about the ego origin, then beam subsampling and point dropout; the same for every scan."""

    enabled: bool = Field(True, description="off: augment_frame returns an unchanged copy")
    flip_y_prob: float = Field(0.5, ge=0.0, le=1.0, description="probability of mirroring y -> -y")
    max_yaw: float = Field(0.1, ge=0.0, le=math.pi, description="yaw drawn uniformly in [-max_yaw, max_yaw], rad")
    scale_range: float = Field(0.05, ge=0.0, lt=1.0, description="scale drawn uniformly in [1 - s, 1 + s]")
    translation: float = Field(0.0, ge=0.0, le=20.0,
                               description="x and y shift drawn uniformly in [-t, t] metres, after rotation")
    points: PointAugmentConfig = Field(default_factory=PointAugmentConfig)
    gt_sampling: GtSamplingConfig = Field(default_factory=GtSamplingConfig)


class Augmentation(NamedTuple):
    """One drawn augmentation: flip in y first, then rotate by `yaw` about +z, then scale, then shift."""

    flip_y: bool = False
    yaw: float = 0.0
    scale: float = 1.0
    shift: tuple[float, float] = (0.0, 0.0)

    def matrix(self) -> np.ndarray:
        """The 4x4 float64 matrix A acting on ego-frame points."""
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"augmentation scale must be a positive finite number, got {self.scale!r}")
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        a = np.eye(4)
        a[:3, :3] = self.scale * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        if self.flip_y:
            a[:3, 1] *= -1.0
        a[:2, 3] = self.shift
        return a

    def inverse_matrix(self) -> np.ndarray:
        """A^-1, computed in closed form: (F R^T / scale) (p - shift)."""
        a = self.matrix()
        inv = np.eye(4)
        inv[:3, :3] = a[:3, :3].T / self.scale**2
        inv[:3, 3] = -inv[:3, :3] @ a[:3, 3]
        return inv


def sample_augmentation(cfg: AugmentConfig, rng: np.random.Generator) -> Augmentation:
    """Draw one augmentation; always consumes five numbers from `rng` (flip, yaw, scale, shift x, y)."""
    flip, yaw, scale = rng.random(), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)
    shift = rng.uniform(-1.0, 1.0, 2) * cfg.translation
    if not cfg.enabled:
        return Augmentation()
    return Augmentation(bool(flip < cfg.flip_y_prob), float(yaw * cfg.max_yaw),
                        float(1.0 + scale * cfg.scale_range), (float(shift[0]), float(shift[1])))


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles in (-pi, pi], the dataset's convention."""
    return np.angle(np.exp(1j * angle))


def augment_boxes(boxes: Boxes, aug: Augmentation) -> Boxes:
    """`boxes` moved by `aug` (a new Boxes; labels, ignore flags, track ids and scores are copied)."""
    a = aug.matrix()
    center = boxes.center @ a[:3, :3].T + a[:3, 3]
    sign = -1.0 if aug.flip_y else 1.0
    yaw = _wrap(sign * boxes.yaw + aug.yaw)
    return Boxes(center, boxes.size * aug.scale, yaw, boxes.label.copy(), boxes.ignore.copy(),
                 boxes.track_id.copy(), None if boxes.score is None else boxes.score.copy())


def augment_scan(scan: Scan, aug: Augmentation) -> Scan:
    """`scan` with points A p and pose P A^-1 (a new Scan)."""
    return Scan(transform_points(scan.points, aug.matrix()), scan.timestamp, scan.pose @ aug.inverse_matrix(),
                None if scan.beam is None else scan.beam.copy())


def apply_augmentation(frame: Frame, aug: Augmentation) -> Frame:
    """`frame` with `aug` applied to every scan, pose and box (a new Frame; the input is untouched)."""
    return Frame(key=augment_scan(frame.key, aug), past=[augment_scan(s, aug) for s in frame.past],
                 boxes=augment_boxes(frame.boxes, aug), frame_id=frame.frame_id)


def augment_frame(frame: Frame, cfg: AugmentConfig, rng: np.random.Generator, bank: ObjectBank | None = None,
                  region: tuple[tuple[float, float], tuple[float, float]] | None = None, min_points: int = 1,
                  drop_sparse: bool = False) -> Frame:
    """The whole augmentation of one sample, drawn from `rng` (a new Frame; the input is untouched):
    ground-truth sampling from `bank` inside `region` (x_range, y_range) when enabled and given, then the
    global transform, then beam subsampling and point dropout (boxes thinned below `min_points` ignored, or
    dropped with `drop_sparse`: point_augment.thinned_boxes)."""
    if cfg.enabled and cfg.gt_sampling.enabled and bank is not None and len(bank):
        if region is None:
            raise ValueError("ground-truth sampling needs the annotated region (x_range, y_range)")
        frame = paste_objects(frame, bank, cfg.gt_sampling, rng, *region)
    frame = apply_augmentation(frame, sample_augmentation(cfg, rng))
    return augment_points(frame, cfg.points, rng, min_points, drop_sparse) if cfg.enabled else frame
