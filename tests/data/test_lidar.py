"""The ray-cast LiDAR against oracles: point-in-solid marching, dense (unculled) casting, geometry, the v1
render recorded before presets existed, datasheet range definitions and the real Ouster drive."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from tp_plugin.data.synthetic import LidarConfig, SpinningLidar
from tp_plugin.data.synthetic.ground import Ground
from tp_plugin.data.synthetic.lidar import GROUND
from tp_plugin.data.synthetic.primitives import BOX, CYLINDER, ELLIPSOID, Primitives, intersect, make
from tp_plugin.data.synthetic.sensors import SENSOR_PRESETS

from .conftest import REAL_DRIVE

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


# -- v1 unchanged ---------------------------------------------------------------------------------------
V1_REFERENCE = Path(__file__).with_name("v1_lidar_reference.json")


def street_like(rng: np.random.Generator, n: int = 300) -> Primitives:
    """A fixed mix of solids from 3 m to 150 m: walls, cars, poles, crowns, thin flat slabs (curbs)."""
    parts = []
    for _ in range(n):
        kind = int(rng.integers(0, 3))
        r, a = rng.uniform(3.0, 150.0), rng.uniform(-np.pi, np.pi)
        half = rng.uniform(0.1, 4.0, size=3)
        if kind == CYLINDER:
            half[1] = half[0]
        z = half[2] + rng.uniform(-0.2, 3.0)
        if kind == BOX and rng.random() < 0.2:  # a curb: 0.1-0.15 m tall, on the ground
            half[2] = rng.uniform(0.05, 0.075)
            z = half[2]
        parts.append(make(kind, (r * np.cos(a), r * np.sin(a), z), half, yaw=rng.uniform(-np.pi, np.pi),
                          reflectivity=rng.uniform(0.05, 0.95)))
    return Primitives.concat(parts)


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a, dtype=np.int64).tobytes()).hexdigest()


@pytest.mark.parametrize("case", ["default", "default-ideal", "fast", "fast-ideal", "small", "small-ideal"])
def test_v1_renders_as_before_presets_grounds_and_return_models(case):
    # Recorded with the code before this change (see the file's "about"): the same rays, the same sources,
    # the same points (sums to 1e-12 relative: the float32 points themselves are equal).
    ref = json.loads(V1_REFERENCE.read_text())["cases"][case]
    prims = street_like(np.random.default_rng(2024))
    cfg = LidarConfig(**ref["overrides"])
    assert cfg.preset == "v1" and cfg.returns == "v1"
    ret = SpinningLidar(cfg).cast(prims, np.random.default_rng(7), ideal=ref["ideal"])
    p = ret.points.astype(np.float64)
    assert len(p) == ref["points"]
    assert _digest(ret.ray) == ref["ray"] and _digest(ret.primitive) == ref["primitive"]
    np.testing.assert_allclose(p.sum(0), ref["sum"], rtol=1e-12)
    np.testing.assert_allclose((p * p).sum(0), ref["sum_sq"], rtol=1e-12)
    np.testing.assert_array_equal(ret.beam, ret.ray // cfg.columns)


# -- the physical return model --------------------------------------------------------------------------
def on_surface(prims: Primitives, pid: np.ndarray, pts: np.ndarray, origin: np.ndarray,
               eps: float = 2e-3) -> np.ndarray:
    """True where a point is where its ray enters primitive pid: just before it outside, just after inside."""
    d = pts - origin
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ok = np.zeros(len(pts), bool)
    for p in np.unique(pid):
        k = np.flatnonzero(pid == p)
        ok[k] = ~inside(prims, p, pts[k] - eps * d[k]) & inside(prims, p, pts[k] + eps * d[k])
    return ok


def test_every_point_lies_on_a_surface_under_physical_returns():
    rng = np.random.default_rng(4)
    prims = random_scene(rng, 40)
    ground = Ground.with_patches([(10.0, 3.0, 6.0, 2.0, 0.4, 0.3), (-15.0, -8.0, 4.0, 4.0, 0.0, 0.45)],
                                 hinge=(8.0, -6.0), direction=(0.8, -0.6), grade=-0.06)
    lidar = SpinningLidar(LidarConfig(preset="vlp32c", azimuth_resolution=0.4))
    ideal = lidar.cast(prims, np.random.default_rng(1), ideal=True, ground=ground)
    p = ideal.points[:, :3].astype(np.float64)
    g = ideal.primitive == GROUND
    np.testing.assert_allclose(p[g, 2], ground.height(p[g, 0], p[g, 1]), atol=2e-4)
    assert on_surface(prims, ideal.primitive[~g], p[~g], lidar.origin).all()
    assert g.sum() > 1000 and (~g).sum() > 1000
    # Ideal intensity on the ground: the sensor's byte for the patch's reflectivity times cos(incidence).
    d = (p[g] - lidar.origin) / np.linalg.norm(p[g] - lidar.origin, axis=1, keepdims=True)
    n = np.stack(ground.normal(p[g, 0], p[g, 1]), 1)
    want = lidar.cfg.sensor.intensity_scale * ground.reflectivity_at(p[g, 0], p[g, 1]) * np.abs((n * d).sum(1))
    np.testing.assert_allclose(ideal.points[g, 3], np.clip(np.round(want * 255) / 255, 1 / 255, 1), atol=1.01 / 255)
    assert len(np.unique(ground.reflectivity_at(p[g, 0], p[g, 1]))) == 3  # both patches are seen
    noisy = lidar.cast(prims, np.random.default_rng(1), ground=ground)
    assert set(noisy.ray.tolist()) < set(ideal.ray.tolist())  # a subset: fading and dropout remove, never add
    _, a, b = np.intersect1d(noisy.ray, ideal.ray, return_indices=True)
    np.testing.assert_array_equal(noisy.primitive[a], ideal.primitive[b])
    dr = np.linalg.norm(noisy.points[a, :3] - lidar.origin, axis=1) - np.linalg.norm(p[b] - lidar.origin, axis=1)
    assert np.abs(dr).max() < 6 * lidar.cfg.range_noise + 1e-4
    assert 0.7 < np.std(dr) / lidar.cfg.range_noise < 1.3


@pytest.mark.parametrize("preset", ["v1", "os1-128"])
def test_no_returns_from_the_sky(preset):
    lidar = SpinningLidar(LidarConfig(preset=preset))
    for ground in (None, Ground(hinge=(20.0, 0.0), grade=-0.08)):
        ret = lidar.cast(Primitives.empty(), np.random.default_rng(0), ground=ground)
        assert len(ret.points) > 1000
        assert (lidar.elevation[ret.beam] < 0).all()  # nothing above the horizon has anything to hit
        assert (ret.primitive == GROUND).all()
    far = make(BOX, (lidar.range_limit + 50.0, 0.0, 10.0), (1.0, 40.0, 10.0), reflectivity=1.0)
    ideal = lidar.cast(far, np.random.default_rng(0), ideal=True)
    assert not (ideal.primitive == 0).any()  # beyond the range limit nothing returns, even a bright wall


def test_physical_range_is_the_datasheet_definition():
    # Datasheets state range as 90% detection of an 80% target head-on; the r^2 law then gives a 10% target
    # the same odds at max_range / sqrt(8). Measured on walls facing the sensor, near the optical axis.
    cfg = LidarConfig(preset="os1-128")
    lidar = SpinningLidar(cfg)

    def central(r):
        az = np.arctan2(r.points[:, 1], r.points[:, 0])
        return (r.primitive == 0) & (np.abs(az) < 0.04) & (np.abs(lidar.elevation[r.beam]) < 0.04)

    fractions = []
    for rho, dist in ((0.8, cfg.max_range), (0.1, cfg.max_range / np.sqrt(8.0)), (0.8, 1.8 * cfg.max_range)):
        wall = make(BOX, (dist + 0.5, 0.0, lidar.origin[2]), (0.5, 0.08 * dist, 0.08 * dist), reflectivity=rho)
        kept = total = 0
        intensity = []
        for seed in range(12):
            ideal = lidar.cast(wall, np.random.default_rng(seed), ideal=True)
            real = lidar.cast(wall, np.random.default_rng(seed))
            total += int(central(ideal).sum())
            kept += int(np.isin(real.ray[central(real)], ideal.ray[central(ideal)]).sum())
            intensity.append(real.points[central(real), 3])
        frac = kept / total
        fractions.append(frac)
        if dist <= cfg.max_range:
            want = 0.9 * (1 - cfg.dropout)
            assert abs(frac - want) < 4 * np.sqrt(want * (1 - want) / total) + 0.01, (rho, dist, frac, total)
            # Intensity: the calibrated reflectivity byte of a head-on diffuse target, spread log-normally.
            assert np.median(np.concatenate(intensity)) == pytest.approx(rho * cfg.sensor.intensity_scale,
                                                                         abs=1.0 / 255 + 0.02 * rho)
    assert fractions[2] < fractions[0] - 0.2  # 1.8 times as far: a third of the power, past the edge


def _real_ground_rate(bins: list[tuple[float, float]]) -> np.ndarray:
    """Per range bin, the share of the OS-1-128 drive's downward rays meeting the road that return from
    it, counted as ground / (ground + no return) per beam (a column with no point is a lost return)."""
    table = np.asarray(SENSOR_PRESETS["os1-128"].elevations)
    h = 1.97 + 0.03618  # the road in the sensor frame, and the lidar origin above the sensor frame
    g_sum, n_sum = np.zeros(len(bins)), np.zeros(len(bins))
    for f in sorted(Path(REAL_DRIVE).glob("*.npy")):
        p = np.load(f).astype(np.float64)
        rxy = np.hypot(p[:, 0], p[:, 1]) - 0.015806
        el = np.degrees(np.arctan2(p[:, 2] - 0.03618, rxy))
        beam = np.abs(el[:, None] - table[None, :]).argmin(1)
        r = np.hypot(rxy, p[:, 2] - 0.03618)
        ground = np.abs(p[:, 2] + 1.97) < 0.2
        for b in np.flatnonzero(table < -0.2):
            rg = h / np.sin(np.radians(-table[b]))
            m = beam == b
            g = (m & ground & (np.abs(r - rg) < 0.25 * rg + 0.5)).sum()
            k = [i for i, (lo, hi) in enumerate(bins) if lo <= rg < hi]
            if k:
                g_sum[k[0]] += g
                n_sum[k[0]] += g + 1024 - m.sum()
    return g_sum / n_sum


def test_physical_ground_returns_match_the_real_ouster_drive():
    bins = [(9.0, 15.0), (20.0, 25.0), (25.0, 30.0), (30.0, 40.0), (40.0, 50.0), (50.0, 70.0), (70.0, 130.0)]
    real = _real_ground_rate(bins)
    cfg = LidarConfig(preset="os1-128", sensor_height=1.97 + 0.03618)
    lidar = SpinningLidar(cfg)
    rg = cfg.sensor_height / np.sin(-lidar.elevation)
    kept = np.zeros(len(lidar.elevation))
    for seed in range(3):  # flat asphalt, nothing on it: every downward ray reaches the road
        ret = lidar.cast(Primitives.empty(), np.random.default_rng(seed), ground=Ground())
        kept += np.bincount(ret.beam, minlength=len(kept))
    rate = kept / (3 * lidar.columns)
    model = np.array([rate[(rg >= lo) & (rg < hi) & (lidar.elevation < 0)].mean() for lo, hi in bins])
    np.testing.assert_allclose(model, real, atol=0.1)
    near, far = rate[np.argmin(np.abs(rg - 20.0))], rate[np.argmin(np.abs(rg - 100.0))]
    assert near > 0.7 and far < 0.02  # far ground goes dark, as on the real sensor
