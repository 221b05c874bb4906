"""The grid pair search against the all-against-all circle test, and iou_bounds against shapely."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon

from tp_plugin.postprocess.rotated_iou import (
    BoxGrid,
    box_corners,
    candidate_pairs,
    candidate_pairs_within,
    iou_bounds,
    rotated_iou_pairs,
)


def scattered(rng: np.random.Generator, n: int, spread: float, centre: float = 0.0) -> np.ndarray:
    return np.column_stack([
        centre + rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n),
        rng.uniform(0.1, 6.0, n), rng.uniform(0.1, 3.0, n), rng.uniform(-np.pi, np.pi, n),
    ])


def brute_pairs(a: np.ndarray, b: np.ndarray) -> set[tuple[int, int]]:
    """The definition: circumscribed circles (radius half the diagonal) touch, with a 1e-9 slack."""
    ra = 0.5 * np.hypot(a[:, 2], a[:, 3])
    rb = 0.5 * np.hypot(b[:, 2], b[:, 3])
    dx = a[:, None, 0] - b[None, :, 0]
    dy = a[:, None, 1] - b[None, :, 1]
    reach = ra[:, None] + rb[None, :] + 1e-9
    return set(zip(*(x.tolist() for x in np.nonzero(dx * dx + dy * dy <= reach * reach)), strict=True))


def case(name: str) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(CASES.index(name))
    if name == "small":
        return scattered(rng, 40, 10.0), scattered(rng, 30, 10.0)
    if name == "spread":  # many cells
        return scattered(rng, 1500, 60.0, 50.0), scattered(rng, 1200, 60.0, 50.0)
    if name == "crowded":  # a few cells: nearly every pair touches
        return scattered(rng, 400, 2.0), scattered(rng, 300, 2.0)
    if name == "one_huge":  # one box makes the cells wide
        a, b = scattered(rng, 800, 60.0), scattered(rng, 800, 60.0)
        a[3, 2:4] = [90.0, 40.0]
        return a, b
    if name == "duplicates_and_zero_size":
        a = scattered(rng, 700, 40.0, -20.0)
        a[350:] = a[:350]
        a[::7, 2:4] = 0.0
        return a, a[::-1].copy()
    if name == "far_apart":  # cells would overflow int64 keys: one cell
        a, b = scattered(rng, 300, 30.0), scattered(rng, 300, 30.0)
        a[:5, 0] += 1e12
        b[:3, 0] += 1e12
        return a, b
    if name == "nan_centre":  # one cell; a NaN touches nothing
        a, b = scattered(rng, 300, 30.0), scattered(rng, 300, 30.0)
        a[5, 0] = np.nan
        b[7, 1] = np.nan
        return a, b
    if name == "infinite_size":  # one cell; an infinite box touches every finite one
        a, b = scattered(rng, 300, 30.0), scattered(rng, 300, 30.0)
        b[2, 2] = np.inf
        return a, b
    raise KeyError(name)


CASES = ["small", "spread", "crowded", "one_huge", "duplicates_and_zero_size", "far_apart", "nan_centre",
         "infinite_size"]


@pytest.mark.parametrize("name", CASES)
def test_candidate_pairs_equal_the_definition(name: str) -> None:
    a, b = case(name)
    ia, ib = candidate_pairs(a, b)
    assert set(zip(ia.tolist(), ib.tolist(), strict=True)) == brute_pairs(a, b)
    assert len(set(zip(ia.tolist(), ib.tolist(), strict=True))) == len(ia)  # no pair twice
    assert np.all(np.diff(ia * len(b) + ib) > 0)  # sorted by i, then j
    assert ia.dtype == np.int64 and ib.dtype == np.int64


@pytest.mark.parametrize("name", CASES)
def test_pairs_within_equal_the_definition(name: str) -> None:
    boxes = np.concatenate(case(name))
    ia, ib = candidate_pairs_within(boxes)
    expected = {(i, j) for i, j in brute_pairs(boxes, boxes) if i < j}
    assert set(zip(ia.tolist(), ib.tolist(), strict=True)) == expected
    assert len(ia) == len(expected) and np.all(np.diff(ia * len(boxes) + ib) > 0)


@pytest.mark.parametrize("name", ["spread", "one_huge", "nan_centre"])
def test_grid_queries_of_some_rows_in_any_order(name: str) -> None:
    a, b = case(name)
    rows = np.random.default_rng(1).permutation(len(a))[: len(a) // 3]
    q, j = BoxGrid(b, queries=a).near(rows)
    assert set(zip(q.tolist(), j.tolist(), strict=True)) == {p for p in brute_pairs(a, b) if p[0] in set(rows)}
    first = {r: k for k, r in enumerate(rows.tolist())}
    assert np.all(np.diff([first[r] for r in q.tolist()]) >= 0)  # grouped by query, in the order asked


@pytest.mark.parametrize("composite", [True, False])
@pytest.mark.parametrize("name", CASES)
def test_grid_later_alive_pairs_equal_the_definition(name: str, composite: bool) -> None:
    """near(rows, later_alive): the touching pairs (q, j) with j > q and later_alive[j], nothing else."""
    boxes = np.concatenate(case(name))
    rng = np.random.default_rng(2)
    alive = rng.uniform(size=len(boxes)) < 0.6
    rows = np.sort(rng.permutation(len(boxes))[: len(boxes) // 2])
    grid = BoxGrid(boxes)
    if not composite:  # the path for keys too large to pack with the index
        grid._composite = None
    q, j = grid.near(rows, later_alive=alive)
    wanted = set(rows.tolist())
    expected = {(a, b) for a, b in brute_pairs(boxes, boxes) if a in wanted and b > a and alive[b]}
    assert set(zip(q.tolist(), j.tolist(), strict=True)) == expected and len(q) == len(expected)
    assert np.all(np.diff(q) >= 0)  # grouped by query, ascending like rows


def test_grid_uses_many_cells_or_one() -> None:
    a, b = case("spread")
    assert BoxGrid(b, queries=a).span > 10  # many cells
    assert BoxGrid(*case("nan_centre")).span == 3  # one cell


def test_empty_inputs() -> None:
    empty, some = np.zeros((0, 5)), scattered(np.random.default_rng(0), 5, 3.0)
    for ia, ib in (candidate_pairs(empty, some), candidate_pairs(some, empty), candidate_pairs_within(empty),
                   candidate_pairs_within(some[:1])):
        assert ia.tolist() == [] and ib.tolist() == []


def shapely_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = []
    for pa, pb in zip(box_corners(a), box_corners(b), strict=True):
        ga, gb = Polygon(pa), Polygon(pb)
        inter = ga.intersection(gb).area
        union = ga.area + gb.area - inter
        out.append(inter / union if union > 0 else 0.0)
    return np.array(out)


def near_pairs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Random pairs, duplicates of one box (jittered), nested, crossing and barely touching ones."""
    a = scattered(rng, n, 3.0)
    b = scattered(rng, n, 3.0)
    kind = np.arange(n) % 5
    dup = kind == 1
    b[dup] = a[dup] + rng.normal(0, 1, (dup.sum(), 5)) * [0.2, 0.2, 0.1, 0.05, 0.1]
    b[dup, 2:4] = np.abs(b[dup, 2:4])
    nest = kind == 2
    b[nest] = a[nest]
    b[nest, 2:4] *= rng.uniform(0.2, 0.9, (nest.sum(), 1))
    b[nest, 4] += rng.uniform(-0.3, 0.3, nest.sum())
    cross = kind == 3
    b[cross, :2] = a[cross, :2]
    b[cross, 4] = a[cross, 4] + np.pi / 2
    touch = kind == 4
    b[touch] = a[touch]
    b[touch, 0] += a[touch, 2] * rng.uniform(0.9, 1.1, touch.sum())
    b[touch, 4] = a[touch, 4] + rng.choice([0.0, np.pi], touch.sum())
    return a, b


@pytest.mark.parametrize("seed", [0, 1])
def test_bounds_enclose_the_shapely_iou(seed: int) -> None:
    a, b = near_pairs(np.random.default_rng(seed), 3000)
    lower, upper = iou_bounds(a, b)
    ref = shapely_iou(a, b)
    assert np.all(lower <= ref + 1e-12) and np.all(ref <= upper + 1e-12)
    assert np.all((lower >= 0) & (upper <= 1 + 1e-12))
    ours = rotated_iou_pairs(a, b)
    assert np.all(lower <= ours + 1e-12) and np.all(ours <= upper + 1e-12)
    # Useful: most pairs are decided at a typical NMS threshold without clipping.
    assert ((upper < 0.2) | (lower > 0.2)).mean() > 0.7


def test_bounds_are_tight_for_aligned_boxes_and_zero_when_apart() -> None:
    rng = np.random.default_rng(3)
    a = scattered(rng, 500, 2.0)
    b = scattered(rng, 500, 2.0)
    b[:, 4] = a[:, 4] + rng.choice([0.0, np.pi], 500)  # the same axes (a heading or its reverse)
    lower, upper = iou_bounds(a, b)
    ref = shapely_iou(a, b)
    assert (ref > 0).mean() > 0.5
    np.testing.assert_allclose(upper, ref, atol=1e-12)  # aligned rectangles: the overlap is a rectangle
    np.testing.assert_allclose(lower, ref, atol=1e-6)
    far = a.copy()
    far[:, 0] += 20.0
    lower, upper = iou_bounds(a, far)
    assert np.all(upper == 0.0) and np.all(lower == 0.0)
    flat = np.array([[0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0, 0.3]])
    lower, upper = iou_bounds(flat, flat)
    assert np.all(lower == 0.0) and np.all(upper == 0.0)
