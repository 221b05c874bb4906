"""Multi-scan aggregation: past scans moved into the key ego frame, plus a time-lag column."""

from __future__ import annotations

import numpy as np
import pytest

from tp_plugin.data.transforms import pose_from_xy_yaw
from tp_plugin.data.types import Frame, Scan
from tp_plugin.models.inputs import aggregate_scans, frame_points


def world_scan(world_xyz: np.ndarray, pose: np.ndarray, t: float, intensity: float) -> Scan:
    """A scan that sees the given world points from an ego at `pose`."""
    homo = np.c_[world_xyz, np.ones(len(world_xyz))]
    ego = (np.linalg.inv(pose) @ homo.T).T[:, :3]
    return Scan(np.c_[ego, np.full(len(ego), intensity)].astype(np.float32), t, pose)


def test_past_scans_land_on_the_same_world_points_in_the_key_frame() -> None:
    rng = np.random.default_rng(0)
    world = rng.uniform(-20, 20, size=(50, 3))
    poses = [pose_from_xy_yaw(10.0, 3.0, 0.3), pose_from_xy_yaw(8.5, 2.6, 0.27),
             pose_from_xy_yaw(7.0, 2.2, 0.22), pose_from_xy_yaw(5.0, 1.5, 0.1)]
    scans = [world_scan(world, p, 1.0 - 0.1 * k, 0.1 * (k + 1)) for k, p in enumerate(poses)]
    out = aggregate_scans(scans[0], scans[1:], num_scans=3)
    assert out.shape == (150, 5) and out.dtype == np.float32
    for k in range(3):  # the same world points, seen from the key ego
        np.testing.assert_allclose(out[50 * k: 50 * (k + 1), :3], scans[0].points[:, :3], atol=1e-4)
        np.testing.assert_allclose(out[50 * k: 50 * (k + 1), 3], 0.1 * (k + 1), rtol=1e-6)
        np.testing.assert_allclose(out[50 * k: 50 * (k + 1), 4], 0.1 * k, atol=1e-6)
    no_lag = aggregate_scans(scans[0], scans[1:], num_scans=2, time_lag=False)
    assert no_lag.shape == (100, 4)
    short = aggregate_scans(scans[0], scans[1:2], num_scans=3)  # fewer past scans than asked
    assert short.shape == (100, 5)


def test_frame_points_and_errors() -> None:
    key = Scan(np.ones((7, 6), np.float32), 2.0, np.eye(4))
    newer = Scan(np.ones((3, 4), np.float32), 2.5, np.eye(4))
    assert frame_points(Frame(key)).shape == (7, 4)
    assert frame_points(Frame(key), 1, time_lag=True).shape == (7, 5)
    with pytest.raises(ValueError, match="not older than the key"):
        frame_points(Frame(key, [newer]), num_scans=2, time_lag=True)
    with pytest.raises(ValueError, match="num_scans must be >= 1"):
        aggregate_scans(key, [], 0)
