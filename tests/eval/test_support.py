"""Points inside rotated 3D boxes (tp_plugin.eval.support) against shapely polygons and brute force."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely import affinity
from shapely.geometry import box as shapely_box

from tp_plugin.data.types import Boxes
from tp_plugin.eval.support import (
    SUPPORT_MIN_POINTS,
    box_point_counts,
    box_support,
    point_box_pairs,
    points_in_boxes,
)


def random_boxes(rng: np.random.Generator, m: int, spread: float = 40.0) -> Boxes:
    """Overlapping boxes of every heading, from pedestrian to truck size, some far from the origin."""
    centre = np.column_stack([rng.uniform(-spread, spread, (m, 2)), rng.uniform(-1.0, 2.0, m)])
    size = np.column_stack([rng.uniform(0.3, 14.0, m), rng.uniform(0.3, 3.5, m), rng.uniform(0.5, 4.0, m)])
    return Boxes(centre, size, rng.uniform(-2 * np.pi, 2 * np.pi, m), rng.integers(0, 3, m))


def points_near(rng: np.random.Generator, boxes: Boxes, n: int, spread: float = 45.0) -> np.ndarray:
    """(n, 4) float32 points: half spread uniformly, half clustered on and around the boxes."""
    k = n // 2
    uniform = np.column_stack([rng.uniform(-spread, spread, (k, 2)), rng.uniform(-2.0, 5.0, k)])
    owner = rng.integers(0, len(boxes), n - k)
    local = rng.uniform(-0.7, 0.7, (n - k, 3)) * boxes.size[owner]  # inside and just outside
    cos, sin = np.cos(boxes.yaw[owner]), np.sin(boxes.yaw[owner])
    near = boxes.center[owner] + np.column_stack([cos * local[:, 0] - sin * local[:, 1],
                                                  sin * local[:, 0] + cos * local[:, 1], local[:, 2]])
    xyz = np.vstack([uniform, near])
    return np.column_stack([xyz, rng.random(n)]).astype(np.float32)


def oracle_inside(points: np.ndarray, boxes: Boxes, margin: float = 0.0) -> np.ndarray:
    """(N, M) bool from shapely: the footprint rectangle built, rotated and moved by shapely.affinity."""
    xyz = points[:, :3].astype(np.float64)
    out = np.zeros((len(points), len(boxes)), dtype=bool)
    for k in range(len(boxes)):
        (cx, cy, cz), (length, width, height) = boxes.center[k], boxes.size[k] + 2 * margin
        foot = shapely_box(-length / 2, -width / 2, length / 2, width / 2)
        foot = affinity.translate(affinity.rotate(foot, boxes.yaw[k], origin=(0, 0), use_radians=True), cx, cy)
        in_z = np.abs(xyz[:, 2] - cz) <= height / 2
        out[:, k] = shapely.intersects_xy(foot, xyz[:, 0], xyz[:, 1]) & in_z  # the boundary counts
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pairs_and_counts_match_shapely(seed: int) -> None:
    rng = np.random.default_rng(seed)
    boxes = random_boxes(rng, 120)
    points = points_near(rng, boxes, 20_000)
    truth = oracle_inside(points, boxes)
    assert truth.any(axis=0).mean() > 0.9 and (truth.sum(axis=1) > 1).any()  # overlaps, most boxes hold points
    point, box = point_box_pairs(points, boxes)
    assert len(set(zip(point.tolist(), box.tolist(), strict=True))) == len(point)  # each pair once
    np.testing.assert_array_equal(np.sort(point * len(boxes) + box), np.flatnonzero(truth.ravel()))
    np.testing.assert_array_equal(box_point_counts(points, boxes), truth.sum(axis=0))
    np.testing.assert_array_equal(points_in_boxes(points, boxes), truth.any(axis=1))


@pytest.mark.parametrize("cell", [0.1, 0.37, 1.0, 6.0, 200.0])
def test_the_prefilter_cell_never_changes_the_result(cell: float) -> None:
    rng = np.random.default_rng(11)
    boxes = random_boxes(rng, 60, spread=20.0)
    points = points_near(rng, boxes, 8_000, spread=25.0)
    _, box = point_box_pairs(points, boxes, cell=cell)
    np.testing.assert_array_equal(np.bincount(box, minlength=len(boxes)), oracle_inside(points, boxes).sum(axis=0))


def test_margin_grows_every_side() -> None:
    rng = np.random.default_rng(5)
    boxes = random_boxes(rng, 50, spread=15.0)
    points = points_near(rng, boxes, 10_000, spread=20.0)
    grown = box_point_counts(points, boxes, margin=0.25)
    np.testing.assert_array_equal(grown, oracle_inside(points, boxes, margin=0.25).sum(axis=0))
    assert (grown >= box_point_counts(points, boxes)).all() and (grown > box_point_counts(points, boxes)).any()


def test_length_runs_along_the_heading_and_the_boundary_counts() -> None:
    # A 4 x 2 x 2 box at (10, 0, 1) heading +y: it spans x in [9, 11], y in [-2, 2], z in [0, 2].
    boxes = Boxes([[10.0, 0.0, 1.0]], [[4.0, 2.0, 2.0]], [np.pi / 2], [0])
    pts = np.array([[10.0, 1.9, 1.0], [10.9, 0.0, 1.0],     # inside: along the length, across the width
                    [11.5, 0.0, 1.0], [10.0, 2.1, 1.0],     # outside: the width and length swapped would hold them
                    [10.0, 0.0, 2.3], [10.0, 0.0, -0.1],    # above and below
                    [11.0, 2.0, 2.0], [9.0, -2.0, 0.0]])    # corners: on the boundary, inside
    mask = points_in_boxes(pts, boxes)
    np.testing.assert_array_equal(mask, [True, True, False, False, False, False, True, True])


def test_points_on_cell_lines_and_box_edges_on_a_lattice() -> None:
    """Axis-aligned boxes whose edges lie on the prefilter's cell lines, points on an integer lattice."""
    g = np.arange(-3.0, 13.0, 0.5)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    pts = np.column_stack([xx.ravel(), yy.ravel(), np.ones(xx.size), np.zeros(xx.size)])
    boxes = Boxes([[2.0, 2.0, 1.0], [7.5, 4.0, 1.0], [0.0, 0.0, 1.0]], [[4.0, 2.0, 2.0], [3.0, 3.0, 2.0],
                                                                         [1.0, 1.0, 2.0]], [0.0, 0.0, 0.0], [0, 0, 0])
    # box 0 spans x in [0, 4], y in [1, 3]: 9 x 5 lattice points, its edges on them; box 1: 7 x 7; box 2: 3 x 3
    for cell in (0.5, 1.0, 2.0):
        _, box = point_box_pairs(pts, boxes, cell=cell)
        np.testing.assert_array_equal(np.bincount(box, minlength=3), [45, 49, 9])


def test_non_finite_points_and_boxes_hold_nothing() -> None:
    rng = np.random.default_rng(3)
    boxes = random_boxes(rng, 30, spread=10.0)
    points = points_near(rng, boxes, 4_000, spread=12.0)
    points[::5, 0] = np.nan
    points[1::7, 2] = np.inf
    bad = Boxes(np.vstack([boxes.center, [[np.nan, 0.0, 0.0], [0.0, 0.0, 0.0]]]),
                np.vstack([boxes.size, [[2.0, 2.0, 2.0], [2.0, np.inf, 2.0]]]), np.r_[boxes.yaw, 0.0, 0.0],
                np.zeros(32, np.int64))
    counts = box_point_counts(points, bad)
    finite = np.isfinite(points[:, :3]).all(axis=1)
    np.testing.assert_array_equal(counts[:30], oracle_inside(points[finite], boxes).sum(axis=0))
    assert counts[30] == 0 and counts[31] == 0


def test_a_huge_box_holds_every_finite_point() -> None:
    rng = np.random.default_rng(4)
    points = rng.uniform(-150, 150, (5_000, 4)).astype(np.float32)
    points[:10, 1] = np.nan
    boxes = Boxes([[0.0, 0.0, 0.0], [50.0, 50.0, 0.0]], [[1e30, 1e30, 1e30], [4.0, 2.0, 400.0]], [0.3, 1.0], [0, 0])
    counts = box_point_counts(points, boxes)
    assert counts[0] == 4_990
    assert counts[1] == oracle_inside(points[10:], boxes.select(np.array([1]))).sum() > 0


def test_empty_inputs_and_other_dtypes() -> None:
    boxes = random_boxes(np.random.default_rng(0), 5)
    assert box_point_counts(np.zeros((0, 4), np.float32), boxes).tolist() == [0] * 5
    assert box_point_counts(np.zeros((10, 3)), Boxes.empty()).shape == (0,)
    lattice = np.stack(np.meshgrid(np.arange(-40, 41), np.arange(-40, 41), np.arange(-1, 4)), -1).reshape(-1, 3)
    ints = box_point_counts(lattice, boxes)
    np.testing.assert_array_equal(ints, box_point_counts(lattice.astype(np.float64), boxes))
    np.testing.assert_array_equal(ints, oracle_inside(lattice.astype(np.float64), boxes).sum(axis=0))
    with pytest.raises(ValueError, match=r"shape \(N, >=3\)"):
        box_point_counts(np.zeros((4, 2)), boxes)
    with pytest.raises(ValueError, match="margin"):
        box_point_counts(np.zeros((4, 3)), boxes, margin=-1.0)


def test_support_counts_unsupported_and_empty_boxes() -> None:
    rng = np.random.default_rng(9)
    boxes = random_boxes(rng, 80, spread=30.0)
    points = points_near(rng, boxes, 300, spread=35.0)  # sparse: many boxes hold 0, 1 or 2 points
    truth = oracle_inside(points, boxes).sum(axis=0)
    support = box_support(points, boxes)
    assert support.min_points == SUPPORT_MIN_POINTS == 3
    assert support.boxes == 80
    assert support.unsupported == int((truth < 3).sum()) and support.empty == int((truth == 0).sum())
    assert 0 < support.empty < support.unsupported < 80  # the case exercises all three kinds
    assert box_support(points, boxes, min_points=1).unsupported == support.empty
    with pytest.raises(ValueError, match="min_points"):
        box_support(points, boxes, min_points=0)
