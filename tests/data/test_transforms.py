"""Ego-motion helpers: relative transforms between ego frames and their 2D reduction."""

from __future__ import annotations

import numpy as np
import pytest

from tp_plugin.data.transforms import pose_from_xy_yaw, reduce_to_2d, relative_transform, transform_points


def test_relative_transform_moves_static_world_points_between_frames():
    rng = np.random.default_rng(0)
    world = rng.uniform(-50, 50, size=(100, 3))
    prev, now = pose_from_xy_yaw(3.0, -1.0, 0.3), pose_from_xy_yaw(4.2, -0.5, 0.45, z=0.1)
    homog = np.c_[world, np.ones(len(world))]
    in_prev = (np.linalg.inv(prev) @ homog.T).T[:, :3]
    in_now = (np.linalg.inv(now) @ homog.T).T[:, :3]
    pts = np.c_[in_prev, np.arange(len(world))].astype(np.float32)
    moved = transform_points(pts, relative_transform(now, prev))
    np.testing.assert_allclose(moved[:, :3], in_now, atol=1e-4)
    np.testing.assert_array_equal(moved[:, 3], pts[:, 3])  # extra columns kept


def test_transform_points_applies_any_affine_matrix_like_the_homogeneous_product():
    rng = np.random.default_rng(1)
    t = np.eye(4)
    t[:3, :] = rng.normal(size=(3, 4))  # a full 3x3 block (rotation, scale and shear) and a shift
    pts = np.c_[rng.uniform(-80, 80, size=(500, 3)), rng.uniform(0, 1, size=(500, 2))].astype(np.float32)
    expected = (t @ np.c_[pts[:, :3].astype(np.float64), np.ones(len(pts))].T).T[:, :3]
    moved = transform_points(pts, t)
    assert moved.dtype == np.float32 and moved.shape == pts.shape
    np.testing.assert_allclose(moved[:, :3], expected, rtol=1e-6, atol=1e-4)
    np.testing.assert_array_equal(moved[:, 3:], pts[:, 3:])
    assert transform_points(pts[:0], t).shape == (0, 5)


def test_reduce_to_2d_picks_rotation_and_translation():
    t = relative_transform(pose_from_xy_yaw(1.0, 2.0, 0.2), pose_from_xy_yaw(0.0, 0.0, 0.0))
    r = reduce_to_2d(t)
    assert r.dtype == np.float32
    c, s = np.cos(-0.2), np.sin(-0.2)
    np.testing.assert_allclose(r[:4], [c, -s, s, c], atol=1e-6)
    np.testing.assert_allclose(r[4:], t[:2, 3], atol=1e-6)
    batch = reduce_to_2d(np.stack([t, np.eye(4)]))
    assert batch.shape == (2, 6)
    np.testing.assert_allclose(batch[1], [1, 0, 0, 1, 0, 0])


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="4, 4"):
        relative_transform(np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match="4, 4"):
        reduce_to_2d(np.eye(3))
