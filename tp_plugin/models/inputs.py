"""Model inputs from scans: single-scan points and multi-scan aggregation with a time-lag channel.

Host-side numpy (no graph): the runtime and the data loaders call these, then `prepare_points`.
Multi-scan aggregation moves each past scan into the key scan's ego frame with
`relative_transform(key.pose, past.pose)` (the paper's "preprocessing" motion compensation) and
appends a column holding the scan's age, ``key.timestamp - scan.timestamp`` in seconds (0 for the
key scan). Used by `mf_pointpillars` and by TimePillars' `preprocessing` motion variant.
`aggregate_in_range` is the same cloud already range-filtered, as the runtime needs it: it moves only the
points a cheap bound cannot rule out of the grid.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tp_plugin.data.transforms import relative_transform, transform_points
from tp_plugin.data.types import BevGrid, Frame, Scan

from .pillars import check_cloud, in_range_mask


def scan_points(scan: Scan) -> np.ndarray:
    """The scan's x, y, z, intensity columns, (N, 4) float32."""
    return check_cloud(scan.points, 4, "Scan.points")


def aggregate_scans(key: Scan, past: Sequence[Scan], num_scans: int, time_lag: bool = True) -> np.ndarray:
    """The key scan plus its `num_scans - 1` newest past scans, all in the key's ego frame.

    `past` is newest first (as in Frame.past); fewer past scans than asked are used as they are.
    Returns (N, 5) float32 x, y, z, intensity, time_lag, or (N, 4) without the time lag.
    """
    if num_scans < 1:
        raise ValueError(f"num_scans must be >= 1, got {num_scans}")
    clouds = []
    for k, scan in enumerate([key, *list(past)[: num_scans - 1]]):
        pts = scan_points(scan)
        if k > 0:
            lag = key.timestamp - scan.timestamp
            if not np.isfinite(lag) or lag < 0:
                raise ValueError(f"past scan {k} has timestamp {scan.timestamp}, not older than the key "
                                 f"scan's {key.timestamp}; Frame.past must hold older scans, newest first")
            pts = transform_points(pts, relative_transform(key.pose, scan.pose))
        else:
            lag = 0.0
        if time_lag:
            pts = np.concatenate([pts, np.full((len(pts), 1), lag, dtype=np.float32)], axis=1)
        clouds.append(pts)
    return np.concatenate(clouds, axis=0)


def frame_points(frame: Frame, num_scans: int = 1, time_lag: bool = False) -> np.ndarray:
    """A frame's model input cloud: its key scan alone, or aggregated with its past scans."""
    if num_scans == 1 and not time_lag:
        return scan_points(frame.key)
    return aggregate_scans(frame.key, frame.past, num_scans, time_lag)


PREFILTER_MARGIN = 1.0
"""Metres by which aggregate_in_range's float32 bound on a moved point's x and y is widened. A point the exact
mask keeps lies within the grid's bounds after the move, so before it within those bounds plus the move's shift
(both at most PREFILTER_REACH, else no bound is used): its float32 bound, a few roundings of 6e-8 of terms of
that size, is off by at most about 0.3 m, well inside the margin."""
PREFILTER_REACH = 1e5


def aggregate_in_range(key: Scan, past: Sequence[Scan], num_scans: int, time_lag: bool, grid: BevGrid) -> np.ndarray:
    """`aggregate_scans(...)` with only its rows that `in_range_mask(..., grid)` keeps, in the same order.

    The same float32 rows: a past scan's points are first bounded in float32 (x and y of the move, widened
    by PREFILTER_MARGIN), and only those that can land in the grid's x, y range are moved, by
    `transform_points`, whose arithmetic is per point; the exact range mask then runs on them.
    """
    if num_scans < 1:
        raise ValueError(f"num_scans must be >= 1, got {num_scans}")
    clouds = []
    for k, scan in enumerate([key, *list(past)[: num_scans - 1]]):
        pts = scan_points(scan)
        lag = 0.0
        if k > 0:
            lag = key.timestamp - scan.timestamp
            if not np.isfinite(lag) or lag < 0:
                raise ValueError(f"past scan {k} has timestamp {scan.timestamp}, not older than the key "
                                 f"scan's {key.timestamp}; Frame.past must hold older scans, newest first")
            with np.errstate(over="ignore"):
                overflows = time_lag and not np.isfinite(np.float32(lag))
            if overflows:
                continue  # the float32 lag column overflows: the range mask would drop every row of this scan
            move = relative_transform(key.pose, scan.pose)
            pts = transform_points(np.compress(_may_land_in(pts, move, grid), pts, axis=0), move)
        pts = np.compress(in_range_mask(pts, grid), pts, axis=0)  # compress: 10x a boolean index on rows
        if time_lag:
            pts = np.concatenate([pts, np.full((len(pts), 1), lag, dtype=np.float32)], axis=1)
        clouds.append(pts)
    return np.concatenate(clouds, axis=0)


def _may_land_in(points: np.ndarray, move: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Bool (N,): False only where the moved x or y is surely outside the grid's range (a float32 bound).

    The bound's margin assumes a rigid move (an orthonormal rotation: a point's distance is kept); any other move
    gets no bound."""
    t = np.asarray(move, dtype=np.float64)
    bounds = np.array([*grid.x_range, *grid.y_range, *grid.z_range], dtype=np.float64)
    if not (np.isfinite(t).all() and np.isfinite(bounds).all() and np.abs(t[:3, 3]).max() <= PREFILTER_REACH
            and np.abs(bounds).max() <= PREFILTER_REACH
            and np.abs(t[:3, :3].T @ t[:3, :3] - np.eye(3)).max() <= 1e-6):
        return np.ones(len(points), dtype=bool)  # no bound: transform_points and the exact mask decide
    keep = np.ones(len(points), dtype=bool)
    with np.errstate(invalid="ignore", over="ignore"):
        for row, (lo, hi) in enumerate((grid.x_range, grid.y_range)):
            r = t[row].astype(np.float32)
            moved = points[:, 0] * r[0] + points[:, 1] * r[1] + points[:, 2] * r[2] + r[3]
            keep &= ~((moved < lo - PREFILTER_MARGIN) | (moved >= hi + PREFILTER_MARGIN))
    return keep
