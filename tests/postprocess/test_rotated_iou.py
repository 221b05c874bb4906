"""Exact rotated BEV IoU against shapely polygons (the oracle) and closed-form cases."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon

from tp_plugin.data.types import Boxes
from tp_plugin.postprocess.rotated_iou import (
    bev_boxes,
    box_corners,
    candidate_pairs,
    intersection_area_pairs,
    rotated_iou_matrix,
    rotated_iou_pairs,
)


def random_bev(rng: np.random.Generator, n: int, spread: float = 3.0) -> np.ndarray:
    return np.column_stack([
        rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n),
        rng.uniform(0.1, 6.0, n), rng.uniform(0.1, 3.0, n), rng.uniform(-2 * np.pi, 2 * np.pi, n),
    ])


def shapely_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ca, cb = box_corners(a), box_corners(b)
    out = []
    for pa, pb in zip(ca, cb, strict=True):
        ga, gb = Polygon(pa), Polygon(pb)
        inter = ga.intersection(gb).area
        out.append(inter / (ga.area + gb.area - inter))
    return np.array(out)


def test_corners_match_heading_and_extent() -> None:
    corners = box_corners(np.array([[10.0, -2.0, 4.0, 2.0, np.pi / 2]]))[0]
    # Heading +y: the length runs along y, the width along x; counter-clockwise from front-left.
    np.testing.assert_allclose(corners, [[9.0, 0.0], [9.0, -4.0], [11.0, -4.0], [11.0, 0.0]], atol=1e-12)
    assert Polygon(corners).exterior.is_ccw


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_pairs_match_shapely(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = random_bev(rng, 3000), random_bev(rng, 3000)
    ours, ref = rotated_iou_pairs(a, b), shapely_iou(a, b)
    assert (ref > 0).mean() > 0.3  # the set exercises overlaps, not only disjoint pairs
    np.testing.assert_allclose(ours, ref, atol=1e-9, rtol=0)


def test_near_degenerate_configurations_match_shapely() -> None:
    rng = np.random.default_rng(7)
    a = random_bev(rng, 2000)
    b = a.copy()
    kind = np.arange(2000) % 5
    b[kind == 0, 4] += rng.uniform(-1e-3, 1e-3, (kind == 0).sum())  # almost aligned
    b[kind == 1, :2] += rng.uniform(-1e-3, 1e-3, ((kind == 1).sum(), 2))  # almost concentric
    b[kind == 2, 2:4] *= rng.uniform(0.2, 0.9, ((kind == 2).sum(), 1))  # nested, rotated
    b[kind == 2, 4] += rng.uniform(-0.3, 0.3, (kind == 2).sum())
    b[kind == 3, 4] += np.pi / 2 + rng.uniform(-1e-2, 1e-2, (kind == 3).sum())  # crossing
    b[kind == 4, 0] += a[kind == 4, 2] * rng.uniform(0.9, 1.1, (kind == 4).sum())  # barely touching
    np.testing.assert_allclose(rotated_iou_pairs(a, b), shapely_iou(a, b), atol=1e-9, rtol=0)


def test_closed_form_cases() -> None:
    box = np.array([[1.0, 2.0, 4.0, 2.0, 0.3]])
    flipped = box.copy()
    flipped[0, 4] += np.pi  # the same rectangle, heading reversed (shapely itself fails on this one)
    assert rotated_iou_pairs(box, box)[0] == pytest.approx(1.0, abs=1e-12)
    assert rotated_iou_pairs(box, flipped)[0] == pytest.approx(1.0, abs=1e-12)
    # A 2x2 square and the same square turned by 45 degrees: the octagon of area 8 (sqrt2 - 1).
    sq = np.array([[0.0, 0.0, 2.0, 2.0, 0.0]])
    diamond = np.array([[0.0, 0.0, 2.0, 2.0, np.pi / 4]])
    octagon = 8 * (np.sqrt(2) - 1)
    assert intersection_area_pairs(sq, diamond)[0] == pytest.approx(octagon, abs=1e-12)
    assert rotated_iou_pairs(sq, diamond)[0] == pytest.approx(octagon / (8 - octagon), abs=1e-12)
    # Half overlap along the heading, edges touching, and far apart.
    shifted = np.array([[1.0, 0.0, 2.0, 2.0, 0.0]])
    assert rotated_iou_pairs(sq, shifted)[0] == pytest.approx(2.0 / 6.0, abs=1e-12)
    touching = np.array([[2.0, 0.0, 2.0, 2.0, 0.0]])
    assert rotated_iou_pairs(sq, touching)[0] == pytest.approx(0.0, abs=1e-12)
    far = np.array([[50.0, 0.0, 2.0, 2.0, 1.0]])
    assert rotated_iou_pairs(sq, far)[0] == 0.0
    inner = np.array([[0.0, 0.0, 1.0, 1.0, 0.7]])
    assert rotated_iou_pairs(sq, inner)[0] == pytest.approx(0.25, abs=1e-12)


def test_zero_area_boxes_give_zero_not_nan() -> None:
    flat = np.array([[0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0, 0.0]])
    other = np.array([[0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0, 0.3]])
    np.testing.assert_array_equal(rotated_iou_pairs(flat, other), [0.0, 0.0])


def test_matrix_equals_pairs_and_pruning_keeps_every_overlap() -> None:
    rng = np.random.default_rng(3)
    a, b = random_bev(rng, 60, spread=15.0), random_bev(rng, 45, spread=15.0)
    matrix = rotated_iou_matrix(a, b)
    ia, ib = np.meshgrid(np.arange(60), np.arange(45), indexing="ij")
    dense = rotated_iou_pairs(a[ia.ravel()], b[ib.ravel()]).reshape(60, 45)
    np.testing.assert_allclose(matrix, dense, atol=1e-12)
    pa, pb = candidate_pairs(a, b)
    candidate = np.zeros((60, 45), dtype=bool)
    candidate[pa, pb] = True
    assert not (dense > 0)[~candidate].any()
    assert 0 < candidate.sum() < candidate.size
    assert rotated_iou_matrix(a[:0], b).shape == (0, 45)


def test_large_inputs_are_processed_in_chunks() -> None:
    rng = np.random.default_rng(4)
    a, b = random_bev(rng, 70000), random_bev(rng, 70000)  # more than two chunks
    iou = rotated_iou_pairs(a, b)
    pick = rng.choice(len(a), 500, replace=False)
    np.testing.assert_allclose(iou[pick], shapely_iou(a[pick], b[pick]), atol=1e-9)


def test_bev_boxes_from_boxes_and_shape_errors() -> None:
    boxes = Boxes(np.array([[1.0, 2.0, 3.0]]), np.array([[4.0, 2.0, 1.5]]), np.array([0.5]), np.array([0]))
    np.testing.assert_array_equal(bev_boxes(boxes), [[1.0, 2.0, 4.0, 2.0, 0.5]])
    with pytest.raises(ValueError, match=r"shape \(N, 5\)"):
        rotated_iou_pairs(np.zeros((3, 4)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="equal shapes"):
        rotated_iou_pairs(np.zeros((3, 5)), np.zeros((2, 5)))
