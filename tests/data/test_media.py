"""Solids the beam enters (foliage, buildings seen through their windows): tp_plugin.data.synthetic.primitives.

Oracles: the exponential law of the depth a beam travels (pass-through share exp(-L / mfp), mean depth of
the beams that stop), an independent point-in-solid predicate, and window cells placed by hand.
"""

from __future__ import annotations

import numpy as np
import pytest

from tp_plugin.data.synthetic import LidarConfig, SpinningLidar, props
from tp_plugin.data.synthetic.primitives import (
    BOX,
    ELLIPSOID,
    WINDOW_NO_RETURN,
    Primitives,
    make,
    media_depths,
    span_local,
)
from tp_plugin.data.synthetic.shapes import rows_to_primitives

from .test_lidar import inside

ORIGIN = np.zeros(3)


def medium(kind: int, center, half, mfp: float, windows=(0.0, 0.0, 0.0, 0.0)) -> Primitives:
    p = make(kind, center, half)
    return Primitives(p.kind, p.center, p.half, p.yaw, p.reflectivity, p.instance, np.array([mfp]),
                      np.array([windows], np.float64))


def entry_distances(prims: Primitives, direction: np.ndarray) -> np.ndarray:
    from tp_plugin.data.synthetic.primitives import intersect

    return intersect(prims, np.zeros(len(direction), np.int64), ORIGIN, direction, 1e-9)


def test_foliage_depths_follow_the_exponential_law():
    depth, mfp = 2.0, 1.5  # a slab 2 m deep along x, 10 m away
    slab = medium(BOX, (11.0, 0.0, 0.0), (1.0, 5.0, 5.0), mfp)
    rays = np.tile([1.0, 0.0, 0.0], (40000, 1))
    t_in = entry_distances(slab, rays)
    np.testing.assert_allclose(t_in, 10.0)
    t = media_depths(slab, np.zeros(len(rays), np.int64), t_in, ORIGIN, rays, np.random.default_rng(0))
    through = ~np.isfinite(t)
    q = np.exp(-depth / mfp)
    assert abs(through.mean() - q) < 4 * np.sqrt(q * (1 - q) / len(rays))
    stopped = t[~through] - 10.0
    assert stopped.min() >= 0 and stopped.max() <= depth
    want = mfp - depth * q / (1 - q)  # mean of an exponential truncated to [0, depth]
    assert abs(stopped.mean() - want) < 0.02


@pytest.mark.parametrize("kind", [BOX, ELLIPSOID])
def test_far_side_distances_match_the_point_in_solid_oracle(kind):
    rng = np.random.default_rng(3)
    prims = make(kind, (8.0, 1.0, 1.5), (2.0, 1.2, 1.5), yaw=0.4)
    aim = prims.center[0] + rng.uniform(-0.8, 0.8, size=(500, 3))
    d = aim / np.linalg.norm(aim, axis=1, keepdims=True)
    c, s = np.cos(0.4), np.sin(0.4)
    rel = ORIGIN - prims.center[0]
    o = np.array([c * rel[0] + s * rel[1], c * rel[1] - s * rel[0], rel[2]])
    dl = np.stack([c * d[:, 0] + s * d[:, 1], c * d[:, 1] - s * d[:, 0], d[:, 2]], 1)
    n = len(d)
    t_near, t_far = span_local(kind, *np.tile(o, (n, 1)).T, *dl.T, *np.tile(prims.half[0], (n, 1)).T)
    assert (t_near < t_far).all()
    eps = 1e-6
    assert inside(prims, 0, (t_far - eps)[:, None] * d).all()
    assert not inside(prims, 0, (t_far + eps)[:, None] * d).any()


def test_windows_let_beams_into_the_building_and_walls_do_not():
    # a facade across x at x = 10 (box 10..30 deep), windows 1.5 m wide every 3 m, 1.5 m tall every 3 m
    # (sills at 0.75 m above each floor line)
    building = medium(BOX, (20.0, 0.0, 6.0), (10.0, 15.0, 6.0), 3.0, windows=(3.0, 1.5, 3.0, 1.5))
    # targets on the facade: along-face coordinate y + 15, height z + 0 (the box stands on z = 0)
    window_y = -15.0 + 0.75 + 3.0 * np.array([4.0, 5.0, 6.0])  # centres of window columns near the middle
    wall_y = window_y + 1.5  # between them
    window_z, wall_z = 3.0 + 1.5, 3.0 + 0.3  # in the second floor's window band, below its sill
    targets = np.array([[10.0, y, window_z] for y in window_y] + [[10.0, y, wall_z] for y in window_y]
                       + [[10.0, y, window_z] for y in wall_y])
    rays = targets / np.linalg.norm(targets, axis=1, keepdims=True)
    t_in = entry_distances(building, rays)
    np.testing.assert_allclose(t_in, np.linalg.norm(targets, axis=1))
    pid = np.zeros(len(rays), np.int64)
    depths = np.stack([media_depths(building, pid, t_in, ORIGIN, rays, np.random.default_rng(s)) - t_in
                       for s in range(200)])
    through = depths[:, :3]
    lost = ~np.isfinite(through)  # no return: mirrored by the glass or a dark room
    q = WINDOW_NO_RETURN
    assert abs(lost.mean() - q) < 4 * np.sqrt(q * (1 - q) / lost.size)
    seen = through[~lost]
    assert (seen > 0).all()  # through a window: inside, behind the facade
    _, t_far = span_local(BOX, *(ORIGIN - building.center[0])[None].repeat(3, 0).T, *rays[:3].T,
                          *building.half[0][None].repeat(3, 0).T)
    room = np.broadcast_to(t_far - t_in[:3], through.shape)
    assert (through[~lost] <= room[~lost] + 1e-9).all()  # never past the far wall
    assert abs(np.median(seen) - 3.0 * np.log(2)) < 0.4  # an exponential of mean 3 m
    np.testing.assert_array_equal(depths[:, 3:], 0.0)  # below the sill and between windows: the facade


def test_media_survive_templates_placement_and_tables():
    rng = np.random.default_rng(5)
    tree = props.leafy_tree(rng)
    prims = rows_to_primitives(tree, np.full(len(tree), -1))
    assert (prims.mean_free_path[prims.kind == ELLIPSOID] > 0).all()  # the crown
    assert (prims.mean_free_path[prims.kind != ELLIPSOID] == 0).all()  # the trunk is wood
    both = Primitives.concat([prims, make(BOX, (5.0, 0.0, 1.0), (1.0, 1.0, 1.0))])
    np.testing.assert_array_equal(both.is_medium, [False, True, False])
    moved = both.transformed(0.3, np.array([1.0, 2.0, 0.0])).take(np.array([2, 1]))
    np.testing.assert_array_equal(moved.mean_free_path, both.mean_free_path[[2, 1]])
    plain = props.tree(np.random.default_rng(5))  # the v1 world's template stays solid, draw for draw
    assert all(len(r) == 5 for r in plain)
    with pytest.raises(ValueError, match="mean_free_path"):
        Primitives(prims.kind, prims.center, prims.half, prims.yaw, prims.reflectivity, prims.instance,
                   np.zeros(1), prims.windows)


def test_the_lidar_sees_into_a_crown_and_through_a_thin_one():
    lidar = SpinningLidar(LidarConfig(beams=64, azimuth_resolution=0.4, vertical_fov=(-25.0, 15.0)))
    crown = (ELLIPSOID, (12.0, 0.0, 4.0), (3.0, 3.0, 2.5))
    solid = make(*crown)
    leafy = medium(*crown, mfp=1.0)
    a = lidar.cast(solid, np.random.default_rng(2), ideal=True)
    b = lidar.cast(leafy, np.random.default_rng(2), ideal=True)
    on_a, on_b = a.points[a.primitive == 0, :3], b.points[b.primitive == 0, :3]
    rel = lambda p: ((p - solid.center[0]) / solid.half[0]) ** 2  # noqa: E731
    assert np.allclose(rel(on_a).sum(1), 1.0, atol=1e-3)  # a solid crown: its surface only
    deep = rel(on_b).sum(1) < 0.9
    assert deep.mean() > 0.3 and (rel(on_b).sum(1) <= 1.0 + 1e-3).all()  # returns from inside the crown
    assert len(on_b) < len(on_a)  # some beams pass through and hit what is behind (here: the ground or sky)
