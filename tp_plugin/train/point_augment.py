"""Point-level augmentation of a training sample: beam subsampling and point dropout.

Both act on every scan of a sample with one draw, as one sensor would: a sample whose beams are
subsampled sees every scan through the same sparser sensor.

- **Beam subsampling** keeps the points of every `factor`-th laser (beam index modulo `factor` equal to
  a drawn offset), so a 128-beam scan is seen as 64 or 32 beams with twice or four times the spacing,
  the way a sparser sensor of the same field of view would see it. It reads `Scan.beam` (the synthetic
  world's render cache keeps it); a scan without beam indices is left as it is.
- **Point dropout** removes a drawn fraction in [0, max_fraction] of the points of each scan, each
  point independently (the sensor's returns are independent given the geometry).

A box whose points are all gone from every scan becomes `ignore`, as the dataset marks an object that no
scan shows; with the training's `data.min_points` and `sparse_boxes` (tp_plugin.train.batches), a box the
thinning left with fewer than min_points points is treated as the sparse boxes before augmentation are
(ignored, or background), so that a 32-beam view of a 3-point pedestrian does not stay a positive on its
last one or two points.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from pydantic import Field, field_validator

from registry import ConfigModel
from tp_plugin.data.transforms import relative_transform
from tp_plugin.data.types import Boxes, Frame, Scan

from .gt_sampling import PointGrid, beam_count, inside_near


class PointAugmentConfig(ConfigModel):
    """Beam subsampling and point dropout (see tp_plugin.train.point_augment)."""

    beam_subsample_prob: float = Field(0.0, ge=0.0, le=1.0,
                                       description="probability that a sample keeps every factor-th beam only")
    beam_factors: tuple[int, ...] = Field((2, 4), min_length=1,
                                          description="subsampling factors, one drawn uniformly (2: 128 -> 64)")
    min_beams: int = Field(16, ge=1, description="a factor that would leave fewer beams than this is not drawn "
                                                  "(a 32-beam scan is seen as 16 at most)")
    max_dropout: float = Field(0.0, ge=0.0, lt=1.0,
                               description="a fraction drawn uniformly in [0, max_dropout] of each scan's points "
                                           "is dropped")

    @field_validator("beam_factors")
    @classmethod
    def _factors(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if any(f < 2 or f > 16 for f in value):
            raise ValueError(f"beam_factors must lie in [2, 16], got {list(value)}")
        return value


class PointDraw(NamedTuple):
    """One sample's draw: keep beams with index % factor == offset (factor 1: all), drop `dropout` of the points."""

    factor: int = 1
    offset: int = 0
    dropout: float = 0.0


def sample_points_draw(cfg: PointAugmentConfig, rng: np.random.Generator, beams: int | None = None) -> PointDraw:
    """One draw for a sensor of `beams` lasers (None: unknown, every factor allowed); always consumes four
    numbers from `rng`, so later draws do not depend on the settings."""
    u_sub, u_factor, u_offset, u_drop = rng.random(4)
    factors = [f for f in cfg.beam_factors if beams is None or beams // f >= cfg.min_beams]
    factor = 1
    if u_sub < cfg.beam_subsample_prob and factors:
        factor = factors[min(int(u_factor * len(factors)), len(factors) - 1)]
    return PointDraw(factor, min(int(u_offset * factor), factor - 1), float(u_drop * cfg.max_dropout))


def _keep(scan: Scan, keep: np.ndarray) -> Scan:
    return Scan(scan.points[keep], scan.timestamp, scan.pose, None if scan.beam is None else scan.beam[keep])


def augment_scan_points(scan: Scan, draw: PointDraw, rng: np.random.Generator) -> Scan:
    """`scan` seen through the drawn sensor: beams subsampled, then points dropped (a new Scan)."""
    keep = np.ones(len(scan.points), bool)
    if draw.factor > 1 and scan.beam is not None:
        keep &= (scan.beam.astype(np.int64) % draw.factor) == draw.offset
    if draw.dropout > 0:
        keep &= rng.random(len(scan.points)) >= draw.dropout
    return _keep(scan, np.flatnonzero(keep))


def augment_points(frame: Frame, cfg: PointAugmentConfig, rng: np.random.Generator, min_points: int = 1,
                   drop_sparse: bool = False) -> Frame:
    """Every scan of `frame` through one draw of beam subsampling and dropout (a new Frame). Boxes the draw
    thinned below `min_points` points are ignored, or dropped to background with `drop_sparse`: see
    `thinned_boxes`."""
    beams = beam_count(frame.key)
    draw = sample_points_draw(cfg, rng, beams or None)
    if draw.factor == 1 and draw.dropout == 0:
        return frame
    out = Frame(key=augment_scan_points(frame.key, draw, rng),
                past=[augment_scan_points(s, draw, rng) for s in frame.past],
                boxes=frame.boxes, frame_id=frame.frame_id)
    out.boxes = thinned_boxes(frame, out, min_points, drop_sparse)
    return out


def thinned_boxes(before: Frame, after: Frame, min_points: int = 1, drop_sparse: bool = False) -> Boxes:
    """`after`'s boxes with the training's sparse-box rule applied to what the thinning left.

    A box that had points in `before`'s keyframe is sparse when no point of it is left in any scan of
    `after`, or when fewer than `min_points` are left of the `min_points` or more it had: sparse boxes are
    ignored (masked out), or removed with `drop_sparse` (their cells become background, as
    `sparse_boxes: background` does before augmentation). Points are counted in every scan, past scans
    with the box held static in the world (a moving object's past points may be missed there; the rule
    then acts only on what it counted before and after). A box whose positivity came from past scans
    alone is left as it is."""
    b = after.boxes
    sides = ((before.key, *before.past), (after.key, *after.past))
    key_grid = PointGrid(before.key.points)
    # (0 before / 1 after, scan): built when first looked up; before's keyframe is needed for every box
    grids: dict[tuple[int, int], PointGrid] = {(0, 0): key_grid}

    def count(m: int, side: int) -> int:
        """Box m's points in one side's scans, counted scan by scan until min_points are found."""
        n = 0
        for k, scan in enumerate(sides[side]):
            if (side, k) not in grids:
                grids[side, k] = PointGrid(scan.points)
            t = relative_transform(scan.pose, after.key.pose)
            center = t[:3, :3] @ b.center[m] + t[:3, 3]
            yaw = float(b.yaw[m] + np.arctan2(t[1, 0], t[0, 0]))
            n += len(inside_near(grids[side, k], scan.points, center, b.size[m], yaw))
            if n >= min_points:
                break
        return n

    sparse = np.zeros(len(b.center), bool)
    for m in np.flatnonzero(~b.ignore).tolist():
        if not len(inside_near(key_grid, before.key.points, b.center[m], b.size[m], float(b.yaw[m]))):
            continue  # its positivity came from the past scans alone: left as it is
        left = count(m, 1)
        sparse[m] = left == 0 or (left < min_points and count(m, 0) >= min_points)
    if not sparse.any():
        return b
    if drop_sparse:
        return b.select(np.flatnonzero(~sparse))
    return Boxes(b.center, b.size, b.yaw, b.label, b.ignore | sparse, b.track_id, b.score)
