"""Global augmentation: static points stay static, boxes move with their points, extras untouched."""

from __future__ import annotations

import numpy as np
import pytest

from registry import ConfigError
from tp_plugin.data.transforms import pose_from_xy_yaw, relative_transform
from tp_plugin.data.types import Boxes, Frame, Scan
from tp_plugin.train.augment import (
    Augmentation,
    AugmentConfig,
    apply_augmentation,
    augment_frame,
    sample_augmentation,
)

POSES = [pose_from_xy_yaw(0.0, 0.0, 0.0), pose_from_xy_yaw(-1.4, 0.2, -0.05), pose_from_xy_yaw(-2.9, 0.3, -0.12)]
AUGS = [Augmentation(True, 0.3, 1.04), Augmentation(False, -0.1, 0.95), Augmentation(True, 0.0, 1.0),
        Augmentation(False, 2.9, 1.02, (2.5, -1.5)), Augmentation(True, -np.pi, 1.0, (-4.0, 0.5))]


def inside(points: np.ndarray, boxes: Boxes) -> np.ndarray:
    """(N, M) bool: point n lies in box m."""
    d = points[:, None, :3].astype(np.float64) - boxes.center[None]
    c, s = np.cos(boxes.yaw), np.sin(boxes.yaw)
    local = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], -1)
    return np.all(np.abs(local) <= boxes.size / 2 + 1e-4, axis=-1)


def make_frame(rng: np.random.Generator) -> tuple[Frame, np.ndarray]:
    """Three scans that all see the same static world points, with 6 point columns; and those points."""
    world = np.c_[rng.uniform(5, 60, (20, 2)) * [1, 0.5], rng.uniform(-1, 2, 20), np.ones(20)]
    scans = []
    for k, pose in enumerate(POSES):
        ego = (np.linalg.inv(pose) @ world.T).T[:, :3]
        extra = rng.uniform(0, 1, (20, 3)).astype(np.float32)
        scans.append(Scan(np.c_[ego, extra], -0.1 * k, pose))
    boxes = Boxes([[10.0, 3.0, 0.8], [30.0, -5.0, 1.0]], [[4.5, 1.9, 1.6], [0.8, 0.7, 1.8]], [0.4, -2.9], [0, 2],
                  ignore=[False, True], track_id=[7, 8])
    return Frame(scans[0], scans[1:], boxes, "f0"), world[:, :3]


@pytest.mark.parametrize("aug", AUGS)
def test_static_point_stays_static_and_relative_transforms_conjugate(aug: Augmentation) -> None:
    frame, world = make_frame(np.random.default_rng(0))
    out = apply_augmentation(frame, aug)
    a = aug.matrix()
    np.testing.assert_allclose(aug.inverse_matrix() @ a, np.eye(4), atol=1e-12)
    scans, before = [out.key, *out.past], [frame.key, *frame.past]
    for scan in scans:
        xyz = np.c_[scan.points[:, :3].astype(np.float64), np.ones(len(scan.points))]
        np.testing.assert_allclose((scan.pose @ xyz.T).T[:, :3], world, atol=1e-4)
    for k in range(len(scans) - 1):
        t_aug = relative_transform(scans[k].pose, scans[k + 1].pose)
        t = relative_transform(before[k].pose, before[k + 1].pose)
        np.testing.assert_allclose(t_aug, a @ t @ np.linalg.inv(a), atol=1e-12)
        r = t_aug[:3, :3]
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


@pytest.mark.parametrize("aug", AUGS)
def test_boxes_move_with_their_points(aug: Augmentation) -> None:
    rng = np.random.default_rng(1)
    frame, _ = make_frame(rng)
    b = frame.boxes
    local = rng.uniform(-0.5, 0.5, (200, 3)) * np.repeat(b.size, 100, axis=0)
    yaw = np.repeat(b.yaw, 100)
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.repeat(b.center, 100, axis=0) + np.stack(
        [c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], -1)
    frame.key = Scan(np.c_[pts, np.zeros(200)], 0.0, np.eye(4))
    before = inside(frame.key.points, b)
    assert before[:100, 0].all() and before[100:, 1].all()
    out = apply_augmentation(frame, aug)
    np.testing.assert_array_equal(inside(out.key.points, out.boxes), before)
    sign = -1.0 if aug.flip_y else 1.0
    np.testing.assert_allclose(np.exp(1j * out.boxes.yaw), np.exp(1j * (sign * b.yaw + aug.yaw)), atol=1e-12)
    assert np.all(out.boxes.yaw > -np.pi) and np.all(out.boxes.yaw <= np.pi)
    np.testing.assert_allclose(out.boxes.size, b.size * aug.scale)
    for name in ("label", "ignore", "track_id"):
        np.testing.assert_array_equal(getattr(out.boxes, name), getattr(b, name))


def test_flip_and_rotation_conventions() -> None:
    boxes = Boxes([[10.0, 2.0, 1.0]], [[4.0, 2.0, 1.5]], [0.5], [0])
    frame = Frame(Scan(np.zeros((1, 4)), 0.0, np.eye(4)), [], boxes)
    flipped = apply_augmentation(frame, Augmentation(flip_y=True)).boxes
    np.testing.assert_allclose(flipped.center, [[10.0, -2.0, 1.0]])
    np.testing.assert_allclose(flipped.yaw, [-0.5])
    turned = apply_augmentation(frame, Augmentation(yaw=np.pi / 2, scale=2.0)).boxes
    np.testing.assert_allclose(turned.center, [[-4.0, 20.0, 2.0]], atol=1e-12)
    np.testing.assert_allclose(turned.yaw, [0.5 + np.pi / 2])
    np.testing.assert_allclose(turned.size, [[8.0, 4.0, 3.0]])


def test_extra_columns_unchanged_and_input_untouched() -> None:
    frame, _ = make_frame(np.random.default_rng(2))
    copies = [(s.points.copy(), s.pose.copy()) for s in [frame.key, *frame.past]]
    box_center = frame.boxes.center.copy()
    cfg = AugmentConfig(flip_y_prob=1.0, max_yaw=0.3, scale_range=0.1)
    out = augment_frame(frame, cfg, np.random.default_rng(5))
    for scan, new, (points, pose) in zip([frame.key, *frame.past], [out.key, *out.past], copies, strict=True):
        np.testing.assert_array_equal(scan.points, points)
        np.testing.assert_array_equal(scan.pose, pose)
        np.testing.assert_array_equal(new.points[:, 3:], points[:, 3:])
        assert new.points.dtype == np.float32 and new.timestamp == scan.timestamp
    np.testing.assert_array_equal(frame.boxes.center, box_center)
    assert out.frame_id == "f0" and out is not frame
    again = augment_frame(frame, cfg, np.random.default_rng(5))
    np.testing.assert_array_equal(again.key.points, out.key.points)


def test_disabled_returns_an_equal_copy() -> None:
    frame, _ = make_frame(np.random.default_rng(3))
    out = augment_frame(frame, AugmentConfig(enabled=False), np.random.default_rng(0))
    for scan, new in zip([frame.key, *frame.past], [out.key, *out.past], strict=True):
        np.testing.assert_array_equal(new.points, scan.points)
        np.testing.assert_array_equal(new.pose, scan.pose)
        assert new.points is not scan.points
    np.testing.assert_array_equal(out.boxes.yaw, frame.boxes.yaw)


def test_a_shift_moves_boxes_and_points_by_it_after_the_turn() -> None:
    boxes = Boxes([[10.0, 2.0, 1.0]], [[4.0, 2.0, 1.5]], [0.5], [0])
    frame = Frame(Scan(np.array([[10.0, 2.0, 1.0, 0.3]]), 0.0, np.eye(4)), [], boxes)
    out = apply_augmentation(frame, Augmentation(yaw=np.pi / 2, shift=(3.0, -1.0)))
    np.testing.assert_allclose(out.boxes.center, [[-2.0 + 3.0, 10.0 - 1.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(out.key.points[:, :3], out.boxes.center, atol=1e-5)


def test_sampled_values_stay_in_range() -> None:
    cfg = AugmentConfig(flip_y_prob=0.3, max_yaw=0.2, scale_range=0.05, translation=2.0)
    rng = np.random.default_rng(4)
    draws = [sample_augmentation(cfg, rng) for _ in range(400)]
    assert all(abs(d.yaw) <= 0.2 and 0.95 <= d.scale <= 1.05 for d in draws)
    assert all(max(map(abs, d.shift)) <= 2.0 for d in draws) and np.std([d.shift[0] for d in draws]) > 0.8
    assert 0.2 < np.mean([d.flip_y for d in draws]) < 0.4
    assert not any(sample_augmentation(AugmentConfig(flip_y_prob=0.0), rng).flip_y for _ in range(20))


def test_config_is_validated() -> None:
    assert AugmentConfig().flip_y_prob == 0.5
    with pytest.raises((ConfigError, ValueError)):
        AugmentConfig(flip_y_prob=1.5)
    with pytest.raises((ConfigError, ValueError)):
        AugmentConfig(rotate=True)
    with pytest.raises(ValueError, match="scale"):
        Augmentation(scale=0.0).matrix()
