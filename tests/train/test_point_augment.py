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
    from tp_plugin.train.point_augment import thinned_boxes

    rng = np.random.default_rng(6)
    on_odd = np.c_[rng.uniform(9.0, 11.0, (30, 2)), rng.uniform(0.3, 1.5, 30), np.ones(30)]  # seen by odd beams
    on_all = np.c_[rng.uniform(29.0, 31.0, (30, 2)), rng.uniform(0.3, 1.5, 30), np.ones(30)]
    points = np.concatenate([on_odd, on_all]).astype(np.float32)
    beam = np.r_[np.full(30, 7), np.arange(30) % 4]
    boxes = Boxes([[10.0, 10.0, 0.9], [30.0, 30.0, 0.9], [50.0, 0.0, 0.9]], [[2.5, 2.5, 1.8]] * 3, [0.0, 0.3, 0.0],
                  [0, 0, 2], ignore=[False, False, True])
    before = Frame(Scan(points, 0.0, np.eye(4), beam), [], boxes, "f")
    after = Frame(augment_scan_points(before.key, PointDraw(factor=2, offset=0), rng), [], boxes, "f")
    assert thinned_boxes(before, after).ignore.tolist() == [True, False, True]
    out = augment_points(before, PointAugmentConfig(max_dropout=0.0), rng)
    assert out is before and out.boxes.ignore.tolist() == [False, False, True]


def _cluster(rng: np.random.Generator, x: float, beams: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """One point per listed beam inside the 1 x 1 x 2 m box centred at (x, 0, 1)."""
    pts = np.c_[x + rng.uniform(-0.3, 0.3, len(beams)), rng.uniform(-0.3, 0.3, len(beams)),
                rng.uniform(0.2, 1.8, len(beams)), np.ones(len(beams))]
    return pts.astype(np.float32), np.asarray(beams)


def test_a_box_thinned_below_min_points_is_sparse_ignored_or_background() -> None:
    """Every fourth beam kept (offset 0). Per box, its points per scan and what must become of it at
    min_points 3: the oracle is the beam arithmetic of each cluster."""
    from tp_plugin.train.point_augment import thinned_boxes

    rng = np.random.default_rng(2)
    key_beams = {"A": [0, 1, 2, 3], "B": [0, 4, 8, 1, 2], "C": [1, 2], "D": [0, 1], "E": [0], "F": [1, 2, 3, 5]}
    past_beams = {"A": [], "B": [], "C": [], "D": [], "E": [4, 8, 5], "F": [1, 2, 3]}
    # kept points after the draw: A 1 of 4 (sparse), B 3 of 5 (kept), C 0 of 2 (emptied), D 1 of 2 (below 3
    # before: the rule before augmentation's business, left), E 1 + 2 of 1 + 3 (kept: past scans count),
    # F 0 of 7 (emptied)
    keys, pasts = zip(*[(_cluster(rng, 10.0 * i, key_beams[n]), _cluster(rng, 10.0 * i, past_beams[n]))
                        for i, n in enumerate("ABCDEF")], strict=True)
    key = Scan(np.concatenate([k[0] for k in keys]), 0.0, np.eye(4), np.concatenate([k[1] for k in keys]))
    past = Scan(np.concatenate([p[0] for p in pasts]), -0.1, np.eye(4), np.concatenate([p[1] for p in pasts]))
    boxes = Boxes([[10.0 * i, 0.0, 1.0] for i in range(6)], [[1.0, 1.0, 2.0]] * 6, [0.0] * 6, [2] * 6)
    before = Frame(key, [past], boxes, "f")
    draw = PointDraw(factor=4, offset=0)
    after = Frame(augment_scan_points(key, draw, rng), [augment_scan_points(past, draw, rng)], boxes, "f")
    sparse = [True, False, True, False, False, True]
    assert thinned_boxes(before, after, min_points=3).ignore.tolist() == sparse
    dropped = thinned_boxes(before, after, min_points=3, drop_sparse=True)
    np.testing.assert_array_equal(dropped.center, boxes.center[~np.array(sparse)])
    assert not dropped.ignore.any()
    assert thinned_boxes(before, after).ignore.tolist() == [False, False, True, False, False, True]  # min 1
    cfg = PointAugmentConfig(beam_subsample_prob=1.0, beam_factors=(4,), min_beams=1)
    positives = Frame(key, [past], boxes.select(np.array([0, 1, 4, 5])), "f")  # what the rule before left
    for seed in range(20):  # through augment_points: the drawn offset decides; no box kept under 3 points
        out = augment_points(positives, cfg, np.random.default_rng(seed), min_points=3, drop_sparse=True)
        for c in out.boxes.center:
            inside = [np.all(np.abs(s.points[:, :3] - c) < [0.5, 0.5, 1.0], axis=1) for s in (out.key, *out.past)]
            assert sum(int(i.sum()) for i in inside) >= 3
