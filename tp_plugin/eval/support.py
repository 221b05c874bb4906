"""Points inside 3D boxes: which points of a scan lie in which box, and how many boxes have (almost) none.

A point is inside a box when its offset from the box centre, turned into the box's frame, satisfies
``|along| <= length / 2``, ``|across| <= width / 2`` and ``|z - cz| <= height / 2`` (the rotated BEV
footprint and the z extent; the boundary counts as inside). `margin` grows every box by that much on
each side. Points and boxes are in the same frame (the ego frame of the scan).

The work is done on (point, box) pairs that survive a coarse prefilter: the points are binned on a
uniform BEV grid of `cell` metres, every box marks the cells its bounding circle's square touches,
and only the points of those cells are paired with the boxes that marked them; the exact test then
runs on those pairs. Everything is vectorised with numpy; a scan of 150k points and a few hundred
boxes takes a few milliseconds.

"Unsupported" boxes (the `tp run` diagnostic, issue 22): detections with fewer than
SUPPORT_MIN_POINTS points of their own scan inside. It is measured on a model's output, never used
to filter it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from tp_plugin.data.types import Boxes

SUPPORT_MIN_POINTS = 3
"""A detection with fewer points of its scan inside than this is "unsupported"."""
MAX_CELL_ENTRIES = 2_000_000
"""The prefilter's (box, cell) entries stay below this: huge boxes get coarser cells (the result is the
same, only the prefilter is looser)."""
WIDE_REGION_M = 10_000.0
"""Boxes spread wider than this (absurd sizes or positions) have their squares clipped to the points' extent."""
MAX_GRID_CELLS = 1_000_000
"""The prefilter's grid stays below this many cells: a huge spread of points gets coarser cells."""


class BoxSupport(NamedTuple):
    """How many points of one scan lie inside each of a frame's boxes, and the summary counts."""

    counts: np.ndarray  # (M,) int64: points inside each box
    min_points: int  # the threshold below which a box is unsupported

    @property
    def boxes(self) -> int:
        return len(self.counts)

    @property
    def unsupported(self) -> int:
        """Boxes with fewer than `min_points` points inside."""
        return int((self.counts < self.min_points).sum())

    @property
    def empty(self) -> int:
        """Boxes with no point inside."""
        return int((self.counts == 0).sum())


def _xyz(points: np.ndarray) -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"points must have shape (N, >=3), got {arr.shape}")
    return arr[:, :3]


class _BoxArrays(NamedTuple):
    """The boxes that can hold a point (finite, non-negative extents), one contiguous array per value."""

    rows: np.ndarray  # (K,) int64 rows of these boxes in the Boxes
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    half_length: np.ndarray  # grown by the margin, as the other half extents
    half_width: np.ndarray
    half_height: np.ndarray
    cos: np.ndarray
    sin: np.ndarray

    @classmethod
    def of(cls, boxes: Boxes, margin: float) -> _BoxArrays:
        half = boxes.size / 2.0 + margin
        ok = np.isfinite(boxes.center).all(axis=1) & np.isfinite(half).all(axis=1) & np.isfinite(boxes.yaw)
        ok &= (half >= 0.0).all(axis=1)
        rows = np.flatnonzero(ok)
        c, h, yaw = boxes.center[rows], half[rows], boxes.yaw[rows]
        cols = (c[:, 0], c[:, 1], c[:, 2], h[:, 0], h[:, 1], h[:, 2], np.cos(yaw), np.sin(yaw))
        return cls(rows, *(np.ascontiguousarray(v, dtype=np.float64) for v in cols))

    def contains(self, x: np.ndarray, y: np.ndarray, z: np.ndarray | None, box: np.ndarray,
                 grow: float = 0.0) -> np.ndarray:
        """Bool (P,): point (x[k], y[k], z[k]) inside box[k] (a row of these arrays); z None tests the
        footprint only; `grow` widens the footprint by that much on each side."""
        dx, dy = x - self.x[box], y - self.y[box]
        cos, sin = self.cos[box], self.sin[box]
        inside = np.abs(cos * dx + sin * dy) <= self.half_length[box] + grow
        inside &= np.abs(cos * dy - sin * dx) <= self.half_width[box] + grow
        if z is not None:
            inside &= np.abs(z - self.z[box]) <= self.half_height[box]
        return inside


def _grid_cells(v: np.ndarray, origin: float, scale: float) -> np.ndarray:
    """Cell numbers along one axis of coordinates v at or beyond `origin` (truncation is floor there).

    One formula, in the points' dtype, for the points and for the boxes' squares: it is monotonic in v, so
    a point inside a box's square falls in one of the square's cells.
    """
    return ((v - v.dtype.type(origin)) * v.dtype.type(scale)).astype(np.int64)


def point_box_pairs(points: np.ndarray, boxes: Boxes, *, margin: float = 0.0,
                    cell: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(point index, box index) int64 arrays: one pair for every point inside a box (in no particular order).

    `points` (N, >=3): x, y, z first (other columns are ignored). Points or boxes that are not finite
    are in no pair. `margin` (m) grows each box on every side; `cell` (m) is the prefilter's cell.
    """
    xyz = _xyz(points)
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if not cell > 0:
        raise ValueError(f"cell must be positive, got {cell!r}")
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be finite and >= 0, got {margin!r}")
    b = _BoxArrays.of(boxes, margin)
    if not len(xyz) or not len(b.rows):
        return none
    dtype = xyz.dtype if xyz.dtype in (np.float32, np.float64) else np.dtype(np.float64)
    x, y = xyz[:, 0].astype(dtype, copy=False), xyz[:, 1].astype(dtype, copy=False)
    radius = np.hypot(b.half_length, b.half_width)  # the bounding circle of each footprint
    lo_x, hi_x, lo_y, hi_y = b.x - radius, b.x + radius, b.y - radius, b.y + radius
    if max(hi_x.max() - lo_x.min(), hi_y.max() - lo_y.min()) > WIDE_REGION_M:  # clip to the points' extent
        finite = np.isfinite(x) & np.isfinite(y)
        if not finite.any():
            return none
        fx, fy = x[finite], y[finite]
        lo_x, hi_x = np.maximum(lo_x, float(fx.min())), np.minimum(hi_x, float(fx.max()))
        lo_y, hi_y = np.maximum(lo_y, float(fy.min())), np.minimum(hi_y, float(fy.max()))
        keep = np.flatnonzero((lo_x <= hi_x) & (lo_y <= hi_y))  # squares that overlap the points
        if not len(keep):
            return none
        b = _BoxArrays(*(v[keep] for v in b))
        lo_x, hi_x, lo_y, hi_y = lo_x[keep], hi_x[keep], lo_y[keep], hi_y[keep]
    # the grid spans the boxes' squares, in the points' dtype (rounding to it is monotonic too)
    ox, oy = float(lo_x.astype(dtype).min()), float(lo_y.astype(dtype).min())
    span_x, span_y = float(hi_x.max()) - ox, float(hi_y.max()) - oy
    squares = float(((hi_x - lo_x + cell) * (hi_y - lo_y + cell)).sum())
    cell = max(cell, float(np.sqrt((span_x + cell) * (span_y + cell) / MAX_GRID_CELLS)),
               float(np.sqrt(squares / MAX_CELL_ENTRIES)))
    scale = 1.0 / cell
    with np.errstate(invalid="ignore"):  # NaN points fail every comparison
        near = (x >= ox) & (x <= hi_x.max()) & (y >= oy) & (y <= hi_y.max())
    candidates = np.flatnonzero(near)
    if not len(candidates):
        return none
    i0 = _grid_cells(lo_x.astype(dtype), ox, scale)
    j0 = _grid_cells(lo_y.astype(dtype), oy, scale)
    i1 = _grid_cells(hi_x.astype(dtype), ox, scale)
    j1 = _grid_cells(hi_y.astype(dtype), oy, scale)
    ny = int(j1.max()) + 1
    # how far a point's cell number, rounded in `dtype`, can put it outside that cell (a few ulps of the span)
    slack = 1e-3 * cell + 8.0 * float(np.finfo(dtype).eps) * (max(span_x, span_y) + max(abs(ox), abs(oy)) + cell)
    entry_box, entry_cell = _cell_entries(b, i0, i1, j0, j1, ox, oy, cell, ny, slack)
    per_cell = np.bincount(entry_cell, minlength=(int(i1.max()) + 1) * ny)
    first = np.cumsum(per_cell) - per_cell  # each cell's first entry (the entries are sorted by cell)
    point_cell = _grid_cells(x[candidates], ox, scale) * ny + _grid_cells(y[candidates], oy, scale)
    fan = per_cell[point_cell]  # how many boxes each candidate point is paired with
    hit = np.flatnonzero(fan)
    candidates, point_cell, fan = candidates[hit], point_cell[hit], fan[hit]
    total = int(fan.sum())
    if not total:
        return none
    pair_point = np.repeat(candidates, fan)
    local = np.arange(total) - np.repeat(np.cumsum(fan) - fan, fan)
    pair_box = entry_box[np.repeat(first[point_cell], fan) + local]
    px, py, pz = (xyz[pair_point, k].astype(np.float64) for k in range(3))
    inside = b.contains(px, py, pz, pair_box)
    return pair_point[inside], b.rows[pair_box[inside]]


def _cell_entries(b: _BoxArrays, i0: np.ndarray, i1: np.ndarray, j0: np.ndarray, j1: np.ndarray,
                  ox: float, oy: float, cell: float, ny: int, slack: float) -> tuple[np.ndarray, np.ndarray]:
    """(box row, flat cell) of every grid cell that may hold a point of a box, sorted by cell.

    The cells of each box's square, kept when their centre lies in the footprint grown by half a cell
    diagonal plus `slack` on every side: every cell the footprint touches, and `slack` covers the
    rounding of the points' cell numbers.
    """
    nx, nyb = i1 - i0 + 1, j1 - j0 + 1
    per_box = nx * nyb
    total = int(per_box.sum())
    owner = np.repeat(np.arange(len(per_box)), per_box)
    local = np.arange(total) - np.repeat(np.cumsum(per_box) - per_box, per_box)
    ix = i0[owner] + local // nyb[owner]
    iy = j0[owner] + local % nyb[owner]
    grow = cell * np.sqrt(0.5) + slack
    near = b.contains(ox + (ix + 0.5) * cell, oy + (iy + 0.5) * cell, None, owner, grow)
    box, flat = owner[near], (ix * ny + iy)[near]
    order = np.argsort(flat, kind="stable")
    return box[order], flat[order]


def box_point_counts(points: np.ndarray, boxes: Boxes, *, margin: float = 0.0) -> np.ndarray:
    """(M,) int64: how many of the points lie inside each box."""
    _, box = point_box_pairs(points, boxes, margin=margin)
    return np.bincount(box, minlength=len(boxes)).astype(np.int64)


def points_in_boxes(points: np.ndarray, boxes: Boxes, *, margin: float = 0.0) -> np.ndarray:
    """Bool (N,): the points that lie inside at least one box."""
    point, _ = point_box_pairs(points, boxes, margin=margin)
    mask = np.zeros(len(_xyz(points)), dtype=bool)
    mask[point] = True
    return mask


def box_support(points: np.ndarray, boxes: Boxes, min_points: int = SUPPORT_MIN_POINTS) -> BoxSupport:
    """The points of `points` inside each box and the unsupported / empty counts at `min_points`."""
    if min_points < 1:
        raise ValueError(f"min_points must be >= 1, got {min_points}")
    return BoxSupport(box_point_counts(points, boxes), int(min_points))
