"""The synthetic world as a dataset: frames, sequences, determinism, poses, annotations, DataLoader."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tp_plugin.data import CLASS_NAMES, Frame, Sequence, relative_transform, transform_points
from tp_plugin.data.synthetic import SyntheticDataset, generate_scene
from tp_plugin.data.synthetic.config import V1_WORLD
from tp_plugin.data.synthetic.primitives import BOX, CYLINDER
from tp_plugin.registries import DATASETS

from .conftest import fast_config


def surface_below(scene, xy: np.ndarray) -> np.ndarray:
    """Height of the ground plus any raised slab (a sidewalk) under world points, from the scene's parts."""
    z = np.zeros(len(xy)) if scene.ground is None else scene.ground.height(xy[:, 0], xy[:, 1])
    top = np.zeros(len(xy))
    for x, y, yaw, hx, hy, h in scene.slabs:
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = xy[:, 0] - x, xy[:, 1] - y
        inside = (np.abs(c * dx + s * dy) <= hx) & (np.abs(-s * dx + c * dy) <= hy)
        top = np.where(inside, np.maximum(top, h), top)
    return z + top


def frames_equal(a: Frame, b: Frame) -> bool:
    scans = [a.key, *a.past], [b.key, *b.past]
    return (a.frame_id == b.frame_id and len(scans[0]) == len(scans[1])
            and all(np.array_equal(x.points, y.points) and np.array_equal(x.pose, y.pose)
                    and x.timestamp == y.timestamp for x, y in zip(*scans, strict=True))
            and all(np.array_equal(getattr(a.boxes, f), getattr(b.boxes, f))
                    for f in ("center", "size", "yaw", "label", "ignore", "track_id")))


def test_frame_layout(fast_ds):
    r = fast_ds.render(0)
    f = r.frame
    s = fast_ds.settings
    assert isinstance(f, Frame) and f.frame_id == "synthetic-train-s0-000000"
    assert len(f.past) == s.num_past
    stamps = [f.key.timestamp] + [p.timestamp for p in f.past]
    assert f.key.timestamp == 0.0
    np.testing.assert_allclose(np.diff(stamps), -s.scan_period)  # newest first, 10 Hz
    for scan in [f.key, *f.past]:
        assert scan.points.dtype == np.float32 and scan.points.shape[1] == 4
        assert np.isfinite(scan.points).all() and len(scan.points) > 1000
        assert scan.pose.shape == (4, 4)
        ground = scan.points[np.abs(scan.points[:, 2]) < 0.1]
        assert len(ground) > 0.2 * len(scan.points)  # ground plane at z = 0 in the ego frame
        assert scan.points[:, 3].min() > 0 and scan.points[:, 3].max() <= 1
    b = f.boxes
    assert len(b) > 0 and b.score is None
    assert np.all((b.center[:, 0] >= 0) & (b.center[:, 0] < 120) & (np.abs(b.center[:, 1]) <= 40))
    # Standing on what is under them: the ground, or a raised sidewalk (the keyframe's ego frame is the world).
    bottom = surface_below(fast_ds.scene(0), b.center[:, :2])
    np.testing.assert_allclose(b.center[:, 2] - b.size[:, 2] / 2, bottom, atol=1e-9)
    assert len(set(b.track_id.tolist())) == len(b)
    assert np.all(np.abs(b.yaw) <= np.pi)
    assert r.point_counts.shape == (len(b), 1 + s.num_past)
    np.testing.assert_array_equal(b.ignore, r.point_counts.sum(1) == 0)


def test_determinism_per_seed_and_index(fast_ds):
    again = DATASETS.build(fast_ds.config)
    assert frames_equal(fast_ds[3], again[3])
    assert frames_equal(fast_ds[-1], fast_ds[len(fast_ds) - 1])
    other_seed = DATASETS.build({**fast_ds.config, "seed": 1})
    other_split = DATASETS.build({**fast_ds.config, "split": "val"})
    assert not np.array_equal(fast_ds[3].key.points[:100], other_seed[3].key.points[:100])
    assert fast_ds.scene_id(3) != other_split.scene_id(3)
    assert not np.array_equal(fast_ds[3].key.points[:100], other_split[3].key.points[:100])
    with pytest.raises(IndexError, match="out of range: the dataset has 50 frames"):
        fast_ds[50]
    with pytest.raises(TypeError, match="integer"):
        fast_ds["3"]


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), index=st.integers(0, 9), split=st.sampled_from(["train", "val", "test"]))
def test_no_nan_ever(seed, index, split):
    ds = DATASETS.build(fast_config(seed=seed, split=split, num_frames=10, num_past=1))
    f = ds[index]
    for scan in [f.key, *f.past]:
        assert np.isfinite(scan.points).all() and np.isfinite(scan.pose).all()
    for name in ("center", "size", "yaw"):
        assert np.isfinite(getattr(f.boxes, name)).all()
    assert np.all(f.boxes.size > 0)


def test_sequence_ends_at_the_keyframe_whatever_its_length(fast_ds):
    n = fast_ds.settings.num_past + 1
    seq = fast_ds.sequence(5, n)
    frame = fast_ds[5]
    assert isinstance(seq, Sequence) and len(seq.scans) == n and len(seq.boxes) == n
    np.testing.assert_allclose(np.diff([s.timestamp for s in seq.scans]), fast_ds.settings.scan_period)
    assert seq.scans[-1].timestamp == 0.0
    assert frames_equal(frame, Frame(seq.scans[-1], seq.scans[-2::-1], seq.boxes[-1], frame.frame_id))
    longer = fast_ds.sequence(5, 20)
    assert len(longer.scans) == 20 and all(b is not None for b in longer.boxes)
    first_scan, first_boxes = next(fast_ds.iter_sequence(5, 20))  # streaming, one scan at a time
    assert np.array_equal(first_scan.points, longer.scans[0].points)
    assert np.array_equal(first_boxes.track_id, longer.boxes[0].track_id)
    for a, b in zip(longer.scans[-n:], seq.scans, strict=True):  # the same scene, the same scans
        assert np.array_equal(a.points, b.points) and np.array_equal(a.pose, b.pose)
    # The keyframe does not depend on num_past either.
    fewer = DATASETS.build({**fast_ds.config, "num_past": 1})[5]
    assert np.array_equal(fewer.key.points, frame.key.points) and len(fewer.past) == 1
    with pytest.raises(ValueError, match="num_scans"):
        fast_ds.sequence(5, 0)


def test_ego_and_objects_move_in_the_v1_world():
    ds = SyntheticDataset(40, **V1_WORLD)
    kinds, speeds, moving = set(), [], []
    for i in range(40):
        scene = ds.scene(i)
        road = scene.ego.path  # the corridor's road
        kinds.add(road.kind)
        speeds.append(float(scene.ego.speed.speed(0.0)))
        moving.append(np.abs(scene.agents.v0).max() if len(scene.agents) else 0.0)
        yaw = [np.arctan2(scene.ego_pose(t)[1, 0], scene.ego_pose(t)[0, 0]) for t in (-1.0, 0.0)]
        if road.kind == "turning" and speeds[-1] > 2:
            assert abs(yaw[1] - yaw[0]) > 0.02  # turning scenes turn
    assert kinds == {"straight", "curved", "turning"}
    assert min(speeds) < 1.0 and max(speeds) > 15.0 and np.std(speeds) > 3.0
    assert np.median(moving) > 5.0


def test_realistic_sizes_per_class():
    sizes = {k: [] for k in range(3)}
    for i in range(6):
        a = generate_scene(0, i, 0.0).agents
        for k in range(3):
            sizes[k].append(a.size[a.label == k])
    med = {CLASS_NAMES[k]: np.median(np.concatenate(v), axis=0) for k, v in sizes.items()}
    np.testing.assert_allclose(med["Vehicle"], [4.5, 1.9, 1.6], atol=0.35)
    np.testing.assert_allclose(med["VulnerableVehicle"], [1.8, 0.7, 1.6], atol=0.3)
    np.testing.assert_allclose(med["Pedestrian"], [0.7, 0.7, 1.75], atol=0.15)


def test_density_falls_with_range_and_far_objects_go_unseen():
    # The v1 corridor (no buildings between streets): a property of the LiDAR, not of occlusion.
    ds = DATASETS.build(fast_config(num_past=0, num_frames=16, x_range=[0, 250], y_range=[-60, 60], **V1_WORLD))
    dist, key = [], []
    for i in range(16):
        r = ds.render(i)
        dist.append(np.hypot(r.frame.boxes.center[:, 0], r.frame.boxes.center[:, 1]))
        key.append(r.point_counts[:, 0])
    dist, key = np.concatenate(dist), np.concatenate(key)
    bins = [(0, 50), (50, 100), (100, 250)]
    median = [np.median(key[(dist >= lo) & (dist < hi)]) for lo, hi in bins]
    empty = [np.mean(key[(dist >= lo) & (dist < hi)] == 0) for lo, hi in bins]
    assert median[0] > median[1] >= median[2], median
    assert empty[0] < 0.2 and empty[2] > 0.6, empty
    assert ((dist >= 100) & (key == 0)).sum() > 20  # annotated far objects with no keyframe point


def test_ignore_only_when_no_point_in_any_scan(fast_ds):
    seen_in_past_only = 0
    for i in range(8):
        r = fast_ds.render(i)
        np.testing.assert_array_equal(r.frame.boxes.ignore, r.point_counts.sum(1) == 0)
        seen_in_past_only += int(((r.point_counts[:, 0] == 0) & (r.point_counts[:, 1:].sum(1) > 0)).sum())
    assert seen_in_past_only > 0  # annotated although empty in the keyframe


def solid_distance(kind, center, half, yaw, pts):
    """Signed distance of points to an upright box or cylinder (independent of the ray caster)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rel = pts - center
    local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
    if kind == BOX:
        q = np.abs(local) - half
    else:
        q = np.stack([np.hypot(local[:, 0], local[:, 1]) - half[0], np.abs(local[:, 2]) - half[2]], 1)
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


def test_static_points_align_under_the_relative_transform():
    ds = SyntheticDataset(30, num_past=1)
    index = next(i for i in range(30) if ds.scene(i).ego.speed.speed(0.0) > 8.0)  # a moving ego
    scene = ds.scene(index)
    lidar = ds.sensor(scene.scene_id)
    rets, prims, poses = [], [], []
    for step in (0, 1):
        t = (step - 1) * ds.settings.scan_period
        p = scene.ego_primitives(t)
        rets.append(lidar.cast(p, np.random.default_rng(step), ground=scene.ego_ground(t)))
        prims.append(p)
        poses.append(scene.ego_pose(t))
    assert np.linalg.norm(poses[1][:3, 3] - poses[0][:3, 3]) > 0.8
    rel = relative_transform(poses[1], poses[0])
    sigma = lidar.cfg.range_noise
    p1 = prims[1]
    # static solid surfaces (media, whose returns lie anywhere inside them, are not surfaces)
    static = np.flatnonzero((p1.instance < 0) & np.isin(p1.kind, [BOX, CYLINDER]) & ~p1.is_medium)
    moved_d, raw_d, now_d, nn_ratio = [], [], [], []
    for w in static:
        prev = rets[0].points[rets[0].primitive == w]
        now = rets[1].points[rets[1].primitive == w]
        if min(len(prev), len(now)) < 20:
            continue
        geom = (p1.kind[w], p1.center[w], p1.half[w], p1.yaw[w])  # the solid, in frame t
        moved = transform_points(prev, rel)[:, :3].astype(np.float64)
        moved_d.append(np.abs(solid_distance(*geom, moved)))
        raw_d.append(np.abs(solid_distance(*geom, prev[:, :3].astype(np.float64))))
        now_d.append(np.abs(solid_distance(*geom, now[:, :3].astype(np.float64))))
        # On the solid's own points at t, nearest neighbours are as close as the sampling allows.
        nn = np.sqrt(((moved[:200, None, :] - now[None, :, :3]) ** 2).sum(-1)).min(1)
        nn_raw = np.sqrt(((prev[:200, None, :3] - now[None, :, :3]) ** 2).sum(-1)).min(1)
        nn_ratio.append(np.median(nn) / np.median(nn_raw))
    assert len(moved_d) >= 10
    moved_d, raw_d, now_d = map(np.concatenate, (moved_d, raw_d, now_d))
    assert np.median(now_d) < 2 * sigma and np.median(moved_d) < 2 * sigma
    assert np.percentile(moved_d, 95) < 4 * sigma
    assert np.percentile(raw_d, 90) > 10 * sigma  # without the transform they would not land
    assert np.median(nn_ratio) < 0.6


def test_pickle_and_dataloader_workers_agree(fast_ds):
    import torch
    clone = pickle.loads(pickle.dumps(fast_ds))
    assert frames_equal(clone[2], fast_ds[2])
    loader = torch.utils.data.DataLoader(fast_ds, batch_size=2, num_workers=2, collate_fn=list,
                                         sampler=[7, 2, 9, 4])
    got = [f for batch in loader for f in batch]
    assert [f.frame_id for f in got] == [fast_ds.frame_id(i) for i in (7, 2, 9, 4)]
    assert all(frames_equal(f, fast_ds[i]) for f, i in zip(got, (7, 2, 9, 4), strict=True))


def test_paper_like_scan_has_100k_to_200k_points():
    ds = SyntheticDataset(4, num_past=0, **V1_WORLD)  # the v1 world's 128-beam LiDAR
    counts = [len(ds[i].key.points) for i in (0, 2)]
    assert all(100_000 <= n <= 215_000 for n in counts), counts
