"""The hinged ground against independent oracles: marching-and-bisection ray intersection, polygon
containment (shapely), frame round trips, and LiDAR points lying on the ground and on thin curbs."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from tp_plugin.data.synthetic import LidarConfig, SpinningLidar
from tp_plugin.data.synthetic.ground import Ground
from tp_plugin.data.synthetic.lidar import GROUND
from tp_plugin.data.synthetic.primitives import BOX, Primitives, make


def random_ground(rng: np.random.Generator, grade: float | None = None) -> Ground:
    a = rng.uniform(-np.pi, np.pi)
    patches = [(*rng.uniform(-30, 30, 2), *rng.uniform(0.5, 8.0, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0.05, 0.6))
               for _ in range(6)]
    return Ground.with_patches(patches, base=float(rng.uniform(-0.3, 0.3)), hinge=tuple(rng.uniform(-20, 20, 2)),
                               direction=(float(np.cos(a)), float(np.sin(a))),
                               grade=float(rng.uniform(-0.1, 0.1)) if grade is None else grade)


def marched_hit(g: Ground, origin: np.ndarray, d: np.ndarray, t_max: float = 400.0) -> float:
    """First t where the ray dips below the surface: fine marching, then bisection (the oracle)."""
    ts = np.linspace(0.0, t_max, 40001)
    p = origin + ts[:, None] * d
    below = p[:, 2] < g.height(p[:, 0], p[:, 1])
    if not below.any():
        return np.inf
    k = int(np.argmax(below))
    lo, hi = ts[k - 1], ts[k]
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        q = origin + mid * d
        lo, hi = (mid, hi) if q[2] >= g.height(q[0], q[1]) else (lo, mid)
    return hi


def test_ray_intersection_matches_marching_oracle():
    rng = np.random.default_rng(0)
    checked = hits = 0
    for _ in range(12):
        g = random_ground(rng)
        origin = np.array([*rng.uniform(-10, 10, 2), 0.0])
        origin[2] = g.height(origin[0], origin[1]) + rng.uniform(1.5, 2.1)
        el = rng.uniform(np.radians(-25), np.radians(8), 40)
        az = rng.uniform(-np.pi, np.pi, 40)
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
        t = g.intersect(origin, d[:, 0], d[:, 1], d[:, 2])
        for k in range(len(d)):
            want = marched_hit(g, origin, d[k])
            if np.isinf(want):
                assert np.isinf(t[k]) or t[k] > 390.0
            else:
                assert t[k] == pytest.approx(want, abs=1e-6 * max(1.0, want)), (k, t[k], want)
                hits += 1
            checked += 1
    assert hits > 300 and checked - hits > 20


def test_grade_hinge_analytic_cases():
    # Ahead of a hinge at x = 10 the road rises 10%: a horizontal ray from 2 m meets it 20 m past the line.
    up = Ground(hinge=(10.0, 0.0), direction=(1.0, 0.0), grade=0.1)
    t = up.intersect(np.array([0.0, 0.0, 2.0]), np.array([1.0, -1.0]), np.zeros(2), np.zeros(2))
    assert t[0] == pytest.approx(30.0) and np.isinf(t[1])
    # Falling 5% past the line: a ray dropping 2 m over 30 m misses the flat part (x = 30 is past the line)
    # and lands where 2 - x / 15 = -0.05 (x - 10), x = 90; one dropping 2 m over 50 m never lands (crest).
    down = Ground(hinge=(10.0, 0.0), direction=(1.0, 0.0), grade=-0.05)
    d = np.array([[30.0, 0.0, -2.0], [50.0, 0.0, -2.0]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = down.intersect(np.array([0.0, 0.0, 2.0]), d[:, 0], d[:, 1], d[:, 2])
    assert t[0] == pytest.approx(90.0 * np.hypot(30.0, 2.0) / 30.0) and np.isinf(t[1])
    nx, ny, nz = down.normal(np.array([20.0]), np.array([0.0]))
    np.testing.assert_allclose([nx[0], ny[0], nz[0]], np.array([0.05, 0.0, 1.0]) / np.hypot(0.05, 1.0))


def test_reflectivity_and_height_against_polygons():
    rng = np.random.default_rng(1)
    g = random_ground(rng)
    polys = []
    for (cx, cy), (hl, hw), yaw in zip(g.patch_center, g.patch_half, g.patch_yaw, strict=True):
        c, s = np.cos(yaw), np.sin(yaw)
        corners = [(cx + c * u - s * v, cy + s * u + c * v) for u, v in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]
        polys.append(Polygon(corners))
    pts = rng.uniform(-35, 35, size=(3000, 2))
    want = np.full(len(pts), g.reflectivity)
    for k, (x, y) in enumerate(pts):
        for poly, rho in zip(polys, g.patch_reflectivity, strict=True):  # later patches paint over earlier
            if poly.contains(Point(x, y)):
                want[k] = rho
    np.testing.assert_array_equal(g.reflectivity_at(pts[:, 0], pts[:, 1]), want)
    assert (want != g.reflectivity).sum() > 100
    across = (pts - np.asarray(g.hinge)) @ np.asarray(g.direction)
    np.testing.assert_allclose(g.height(pts[:, 0], pts[:, 1]), g.base + g.grade * np.clip(across, 0, None))


def test_transformed_round_trip_and_commutes_with_queries():
    rng = np.random.default_rng(2)
    g = random_ground(rng)
    yaw, shift = 0.7, np.array([12.0, -5.0, 0.4])
    moved = g.transformed(yaw, shift)
    c, s = np.cos(-yaw), np.sin(-yaw)
    back = moved.transformed(-yaw, -np.array([c * shift[0] - s * shift[1], s * shift[0] + c * shift[1], shift[2]]))
    for name in ("base", "grade", "reflectivity"):
        assert getattr(back, name) == pytest.approx(getattr(g, name))
    np.testing.assert_allclose(back.hinge, g.hinge, atol=1e-9)
    np.testing.assert_allclose(back.direction, g.direction, atol=1e-12)
    np.testing.assert_allclose(back.patch_center, g.patch_center, atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (back.patch_yaw - g.patch_yaw))), 0.0, atol=1e-12)
    pts = rng.uniform(-40, 40, size=(500, 2))
    cy, sy = np.cos(yaw), np.sin(yaw)
    q = np.stack([cy * pts[:, 0] - sy * pts[:, 1], sy * pts[:, 0] + cy * pts[:, 1]], 1) + shift[:2]
    np.testing.assert_allclose(moved.height(q[:, 0], q[:, 1]), g.height(pts[:, 0], pts[:, 1]) + shift[2])
    np.testing.assert_array_equal(moved.reflectivity_at(q[:, 0], q[:, 1]), g.reflectivity_at(pts[:, 0], pts[:, 1]))
    # The same convention as Primitives.transformed: a solid on a patch stays on it.
    box = make(BOX, (*g.patch_center[0], 0.5), (0.2, 0.2, 0.5)).transformed(yaw, shift)
    assert moved.reflectivity_at(box.center[:, 0], box.center[:, 1])[0] == g.reflectivity_at(
        g.patch_center[:1, 0], g.patch_center[:1, 1])[0]


def test_invalid_grounds_are_refused():
    with pytest.raises(ValueError, match="grade"):
        Ground(grade=0.3)
    with pytest.raises(ValueError, match="unit"):
        Ground(direction=(1.0, 1.0))
    with pytest.raises(ValueError, match="patches"):
        Ground(patch_center=np.zeros((2, 2)))


@pytest.mark.parametrize("ground", [Ground(hinge=(15.0, 5.0), direction=(0.6, 0.8), grade=0.08),
                                    Ground(base=0.25)], ids=["graded", "flat-raised"])
def test_lidar_points_lie_on_the_ground(ground):
    lidar = SpinningLidar(LidarConfig(preset="os1-128"))
    ideal = lidar.cast(Primitives.empty(), np.random.default_rng(0), ideal=True, ground=ground)
    p = ideal.points[:, :3].astype(np.float64)
    assert (ideal.primitive == GROUND).all() and len(p) > 50_000
    np.testing.assert_allclose(p[:, 2], ground.height(p[:, 0], p[:, 1]), atol=2e-4)
    d = (p - lidar.origin) / np.linalg.norm(p - lidar.origin, axis=1, keepdims=True)  # the same rays
    t = ground.intersect(lidar.origin, d[:, 0], d[:, 1], d[:, 2])
    np.testing.assert_allclose(t, np.linalg.norm(p - lidar.origin, axis=1), rtol=1e-5)
    if not ground.is_flat:
        assert (np.degrees(lidar.elevation[ideal.beam]) > 0).sum() > 1000  # up beams meet the rising road
    noisy = lidar.cast(Primitives.empty(), np.random.default_rng(0), ground=ground)
    _, a, b = np.intersect1d(noisy.ray, ideal.ray, return_indices=True)
    r_noisy = np.linalg.norm(noisy.points[a, :3] - lidar.origin, axis=1)
    r_ideal = np.linalg.norm(ideal.points[b, :3] - lidar.origin, axis=1)
    assert np.abs(r_noisy - r_ideal).max() < 6 * lidar.cfg.range_noise + 1e-4


def test_thin_curbs_render_on_top_of_the_ground():
    # A 0.12 m curb along the road and a 0.15 m raised sidewalk slab, standing on the ground.
    curbs = Primitives.concat([make(BOX, (0.0, -4.0, 0.06), (30.0, 0.08, 0.06)),
                               make(BOX, (0.0, -5.5, 0.075), (30.0, 1.4, 0.075), yaw=0.0, reflectivity=0.3)])
    lidar = SpinningLidar(LidarConfig(preset="vls128", azimuth_resolution=0.1))
    ret = lidar.cast(curbs, np.random.default_rng(0), ideal=True, ground=Ground())
    p = ret.points.astype(np.float64)
    on = ret.primitive >= 0
    for k in range(2):
        q = p[ret.primitive == k]
        c, h = curbs.center[k], curbs.half[k]
        rel = np.abs(q[:, :3] - c)
        # every point on the box's surface: inside its bounds, on at least one face
        assert np.all(rel <= h + 1e-4)
        assert np.all(np.min(np.abs(rel - h), axis=1) < 1e-4)
        assert (np.abs(q[:, 2] - 2 * c[2]) < 1e-4).sum() > 100  # the top faces are seen
    inside = (np.abs(p[:, 0]) < 29.0) & (p[:, 1] < -3.95) & (p[:, 1] > -6.85)
    assert not (inside & ~on).any()  # no ground point under the curb or the sidewalk
    assert (~on & (p[:, 1] < -7.0)).sum() > 100  # the ground beyond them is seen
