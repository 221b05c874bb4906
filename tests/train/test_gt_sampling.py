"""Ground-truth sampling: pasted objects keep their range and look, are static in the world across the
scans of a sample, never overlap a box or occupied space, and become positives."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon

from registry import ConfigError
from tp_plugin.data.grid import class_id
from tp_plugin.data.transforms import pose_from_xy_yaw
from tp_plugin.data.types import Boxes, Frame, Scan
from tp_plugin.train.gt_sampling import GROUND_SKIP, GtSamplingConfig, ObjectBank, paste_objects, points_in_box

PED, VV, CAR = class_id("Pedestrian"), class_id("VulnerableVehicle"), class_id("Vehicle")
REGION = ((0.0, 60.0), (-30.0, 30.0))
POSES = [pose_from_xy_yaw(0.0, 0.0, 0.0), pose_from_xy_yaw(-1.2, 0.1, -0.04), pose_from_xy_yaw(-2.5, 0.3, -0.09)]


def _solid(rng, center, size, yaw, n):
    """n points on/in a box (ego frame), above its bottom."""
    local = rng.uniform(-0.5, 0.5, (n, 3)) * size
    local[:, 2] = np.abs(local[:, 2]) + 0.1 - size[2] / 2 + size[2] / 2 * 0.5
    c, s = np.cos(yaw), np.sin(yaw)
    return np.c_[center[0] + c * local[:, 0] - s * local[:, 1], center[1] + s * local[:, 0] + c * local[:, 1],
                 center[2] + local[:, 2]]


def _frame(rng, boxes: Boxes, extra_world: np.ndarray | None = None) -> Frame:
    """Scans (one per POSE) of a static world: ground on a grid, the boxes' solids, extra world points."""
    gx, gy = np.meshgrid(np.arange(0, 60, 0.7), np.arange(-30, 30, 0.7))
    ground = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    solids = [_solid(rng, boxes.center[m], boxes.size[m], boxes.yaw[m], 120) for m in range(len(boxes))]
    world = np.concatenate([ground, *solids, *([] if extra_world is None else [extra_world])])
    scans = []
    for k, pose in enumerate(POSES):  # the key frame's ego frame is the world frame here
        ego = (np.linalg.inv(pose) @ np.c_[world, np.ones(len(world))].T).T[:, :3]
        scans.append(Scan(np.c_[ego, np.full(len(ego), 0.5)], -0.1 * k, pose, np.arange(len(ego)) % 64))
    return Frame(scans[0], scans[1:], boxes, "target")


def _bank(rng) -> ObjectBank:
    boxes = Boxes([[12.0, 5.0, 0.86], [25.0, -8.0, 0.9], [40.0, 3.0, 0.85]],
                  [[0.7, 0.7, 1.72], [1.8, 0.7, 1.8], [0.6, 0.6, 1.7]], [0.3, 1.2, -2.0], [PED, VV, PED])
    return ObjectBank.collect([_frame(rng, boxes)], GtSamplingConfig())


def _polygon(center, size, yaw, grow=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    hx, hy = size[0] / 2 + grow, size[1] / 2 + grow
    return Polygon([(center[0] + c * x - s * y, center[1] + s * x + c * y)
                    for x, y in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))])


def test_the_bank_keeps_the_objects_points_above_their_ground_contact() -> None:
    bank = _bank(np.random.default_rng(0))
    assert bank.counts() == {"VulnerableVehicle": 1, "Pedestrian": 2}
    for objs in bank.by_label.values():
        for obj in objs:
            assert len(obj.points) >= 100  # its solid, not the ground grid around it
            assert points_in_box(obj.points, obj.center, obj.size, obj.yaw, grow=0.06).all()
            assert obj.points[:, 2].min() > obj.center[2] - obj.size[2] / 2


def test_pasted_objects_keep_range_and_height_are_static_across_scans_and_never_overlap() -> None:
    rng = np.random.default_rng(1)
    bank = _bank(rng)
    existing = Boxes([[20.0, 0.0, 0.8], [35.0, 6.0, 0.8]], [[4.5, 1.9, 1.6], [4.6, 1.9, 1.5]], [0.0, 2.0], [CAR, CAR],
                     ignore=[False, True])
    target = _frame(rng, existing)
    cfg = GtSamplingConfig(classes={"Pedestrian": 4, "VulnerableVehicle": 3}, attempts=30)
    pasted_any = 0
    for seed in range(12):
        out = paste_objects(target, bank, cfg, np.random.default_rng(seed), *REGION)
        new = np.arange(len(existing), len(out.boxes))
        pasted_any += len(new)
        assert (out.boxes.track_id[new] < -1).all() and not out.boxes.ignore[new].any()
        assert set(out.boxes.label[new]) <= {PED, VV}
        polys = [_polygon(out.boxes.center[m], out.boxes.size[m], out.boxes.yaw[m]) for m in range(len(out.boxes))]
        for i in new:  # the clearance to every other box, ignored ones included (shapely is the oracle)
            assert all(polys[i].distance(polys[j]) >= cfg.clearance - 1e-6 for j in range(len(polys)) if j != i)
            c = out.boxes.center[i]
            assert REGION[0][0] <= c[0] < REGION[0][1] and REGION[1][0] <= c[1] < REGION[1][1]
        for i in new:
            world_per_scan = []
            for scan in (out.key, *out.past):
                inside = points_in_box(scan.points, *_in_scan(out, scan, i), grow=0.01, z_skip=GROUND_SKIP)
                pts = scan.points[inside].astype(np.float64)
                world = (scan.pose @ np.c_[pts[:, :3], np.ones(len(pts))].T).T[:, :3]
                world_per_scan.append(world[np.lexsort(world.T)])
                assert len(pts) >= cfg.min_points and len(scan.beam) == len(scan.points)
            for w in world_per_scan[1:]:  # the same object at the same world place in every scan
                np.testing.assert_allclose(w, world_per_scan[0], atol=2e-3)
            # a turn about the sensor: the pasted points have the range and heights of a bank object's points
            key_pts = out.key.points[points_in_box(out.key.points, out.boxes.center[i], out.boxes.size[i],
                                                   out.boxes.yaw[i], grow=0.01, z_skip=GROUND_SKIP)].astype(np.float64)
            sources = [o for o in bank.by_label[int(out.boxes.label[i])] if len(o.points) == len(key_pts)]
            r = np.sort(np.hypot(key_pts[:, 0], key_pts[:, 1]))
            assert any(np.allclose(r, np.sort(np.hypot(o.points[:, 0], o.points[:, 1])), atol=1e-3) and
                       np.allclose(np.sort(key_pts[:, 2]), np.sort(o.points[:, 2]), atol=1e-4) for o in sources)
    assert pasted_any >= 12


def _in_scan(frame: Frame, scan: Scan, m: int):
    """Box m of the key frame expressed in `scan`'s ego frame."""
    t = np.linalg.inv(scan.pose) @ frame.key.pose
    center = t[:3, :3] @ frame.boxes.center[m] + t[:3, 3]
    return center, frame.boxes.size[m], float(frame.boxes.yaw[m] + np.arctan2(t[1, 0], t[0, 0]))


def test_occupied_space_is_refused() -> None:
    rng = np.random.default_rng(2)
    bank = _bank(rng)
    gx, gy = np.meshgrid(np.arange(0, 60, 0.4), np.arange(-30, 30, 0.4))
    hedge = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, 0.8)]  # a hedge 0.8 m high everywhere
    target = _frame(rng, Boxes(np.zeros((0, 3)), np.zeros((0, 3)), [], []), hedge)
    cfg = GtSamplingConfig(attempts=50)
    for seed in range(5):
        assert paste_objects(target, bank, cfg, np.random.default_rng(seed), *REGION) is target


def test_config_names_classes_with_the_close_match() -> None:
    with pytest.raises((ConfigError, ValueError), match="Pedestrian"):
        GtSamplingConfig(classes={"Pedestrain": 2})
    assert not GtSamplingConfig().enabled


def test_the_point_grid_finds_every_point_a_brute_force_search_finds() -> None:
    from tp_plugin.train.gt_sampling import PointGrid

    rng = np.random.default_rng(9)
    pts = np.c_[rng.uniform(-130, 130, (20000, 2)), rng.uniform(-1, 3, (20000, 2))].astype(np.float32)
    grid = PointGrid(pts)
    for _ in range(50):
        center, radius = rng.uniform(-140, 140, 2), float(rng.uniform(0.1, 6.0))
        found = set(grid.near(center, radius).tolist())
        square = np.flatnonzero(np.all(np.abs(pts[:, :2].astype(np.float64) - center) <= radius, axis=1))
        assert set(square.tolist()) <= found
        assert len(found) <= 4 * len(pts) * ((2 * radius + 2 * PointGrid.CELL) / 260) ** 2 + 50  # only nearby cells


def test_objects_go_only_into_scans_of_a_sensor_with_as_many_lasers_and_keep_the_ground_under_them() -> None:
    rng = np.random.default_rng(3)
    bank = _bank(rng)  # seen by a 64-laser sensor (beam = index % 64)
    target = _frame(rng, Boxes(np.zeros((0, 3)), np.zeros((0, 3)), [], []))
    fewer = Frame(*(Scan(s.points, s.timestamp, s.pose, s.beam % 32) for s in (target.key,)), target.past, target.boxes)
    cfg = GtSamplingConfig(attempts=40)
    for seed in range(6):
        assert paste_objects(fewer, bank, cfg, np.random.default_rng(seed), *REGION) is fewer
    out = next(o for seed in range(20) if len((o := paste_objects(target, bank, cfg, np.random.default_rng(seed),
                                                                   *REGION)).boxes))
    for m in range(len(out.boxes)):
        ground = points_in_box(out.key.points, out.boxes.center[m], out.boxes.size[m], out.boxes.yaw[m]) & \
            (np.abs(out.key.points[:, 2]) < 0.05)
        area = out.boxes.size[m, 0] * out.boxes.size[m, 1]
        assert ground.sum() >= int(area / 0.49) - 2  # the 0.7 m ground grid under the footprint is still there
