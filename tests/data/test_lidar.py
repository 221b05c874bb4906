"""The ray-cast LiDAR against oracles: point-in-solid marching, dense (unculled) casting, geometry."""

from __future__ import annotations

import numpy as np
import pytest

from tp_plugin.data.synthetic import LidarConfig, SpinningLidar
from tp_plugin.data.synthetic.lidar import GROUND
from tp_plugin.data.synthetic.primitives import BOX, CYLINDER, ELLIPSOID, Primitives, intersect, make

SMALL = LidarConfig(beams=24, azimuth_resolution=1.5, vertical_fov=(-25.0, 15.0), focus_fraction=0.3)


def inside(prims: Primitives, p: int, pts: np.ndarray) -> np.ndarray:
    """Independent point-in-solid predicate for primitive p (the oracle of the kernels)."""
    c, s = np.cos(prims.yaw[p]), np.sin(prims.yaw[p])
    rel = pts - prims.center[p]
    x, y, z = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]
    hx, hy, hz = prims.half[p]
    if prims.kind[p] == BOX:
        return (np.abs(x) <= hx) & (np.abs(y) <= hy) & (np.abs(z) <= hz)
    if prims.kind[p] == CYLINDER:
        return (x * x + y * y <= hx * hx) & (np.abs(z) <= hz)
    return (x / hx) ** 2 + (y / hy) ** 2 + (z / hz) ** 2 <= 1.0


def random_scene(rng: np.random.Generator, n: int = 24) -> Primitives:
    parts = []
    for _ in range(n):
        kind = int(rng.integers(0, 3))
        r, a = rng.uniform(3.0, 40.0), rng.uniform(-np.pi, np.pi)
        half = rng.uniform(0.2, 3.0, size=3)
        if kind == CYLINDER:
            half[1] = half[0]
        center = (r * np.cos(a), r * np.sin(a), half[2] + rng.uniform(-0.5, 2.0))
        parts.append(make(kind, center, half, yaw=rng.uniform(-np.pi, np.pi), reflectivity=0.5))
    return Primitives.concat(parts)


def test_kernels_match_marching_oracle():
    rng = np.random.default_rng(1)
    prims = random_scene(rng, 30)
    origin = np.array([0.0, 0.0, 1.9])
    step = 0.005
    checked = hits = 0
    for p in range(len(prims)):
        to_c = prims.center[p] - origin
        ts = np.arange(0.0, np.linalg.norm(to_c) + 6.0, step)
        dirs = to_c + rng.normal(0.0, 1.5, size=(25, 3))  # rays around the solid: hits and misses
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        t = intersect(prims, np.full(len(dirs), p), origin, dirs, 0.0)
        for k in range(len(dirs)):
            occupied = inside(prims, p, origin + ts[:, None] * dirs[k])
            first = ts[np.argmax(occupied)] if occupied.any() else np.inf
            if np.isinf(first):
                assert np.isinf(t[k])
            else:
                assert abs(t[k] - first) <= 1.5 * step, (p, k, t[k], first)
                hits += 1
            checked += 1
    assert hits > 150 and checked - hits > 80


def test_culled_cast_equals_dense_brute_force():
    rng = np.random.default_rng(2)
    special = Primitives.concat([
        make(BOX, (12.0, 0.0, 1.0), (1.0, 3.0, 1.0), yaw=0.3),  # straddles azimuth 0, where columns wrap
        make(BOX, (0.0, 0.0, 2.6), (6.0, 6.0, 0.2)),  # a roof: the sensor is inside its footprint
        make(ELLIPSOID, (-8.0, -0.5, 1.5), (1.0, 2.0, 1.0), yaw=1.0),  # straddles azimuth +-pi
        make(CYLINDER, (0.0, 15.0, 1.0), (1.0, 1.0, 1.0)),
    ])
    prims = Primitives.concat([random_scene(rng, 40), special])
    lidar = SpinningLidar(SMALL)
    ret = lidar.cast(prims, np.random.default_rng(5), ideal=True)
    az0 = float(np.random.default_rng(5).uniform(0.0, lidar.az_step))  # the cast's first draw
    dirs = lidar.directions(az0)
    n_rays, n_prims = len(dirs), len(prims)
    pid = np.repeat(np.arange(n_prims), n_rays)
    ray = np.tile(np.arange(n_rays), n_prims)
    t = intersect(prims, pid, lidar.origin, dirs[ray], SMALL.min_range).reshape(n_prims, n_rays)
    t_ground = np.where(dirs[:, 2] < 0, lidar.origin[2] / -np.minimum(dirs[:, 2], -1e-12), np.inf)
    t_all = np.vstack([t, t_ground[None, :]])
    best = t_all.argmin(0)
    dist = t_all.min(0)
    valid = np.isfinite(dist) & (dist <= SMALL.max_range) & (dist >= SMALL.min_range)
    expected_src = np.where(best == n_prims, GROUND, best)
    assert set(ret.ray.tolist()) == set(np.flatnonzero(valid).tolist())
    np.testing.assert_array_equal(ret.primitive, expected_src[ret.ray])
    pts = lidar.origin + dist[ret.ray, None] * dirs[ret.ray]
    np.testing.assert_allclose(ret.points[:, :3], pts, atol=1e-4)
    assert (ret.primitive >= 0).sum() > 300
    assert all((ret.primitive == len(prims) - k).any() for k in range(1, 5))  # the special cases are hit


def test_geometry_of_a_wall_and_the_ground():
    wall = make(BOX, (20.0, 0.0, 3.0), (0.5, 10.0, 3.0))
    lidar = SpinningLidar(SMALL)
    ret = lidar.cast(wall, np.random.default_rng(0), ideal=True)
    on_wall = ret.primitive == 0
    np.testing.assert_allclose(ret.points[on_wall, 0], 19.5, atol=1e-4)
    assert np.all(np.abs(ret.points[on_wall, 1]) <= 10.0 + 1e-4)
    ground = ret.primitive == GROUND
    np.testing.assert_allclose(ret.points[ground, 2], 0.0, atol=1e-4)
    # Nothing of the ground behind the wall is visible through it.
    behind = ground & (ret.points[:, 0] > 19.5) & (np.abs(ret.points[:, 1]) < 9.0)
    assert not behind.any()
    assert ret.points[:, 3].min() > 0 and ret.points[:, 3].max() <= 1.0


def test_density_falls_with_range_like_a_real_sensor():
    # The same car-sized box at growing ranges, each at its own azimuth (no occlusion).
    ranges = np.array([10.0, 20.0, 40.0, 80.0, 160.0])
    az = np.deg2rad(np.arange(len(ranges)) * 60.0)
    centers = np.stack([ranges * np.cos(az), ranges * np.sin(az), np.full(len(ranges), 0.8)], 1)
    cars = make(BOX, centers, (2.25, 0.95, 0.8), yaw=az + np.pi / 2, reflectivity=0.15)
    lidar = SpinningLidar(LidarConfig())
    ideal = lidar.cast(cars, np.random.default_rng(0), ideal=True)
    geo = np.bincount(ideal.primitive[ideal.primitive >= 0], minlength=len(ranges))
    assert np.all(np.diff(geo) < 0), geo
    # Roughly 1 / r^2 (16 between 10 and 40 m), less steep because beams are denser near the horizon.
    assert 4 < geo[0] / geo[2] < 40
    real = [lidar.cast(cars, np.random.default_rng(s)) for s in range(5)]
    seen = np.mean([np.bincount(r.primitive[r.primitive >= 0], minlength=len(ranges)) for r in real], 0)
    assert np.all(seen <= geo) and seen[0] > 0.9 * geo[0] and seen[3] > 0.7 * geo[3]
    assert seen[-1] < 0.2 * geo[-1]  # a dark car (reflectivity 0.15) at 160 m fades out


def test_noise_determinism_and_finiteness():
    rng = np.random.default_rng(3)
    prims = random_scene(rng, 20)
    lidar = SpinningLidar(SMALL)
    a = lidar.cast(prims, np.random.default_rng(9))
    b = lidar.cast(prims, np.random.default_rng(9))
    c = lidar.cast(prims, np.random.default_rng(10))
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points.shape, c.points.shape) or not np.array_equal(a.points, c.points)
    assert np.isfinite(a.points).all() and a.points.dtype == np.float32
    ideal = lidar.cast(prims, np.random.default_rng(9), ideal=True)
    assert len(a.points) < len(ideal.points)  # dropout and fading remove returns
    # Range noise: same rays, distances differ by about range_noise.
    _, ia, ii = np.intersect1d(a.ray, ideal.ray, return_indices=True)
    d = np.linalg.norm(a.points[ia, :3] - ideal.points[ii, :3], axis=1)
    sigma = np.median(d) / 0.6745  # |N(0, sigma)| has median 0.6745 sigma
    assert 0.7 * SMALL.range_noise < sigma < 1.4 * SMALL.range_noise


@pytest.mark.parametrize("kind", [BOX, CYLINDER, ELLIPSOID])
def test_origin_inside_a_solid_sees_out(kind):
    shell = make(kind, (0.0, 0.0, 1.9), (3.0, 3.0, 3.0))
    ret = SpinningLidar(SMALL).cast(shell, np.random.default_rng(0), ideal=True)
    assert not (ret.primitive == 0).any()
