"""Training samples: read with the boxes of the whole crop, augmented, then cut to the pillar grid."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import tp_plugin.data  # noqa: F401  (registers "synthetic")
from tp_plugin.data.types import Boxes, Frame, Scan
from tp_plugin.registries import DATASETS
from tp_plugin.train.augment import AugmentConfig, sample_augmentation
from tp_plugin.train.batches import TrainFrames, in_region, sparse_boxes_dropped, sparse_boxes_ignored
from tp_plugin.train.render_cache import RenderCache
from tp_plugin.train.sampling import SampleRequest


def single_scan_model(x_range: tuple[float, float], y_range: tuple[float, float]) -> SimpleNamespace:
    """What TrainFrames reads of a model: its state kind, scan count and pillar grid."""
    return SimpleNamespace(state_kind="none", num_scans=1, grid=SimpleNamespace(x_range=x_range, y_range=y_range))


def test_a_turned_sample_has_a_box_for_every_object_its_grid_shows(tmp_path: Path) -> None:
    """Oracle: every agent of the scene, moved by the drawn augmentation and kept when its centre falls in
    the grid. Turned by up to pi and shifted, the sample must hold exactly those: objects that were behind
    the ego or beside the grid before the turn included."""
    cfg = DATASETS.preset_config("synthetic", "fast")
    cfg.update({"num_past": 0, "num_frames": 4})
    ds = DATASETS.build(cfg)
    s = ds.settings
    region = (tuple(s.x_range), tuple(s.y_range))
    frames = TrainFrames(RenderCache(ds, tmp_path), single_scan_model(*region),
                         AugmentConfig(flip_y_prob=0.0, max_yaw=np.pi, scale_range=0.0, translation=5.0,
                                       points={"beam_subsample_prob": 0.0, "max_dropout": 0.0},
                                       gt_sampling={"enabled": False}))
    came_in = 0
    for index, seed in [(0, 3), (1, 11), (2, 5), (3, 8)]:
        sample = frames[SampleRequest(index, 0, seed)]
        aug = sample_augmentation(frames.augment, np.random.default_rng(seed))
        every = ds.scene(index).ego_boxes(0.0)
        a = aug.matrix()
        xy = every.center[:, :2] @ a[:2, :2].T + a[:2, 3]
        want = ((xy[:, 0] >= s.x_range[0]) & (xy[:, 0] < s.x_range[1]) &
                (xy[:, 1] >= s.y_range[0]) & (xy[:, 1] < s.y_range[1]))
        assert sorted(sample.frame.boxes.track_id) == sorted(every.track_id[want])
        came_in += int((want & ~ds.in_region(every.center)).sum())
        got = dict(zip(sample.frame.boxes.track_id.tolist(), sample.frame.boxes.center[:, :2], strict=True))
        for tid, c in zip(every.track_id[want].tolist(), xy[want], strict=True):
            np.testing.assert_allclose(got[tid], c, atol=1e-6)
    assert came_in > 0  # the turns brought in objects the unturned region did not annotate


def test_in_region_keeps_centres_in_the_half_open_rectangle() -> None:
    centre = np.array([[0.0, 0.0, 0], [9.99, 4.99, 0], [10.0, 0, 0], [5, -5.0, 0], [5, 5.0, 0], [-0.01, 0, 0]])
    boxes = Boxes(centre, np.ones((6, 3)), np.zeros(6), np.zeros(6, np.int64), track_id=np.arange(6))
    frame = Frame(key=Scan(np.zeros((0, 4), np.float32), 0.0, np.eye(4)), boxes=boxes, frame_id="f")
    kept = in_region(frame, ((0.0, 10.0), (-5.0, 5.0)))
    assert kept.boxes.track_id.tolist() == [0, 1, 3]
    assert kept.frame_id == "f" and kept.key is frame.key
    inside = in_region(kept, ((0.0, 10.0), (-5.0, 5.0)))
    assert inside is kept  # nothing to cut: the same frame


def _unaugmented(tmp_path: Path, **options: Any) -> tuple[Any, TrainFrames]:
    """Three single-scan frames of the fast world and TrainFrames over them, augmentation off."""
    cfg = DATASETS.preset_config("synthetic", "fast")
    cfg.update({"num_past": 0, "num_frames": 3})
    ds = DATASETS.build(cfg)
    s = ds.settings
    model = single_scan_model(tuple(s.x_range), tuple(s.y_range))
    return ds, TrainFrames(RenderCache(ds, tmp_path), model, AugmentConfig(enabled=False), **options)


def test_boxes_with_too_few_points_are_ignored(tmp_path: Path) -> None:
    """min_points: oracle = the dataset's own per-object point counts of the keyframe (owner ids of the
    ray-cast points), independent of the cache and of the point-in-box test."""
    ds, frames = _unaugmented(tmp_path, min_points=3)
    off = AugmentConfig(enabled=False)
    sparse = 0
    for index in range(3):
        rendered = ds.render(index)
        want = dict(zip(rendered.frame.boxes.track_id.tolist(), (rendered.point_counts[:, 0] < 3).tolist(),
                        strict=True))
        got = frames[SampleRequest(index, 0, 1)].frame.boxes
        assert sorted(got.track_id.tolist()) == sorted(want)
        assert {t: bool(i) for t, i in zip(got.track_id.tolist(), got.ignore, strict=True)} == want
        sparse += int(((rendered.point_counts[:, 0] > 0) & (rendered.point_counts[:, 0] < 3)).sum())
    assert sparse > 0  # some boxes had one or two points: the rule did something
    with pytest.raises(ValueError, match="min_points"):
        TrainFrames(RenderCache(ds, tmp_path), single_scan_model((0.0, 1.0), (0.0, 1.0)), off, min_points=0)


def test_sparse_boxes_become_background_when_asked(tmp_path: Path) -> None:
    """sparse_boxes 'background': the boxes the dataset's own owner counts put under min_points are gone
    (their cells are negatives), every other box is there and not ignored."""
    ds, frames = _unaugmented(tmp_path, min_points=3, sparse_boxes="background")
    off = AugmentConfig(enabled=False)
    dropped = 0
    for index in range(3):
        rendered = ds.render(index)
        counts = rendered.point_counts[:, 0]
        want = sorted(rendered.frame.boxes.track_id[counts >= 3].tolist())
        got = frames[SampleRequest(index, 0, 1)].frame.boxes
        assert sorted(got.track_id.tolist()) == want and not got.ignore.any()
        dropped += int((counts < 3).sum())
    assert dropped > 0
    with pytest.raises(ValueError, match="sparse_boxes"):
        TrainFrames(RenderCache(ds, tmp_path), single_scan_model((0.0, 1.0), (0.0, 1.0)), off, sparse_boxes="mask")


def test_sparse_boxes_without_counts_use_the_keyframe_points() -> None:
    pts = np.zeros((5, 4), np.float32)
    pts[:2, :3] = [[1.0, 0.0, 0.5], [1.2, 0.1, 0.5]]  # 2 points in box 0
    pts[2:, :3] = [[5.0, 0.0, 0.5], [5.1, 0.0, 0.6], [4.9, 0.1, 0.4]]  # 3 in box 1
    boxes = Boxes(np.array([[1.0, 0, 0.5], [5.0, 0, 0.5]]), np.ones((2, 3)), np.zeros(2), np.zeros(2, np.int64),
                  track_id=np.arange(2))
    frame = Frame(key=Scan(pts, 0.0, np.eye(4)), boxes=boxes)
    assert sparse_boxes_ignored(frame, None, 3).boxes.ignore.tolist() == [True, False]
    assert sparse_boxes_ignored(frame, None, 1) is frame
    assert sparse_boxes_ignored(frame, np.array([[3], [2]]), 3).boxes.ignore.tolist() == [False, True]
    assert sparse_boxes_dropped(frame, None, 3).boxes.track_id.tolist() == [1]
    assert sparse_boxes_dropped(frame, None, 2) is frame
    assert sparse_boxes_dropped(frame, np.array([[0], [5]]), 1).boxes.track_id.tolist() == [1]  # none inside


def _inside_oriented(points: np.ndarray, boxes: Boxes) -> np.ndarray:
    """Brute force: each box's count of points inside it (rotated into the box frame), (M,)."""
    out = []
    for c, size, yaw in zip(boxes.center, boxes.size, boxes.yaw, strict=True):
        d = points[:, :3] - c
        cs, sn = np.cos(yaw), np.sin(yaw)
        local = np.c_[cs * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + cs * d[:, 1], d[:, 2]]
        out.append(int(np.all(np.abs(local) <= size / 2, axis=1).sum()))
    return np.asarray(out, int)


@pytest.mark.parametrize("mode", ["background", "ignore"])
def test_boxes_thinned_by_beam_subsampling_follow_the_sparse_rule(tmp_path: Path, mode: str) -> None:
    """Every sample seen through every fourth beam: no positive is left with fewer than min_points points of
    its keyframe (a brute-force count in the oriented box), and some boxes that had enough before the
    thinning are gone (background) or ignored."""
    cfg = DATASETS.preset_config("synthetic", "fast")
    cfg.update({"num_past": 0, "num_frames": 4})
    ds = DATASETS.build(cfg)
    s = ds.settings
    aug = AugmentConfig(flip_y_prob=0.0, max_yaw=0.0, scale_range=0.0, translation=0.0,
                        points={"beam_subsample_prob": 1.0, "beam_factors": [4], "min_beams": 1, "max_dropout": 0.0},
                        gt_sampling={"enabled": False})
    frames = TrainFrames(RenderCache(ds, tmp_path), single_scan_model(tuple(s.x_range), tuple(s.y_range)), aug,
                         min_points=3, sparse_boxes=mode)
    thinned = 0
    for index in range(4):
        rendered = ds.render(index)
        enough = rendered.frame.boxes.select(np.flatnonzero(rendered.point_counts[:, 0] >= 3))
        got = frames[SampleRequest(index, 0, 7)].frame
        positive = got.boxes.select(np.flatnonzero(~got.boxes.ignore))
        assert (_inside_oriented(got.key.points, positive) >= 3).all()
        if mode == "background":
            assert not got.boxes.ignore.any()
            thinned += len(enough) - len(got.boxes)
        else:
            thinned += len(enough) - len(positive)
    assert thinned > 0
