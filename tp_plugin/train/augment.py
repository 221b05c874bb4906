"""Global point-cloud augmentation, applied identically to every scan of a sample, its poses and boxes.

One augmentation is a 4x4 matrix about the ego origin, A = scale * R_z(yaw) @ F, with F = diag(1, -1, 1)
when the sample is flipped in y (else the identity). Every scan's ego-frame points become p' = A p and
every pose P (world <- ego) becomes P' = P A^-1, so

- a relative transform T = inv(P_now) P_prev becomes A T A^-1, still a rigid motion (the scale and
  the flip cancel), and a static world point stays static across the augmented scans;
- a box centre c becomes A c, its yaw +yaw for the rotation and its negation for the flip, its size
  times the scale.

The augmented poses themselves are not rigid (they carry 1/scale and the flip); use them through
relative transforms, as the models do. Intensity and any extra point columns are unchanged.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from pydantic import Field

from registry import ConfigModel
from tp_plugin.data.transforms import transform_points
from tp_plugin.data.types import Boxes, Frame, Scan


class AugmentConfig(ConfigModel):
    """Global augmentation of a training sample: flip in y, yaw rotation and scale about the ego origin."""

    enabled: bool = Field(True, description="off: augment_frame returns an unchanged copy")
    flip_y_prob: float = Field(0.5, ge=0.0, le=1.0, description="probability of mirroring y -> -y")
    max_yaw: float = Field(0.1, ge=0.0, le=math.pi, description="yaw drawn uniformly in [-max_yaw, max_yaw], rad")
    scale_range: float = Field(0.05, ge=0.0, lt=1.0, description="scale drawn uniformly in [1 - s, 1 + s]")


class Augmentation(NamedTuple):
    """One drawn augmentation: flip in y first, then rotate by `yaw` about +z, then scale."""

    flip_y: bool = False
    yaw: float = 0.0
    scale: float = 1.0

    def matrix(self) -> np.ndarray:
        """The 4x4 float64 matrix A acting on ego-frame points."""
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"augmentation scale must be a positive finite number, got {self.scale!r}")
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        a = np.eye(4)
        a[:3, :3] = self.scale * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        if self.flip_y:
            a[:3, 1] *= -1.0
        return a

    def inverse_matrix(self) -> np.ndarray:
        """A^-1, computed in closed form (F R^T / scale)."""
        a = self.matrix()
        inv = np.eye(4)
        inv[:3, :3] = a[:3, :3].T / self.scale**2
        return inv


def sample_augmentation(cfg: AugmentConfig, rng: np.random.Generator) -> Augmentation:
    """Draw one augmentation; always consumes three numbers from `rng` (flip, yaw, scale)."""
    flip, yaw, scale = rng.random(), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)
    if not cfg.enabled:
        return Augmentation()
    return Augmentation(bool(flip < cfg.flip_y_prob), float(yaw * cfg.max_yaw),
                        float(1.0 + scale * cfg.scale_range))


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
    return Scan(transform_points(scan.points, aug.matrix()), scan.timestamp, scan.pose @ aug.inverse_matrix())


def apply_augmentation(frame: Frame, aug: Augmentation) -> Frame:
    """`frame` with `aug` applied to every scan, pose and box (a new Frame; the input is untouched)."""
    return Frame(key=augment_scan(frame.key, aug), past=[augment_scan(s, aug) for s in frame.past],
                 boxes=augment_boxes(frame.boxes, aug), frame_id=frame.frame_id)


def augment_frame(frame: Frame, cfg: AugmentConfig, rng: np.random.Generator) -> Frame:
    """Draw one augmentation from `rng` and apply it to the whole frame (a new Frame)."""
    return apply_augmentation(frame, sample_augmentation(cfg, rng))
