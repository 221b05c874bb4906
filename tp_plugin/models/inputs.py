"""Model inputs from scans: single-scan points and multi-scan aggregation with a time-lag channel.

Host-side numpy (no graph): the runtime and the data loaders call these, then `prepare_points`.
Multi-scan aggregation moves each past scan into the key scan's ego frame with
`relative_transform(key.pose, past.pose)` (the paper's "preprocessing" motion compensation) and
appends a column holding the scan's age, ``key.timestamp - scan.timestamp`` in seconds (0 for the
key scan). Used by `mf_pointpillars` and by TimePillars' `preprocessing` motion variant.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tp_plugin.data.transforms import relative_transform, transform_points
from tp_plugin.data.types import Frame, Scan

from .pillars import check_cloud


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
