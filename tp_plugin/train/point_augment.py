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
scan shows.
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


def augment_points(frame: Frame, cfg: PointAugmentConfig, rng: np.random.Generator) -> Frame:
    """Every scan of `frame` through one draw of beam subsampling and dropout (a new Frame; boxes copied)."""
    beams = beam_count(frame.key)
    draw = sample_points_draw(cfg, rng, beams or None)
    if draw.factor == 1 and draw.dropout == 0:
        return frame
    out = Frame(key=augment_scan_points(frame.key, draw, rng),
                past=[augment_scan_points(s, draw, rng) for s in frame.past],
                boxes=frame.boxes, frame_id=frame.frame_id)
    out.boxes = emptied_boxes_ignored(frame, out)
    return out


def emptied_boxes_ignored(before: Frame, after: Frame) -> Boxes:
    """`after`'s boxes, with those ignored that had points in `before`'s keyframe and have none left in any
    scan of `after` (the dataset's rule: an object no scan shows is not a positive). Past scans are searched
    with the box held static in the world (a moving object's past points may then be missed: it stays a
    positive only if its keyframe or a static view of it keeps a point)."""
    b = after.boxes
    scans = (after.key, *after.past)
    grids: list[PointGrid | None] = [None] * len(scans)  # built for a scan only when a box is looked up in it
    key_grid = PointGrid(before.key.points)
    ignore = b.ignore.copy()
    for m in np.flatnonzero(~b.ignore):
        if not len(inside_near(key_grid, before.key.points, b.center[m], b.size[m], float(b.yaw[m]))):
            continue  # its positivity came from the past scans alone: left as it is
        for k, scan in enumerate(scans):
            grid = grids[k] = grids[k] or PointGrid(scan.points)
            t = relative_transform(scan.pose, after.key.pose)
            center = t[:3, :3] @ b.center[m] + t[:3, 3]
            yaw = float(b.yaw[m] + np.arctan2(t[1, 0], t[0, 0]))
            if len(inside_near(grid, scan.points, center, b.size[m], yaw)):
                break
        else:
            ignore[m] = True
    if not (ignore != b.ignore).any():
        return b
    return Boxes(b.center, b.size, b.yaw, b.label, ignore, b.track_id, b.score)
