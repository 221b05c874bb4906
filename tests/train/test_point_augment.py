"""Beam subsampling and point dropout: one draw for every scan of a sample, as one sparser sensor."""

from __future__ import annotations

import numpy as np
import pytest

from registry import ConfigError
from tp_plugin.data.transforms import pose_from_xy_yaw
from tp_plugin.data.types import Boxes, Frame, Scan
from tp_plugin.train.augment import AugmentConfig, augment_frame
from tp_plugin.train.point_augment import (
    PointAugmentConfig,
    PointDraw,
    augment_points,
    augment_scan_points,
    sample_points_draw,
)


def _scan(rng: np.random.Generator, beams: int = 128, per_beam: int = 50, with_beam: bool = True) -> Scan:
    beam = np.repeat(np.arange(beams), per_beam)
    pts = np.c_[rng.uniform(-50, 50, (len(beam), 3)), beam / beams].astype(np.float32)  # intensity encodes the beam
    return Scan(pts, 0.0, pose_from_xy_yaw(1.0, 2.0, 0.1), beam if with_beam else None)


def _frame(rng: np.random.Generator, with_beam: bool = True) -> Frame:
    scans = [_scan(rng, with_beam=with_beam) for _ in range(3)]
    return Frame(scans[0], scans[1:], Boxes(np.zeros((0, 3)), np.zeros((0, 3)), [], []), "f")


def test_a_subsampled_sample_keeps_every_factor_th_beam_in_every_scan() -> None:
    cfg = PointAugmentConfig(beam_subsample_prob=1.0, beam_factors=(2, 4))
    seen = set()
    for seed in range(40):
        frame = _frame(np.random.default_rng(seed))
        out = augment_points(frame, cfg, np.random.default_rng(seed))
        kept = [np.unique(s.beam) for s in (out.key, *out.past)]
        assert all(np.array_equal(k, kept[0]) for k in kept)  # one sensor for the whole sample
        steps = np.unique(np.diff(kept[0]))
        assert len(steps) == 1 and steps[0] in (2, 4)
        seen.add((int(steps[0]), int(kept[0][0])))
        for scan in (out.key, *out.past):  # the points are the original points of those beams
            np.testing.assert_array_equal(scan.points[:, 3] * 128, scan.beam.astype(np.float32))
            assert len(scan.points) == 50 * 128 // steps[0]
    assert {f for f, _ in seen} == {2, 4} and len(seen) >= 5  # both factors, several offsets


def test_dropout_removes_about_the_drawn_fraction_and_scans_without_beams_are_not_subsampled() -> None:
    rng = np.random.default_rng(0)
    scan = _scan(rng, with_beam=False)
    out = augment_scan_points(scan, PointDraw(factor=4, offset=1, dropout=0.3), rng)
    assert out.beam is None
    assert abs(len(out.points) / len(scan.points) - 0.7) < 0.02
    kept_rows = {tuple(p) for p in scan.points.tolist()}
    assert all(tuple(p) in kept_rows for p in out.points.tolist())
    fractions = [sample_points_draw(PointAugmentConfig(max_dropout=0.2), rng).dropout for _ in range(300)]
    assert min(fractions) >= 0.0 and max(fractions) <= 0.2 and 0.08 < np.mean(fractions) < 0.12


def test_a_sparse_sensor_is_not_subsampled_below_min_beams() -> None:
    cfg = PointAugmentConfig(beam_subsample_prob=1.0, beam_factors=(2, 4), min_beams=16)
    rng = np.random.default_rng(5)
    assert {sample_points_draw(cfg, rng, beams=32).factor for _ in range(50)} == {2}  # 32 / 4 = 8 < 16
    assert {sample_points_draw(cfg, rng, beams=128).factor for _ in range(50)} == {2, 4}
    assert {sample_points_draw(cfg, rng, beams=16).factor for _ in range(20)} == {1}
    scan = _scan(rng, beams=32)
    frame = Frame(scan, [], Boxes(np.zeros((0, 3)), np.zeros((0, 3)), [], []), "f")
    out = augment_points(frame, cfg, rng)
    assert len(np.unique(out.key.beam)) == 16


def test_off_by_default_and_draws_use_a_fixed_count_of_numbers() -> None:
    frame = _frame(np.random.default_rng(1))
    assert augment_points(frame, PointAugmentConfig(), np.random.default_rng(0)) is frame
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    sample_points_draw(PointAugmentConfig(), a)
    sample_points_draw(PointAugmentConfig(beam_subsample_prob=1.0, max_dropout=0.5), b)
    assert a.random() == b.random()


def test_the_whole_augmentation_subsamples_after_the_global_transform() -> None:
    frame = _frame(np.random.default_rng(2))
    cfg = AugmentConfig(max_yaw=np.pi, translation=3.0, points=PointAugmentConfig(beam_subsample_prob=1.0))
    out = augment_frame(frame, cfg, np.random.default_rng(3))
    assert len(out.key.points) < len(frame.key.points) and out.key.beam is not None
    assert len(out.key.beam) == len(out.key.points)


def test_config_is_validated() -> None:
    with pytest.raises((ConfigError, ValueError), match="beam_factors"):
        PointAugmentConfig(beam_factors=(1, 2))
    with pytest.raises((ConfigError, ValueError)):
        PointAugmentConfig(max_dropout=1.0)


def test_a_box_whose_every_point_is_gone_becomes_ignore() -> None:
    from tp_plugin.train.point_augment import emptied_boxes_ignored

    rng = np.random.default_rng(6)
    on_odd = np.c_[rng.uniform(9.0, 11.0, (30, 2)), rng.uniform(0.3, 1.5, 30), np.ones(30)]  # seen by odd beams
    on_all = np.c_[rng.uniform(29.0, 31.0, (30, 2)), rng.uniform(0.3, 1.5, 30), np.ones(30)]
    points = np.concatenate([on_odd, on_all]).astype(np.float32)
    beam = np.r_[np.full(30, 7), np.arange(30) % 4]
    boxes = Boxes([[10.0, 10.0, 0.9], [30.0, 30.0, 0.9], [50.0, 0.0, 0.9]], [[2.5, 2.5, 1.8]] * 3, [0.0, 0.3, 0.0],
                  [0, 0, 2], ignore=[False, False, True])
    before = Frame(Scan(points, 0.0, np.eye(4), beam), [], boxes, "f")
    after = Frame(augment_scan_points(before.key, PointDraw(factor=2, offset=0), rng), [], boxes, "f")
    assert emptied_boxes_ignored(before, after).ignore.tolist() == [True, False, True]
    out = augment_points(before, PointAugmentConfig(max_dropout=0.0), rng)
    assert out is before and out.boxes.ignore.tolist() == [False, False, True]
