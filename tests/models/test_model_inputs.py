"""Multi-scan aggregation: past scans moved into the key ego frame, plus a time-lag column."""

from __future__ import annotations

import numpy as np
import pytest

from tp_plugin.data.transforms import pose_from_xy_yaw
from tp_plugin.data.types import BevGrid, Frame, Scan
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


def rig(rng: np.random.Generator, n: int, yaw: float, tilt: float) -> np.ndarray:
    """A 4x4 move with a yaw, a small roll and pitch and a shift of a few metres."""
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    cr, sr = np.cos(tilt), np.sin(tilt)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    out = np.eye(4)
    out[:3, :3] = rz @ rx
    out[:3, 3] = rng.uniform(-6, 6, 3)
    return out


@pytest.mark.parametrize("yaw", [0.0, 0.05, 1.3, np.pi])
@pytest.mark.parametrize("time_lag", [True, False])
def test_aggregate_in_range_is_the_filtered_aggregate(yaw: float, time_lag: bool) -> None:
    """The same float32 rows, in the same order, as aggregate_scans then in_range_mask (the oracle), with points
    put just inside and just outside every bound after the move, and non-finite values in every column."""
    from tp_plugin.data.transforms import relative_transform
    from tp_plugin.data.types import BevGrid
    from tp_plugin.models.inputs import aggregate_in_range
    from tp_plugin.models.pillars import in_range_mask

    rng = np.random.default_rng(int(yaw * 100) + time_lag)
    grid = BevGrid(x_range=(0.0, 120.0), y_range=(-40.0, 40.0), z_range=(-3.0, 5.0), cell_size=0.4)
    key_pose = pose_from_xy_yaw(30.0, -4.0, 0.4)
    scans = [Scan(np.zeros((0, 4), np.float32), 1.0, key_pose)]
    for k in (1, 2):
        pose = key_pose @ rig(rng, 0, yaw * k / 2, 0.02 * k)
        move = relative_transform(key_pose, pose)
        pts = np.c_[rng.uniform(-200, 200, (20000, 2)), rng.uniform(-5, 7, 20000), rng.uniform(0, 1, 20000)]
        # points that land 1e-4 m either side of each bound of the grid after the move
        edge = np.c_[rng.uniform(1, 119, (800, 2)), rng.uniform(-2.5, 4.5, 800)]
        edge[:, 1] -= 60.0
        for i, b in enumerate((0.0, 120.0, -40.0, 40.0)):
            edge[200 * i: 200 * i + 200, i // 2] = b + rng.choice([-1e-4, 1e-4, 0.0], 200)
        back = (np.linalg.inv(move) @ np.c_[edge, np.ones(len(edge))].T).T[:, :3]
        pts = np.r_[pts, np.c_[back, rng.uniform(0, 1, len(back))]].astype(np.float32)
        pts[rng.choice(len(pts), 40, replace=False), rng.integers(0, 4, 40)] = np.nan
        pts[rng.choice(len(pts), 10, replace=False), rng.integers(0, 3, 10)] = np.inf
        scans.append(Scan(pts, 1.0 - 0.1 * k, pose))
    scans[0] = Scan(scans[1].points[::-1].copy(), 1.0, key_pose)  # a key scan with edge points and NaNs too
    with np.errstate(invalid="ignore"):  # inf * 0 in the moves of the non-finite points
        full = aggregate_scans(scans[0], scans[1:], 3, time_lag)
        got = aggregate_in_range(scans[0], scans[1:], 3, time_lag, grid)
    expected = full[in_range_mask(full, grid)]
    assert got.dtype == np.float32 and 1500 < len(got) < len(full) // 4
    np.testing.assert_array_equal(got, expected)
    with np.errstate(invalid="ignore"):
        assert aggregate_in_range(scans[0], scans[1:], 2, time_lag, grid).shape[0] < len(got)


def test_aggregate_in_range_without_a_bound_moves_every_point() -> None:
    """An unbounded z range or a huge shift: no prefilter, and still the filtered aggregate."""
    from tp_plugin.data.types import BevGrid
    from tp_plugin.models import inputs
    from tp_plugin.models.pillars import in_range_mask

    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-150, 150, (5000, 3)), rng.uniform(0, 1, 5000)].astype(np.float32)
    key = Scan(pts, 1.0, pose_from_xy_yaw(0.0, 0.0, 0.0))
    for grid, far in ((BevGrid(z_range=(-np.inf, np.inf)), 0.0), (BevGrid(), 3e5)):
        past = Scan(pts + np.float32(far), 0.9, pose_from_xy_yaw(-far, -far, 0.2))
        assert inputs._may_land_in(past.points, inputs.relative_transform(key.pose, past.pose), grid).all()
        full = aggregate_scans(key, [past], 2)
        np.testing.assert_array_equal(inputs.aggregate_in_range(key, [past], 2, True, grid),
                                      full[in_range_mask(full, grid)])


def test_aggregate_in_range_edge_moves_and_lags() -> None:
    """A move that is not rigid gets no bound (the margin assumes distances are kept), and a time lag that
    overflows float32 drops its scan, as the range mask drops its inf rows: both still the filtered aggregate."""
    from tp_plugin.data.types import BevGrid
    from tp_plugin.models import inputs
    from tp_plugin.models.pillars import in_range_mask

    rng = np.random.default_rng(4)
    grid = BevGrid()
    pts = np.c_[rng.uniform(-150, 150, (4000, 3)), rng.uniform(0, 1, 4000)].astype(np.float32)
    sheared = np.eye(4)
    sheared[0, 1] = 0.5  # x' = x + 0.5 y
    assert inputs._may_land_in(pts, sheared, grid).all()
    key = Scan(pts, 1e39, np.eye(4))
    past = Scan(pts, 0.0, pose_from_xy_yaw(1.0, 0.0, 0.0))
    with np.errstate(over="ignore"):
        full = aggregate_scans(key, [past], 2)
    assert np.isinf(full[len(pts):, 4]).all()
    np.testing.assert_array_equal(inputs.aggregate_in_range(key, [past], 2, True, grid),
                                  full[in_range_mask(full, grid)])


@pytest.mark.parametrize("rows", [300, 9000])  # both sides of the transposed copy's threshold
@pytest.mark.parametrize("columns", [4, 5])
def test_in_range_mask_against_a_loop_over_points(rows: int, columns: int) -> None:
    """in_range_mask against a per-point loop: float32 comparisons (lo <= v < hi for x, y, z), every column
    finite; points on, and one float32 step either side of, every bound; NaN and inf in every column; a grid
    with an infinite z range."""
    import math

    from tp_plugin.models.pillars import in_range_mask

    rng = np.random.default_rng(rows + columns)
    for grid in (BevGrid(x_range=(0.3, 51.2), y_range=(-25.6, 25.6), z_range=(-2.0, 4.0), cell_size=0.2),
                 BevGrid(x_range=(0.3, 1.7), y_range=(-0.7, 0.9), z_range=(-math.inf, math.inf), cell_size=0.1)):
        pts = rng.uniform(-60, 60, (rows, columns)).astype(np.float32)
        for c, bounds in enumerate((grid.x_range, grid.y_range, grid.z_range)):
            for b in bounds:
                if math.isfinite(b):
                    v = np.float32(b)
                    for value in (v, np.nextafter(v, np.float32(np.inf)), np.nextafter(v, np.float32(-np.inf))):
                        pts[rng.integers(0, rows, rows // 30), c] = value
        for c in range(columns):
            for value in (np.nan, np.inf, -np.inf):
                pts[rng.integers(0, rows, rows // 50), c] = value
        expected = []
        for p in pts:
            ok = all(math.isfinite(float(v)) for v in p)
            for c, (lo, hi) in enumerate((grid.x_range, grid.y_range, grid.z_range)):
                ok = ok and np.float32(lo) <= p[c] < np.float32(hi)
            expected.append(ok)
        got = in_range_mask(pts, grid)
        assert got.dtype == bool and 0 < got.sum() < rows
        np.testing.assert_array_equal(got, np.array(expected))
