"""The fast NMS (grid pairs, bounds, blocks) equals the plain greedy over all pairs, and shapely's.

Sets of several hundred boxes per class, so the grid search and several blocks of ranks are used.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from shapely.geometry import Polygon

from tp_plugin.data.types import Boxes
from tp_plugin.postprocess import nms
from tp_plugin.postprocess.nms import nms_bev, rotated_nms
from tp_plugin.postprocess.rotated_iou import box_corners, rotated_iou_pairs

THRESHOLDS = (0.0, 0.05, 0.2, 1 / 3, 0.7, 1.0)


def detections(rng: np.random.Generator, n: int, objects: int, spread: float) -> tuple[np.ndarray, np.ndarray]:
    """(n, 5) BEV boxes in blobs of jittered copies around objects, and uniform scores."""
    centres = rng.uniform(-spread, spread, (objects, 2))
    dims = np.column_stack([rng.uniform(0.5, 5.0, objects), rng.uniform(0.4, 2.2, objects)])
    yaw = rng.uniform(-np.pi, np.pi, objects)
    pick = rng.integers(0, objects, n)
    bev = np.column_stack([centres[pick] + rng.normal(0, 0.5, (n, 2)),
                           dims[pick] * rng.uniform(0.85, 1.15, (n, 2)), yaw[pick] + rng.normal(0, 0.2, n)])
    return bev, rng.uniform(0, 1, n)


@cache
def box_set(kind: str) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(len(kind))
    if kind == "blobs":
        return detections(rng, 700, 90, 40.0)
    if kind == "ties_and_duplicates":
        bev, score = detections(rng, 600, 60, 30.0)
        bev[300:] = bev[:300]  # exact copies
        return bev, np.round(score, 1)  # many equal scores
    if kind == "aligned_lattice":  # 2 x 2 squares 1 m apart: IoU exactly 1/3 with each neighbour
        ii, jj = np.meshgrid(np.arange(25), np.arange(25), indexing="ij")
        bev = np.column_stack([ii.ravel() * 1.0, jj.ravel() * 3.0, np.full(625, 2.0), np.full(625, 2.0),
                               np.zeros(625)])
        return bev, np.round(rng.uniform(0, 1, 625), 2)
    if kind == "degenerate":
        bev, score = detections(rng, 600, 50, 30.0)
        bev[::9, 2:4] = 0.0  # zero-size boxes
        bev[1::9, 3] = 0.0  # zero-width boxes
        bev[2::9, 4] = np.round(bev[2::9, 4])  # some shared headings
        bev[3::9, 2:4] = 1e-3  # tiny ones
        return bev, score
    raise KeyError(kind)


@cache
def plain_iou(kind: str) -> np.ndarray:
    """IoU of every pair (i, j), i before j in the greedy order, without any pruning."""
    bev, score = box_set(kind)
    ranked = bev[np.argsort(-score, kind="stable")]
    ia, ib = np.triu_indices(len(ranked), k=1)
    iou = np.zeros((len(ranked), len(ranked)))
    iou[ia, ib] = rotated_iou_pairs(ranked[ia], ranked[ib])
    return iou


def plain_greedy(kind: str, threshold: float) -> np.ndarray:
    bev, score = box_set(kind)
    order = np.argsort(-score, kind="stable")
    over = plain_iou(kind) > threshold
    suppressed = np.zeros(len(bev), bool)
    keep = []
    for i in range(len(bev)):
        if not suppressed[i]:
            keep.append(i)
            suppressed |= over[i]
    return order[keep]


@pytest.mark.parametrize("kind", ["blobs", "ties_and_duplicates", "aligned_lattice", "degenerate"])
@pytest.mark.parametrize("threshold", THRESHOLDS)
def test_equals_the_plain_greedy(kind: str, threshold: float) -> None:
    bev, score = box_set(kind)
    kept = nms_bev(bev, score, threshold)
    assert kept.tolist() == plain_greedy(kind, threshold).tolist()


@pytest.mark.parametrize("block", [1, 7, 128, 256, 10_000])
def test_block_size_does_not_change_the_result(block: int, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(nms, "_BLOCK", block)
    for kind in ("blobs", "aligned_lattice"):
        bev, score = box_set(kind)
        assert nms_bev(bev, score, 0.2).tolist() == plain_greedy(kind, 0.2).tolist()


@pytest.mark.parametrize("kind", ["blobs", "ties_and_duplicates", "degenerate"])
def test_grid_without_packed_keys_gives_the_same_result(kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The near() path for grids whose (key, index) cannot be packed in int64 (filter after the gather)."""
    init = nms.BoxGrid.__init__

    def unpacked(self: nms.BoxGrid, *args: object, **kwargs: object) -> None:
        init(self, *args, **kwargs)  # type: ignore[arg-type]
        self._composite = None

    monkeypatch.setattr(nms.BoxGrid, "__init__", unpacked)
    bev, score = box_set(kind)
    assert nms_bev(bev, score, 0.2).tolist() == plain_greedy(kind, 0.2).tolist()


def test_threshold_ties_on_the_lattice_are_strict() -> None:
    bev, score = box_set("aligned_lattice")
    above, below = nms_bev(bev, score, 1 / 3 + 1e-9), nms_bev(bev, score, 1 / 3 - 1e-9)
    assert len(above) == len(bev)  # IoU 1/3 is not above 1/3 + 1e-9: nothing suppressed
    assert 0 < len(below) < len(bev) / 2


def test_large_multiclass_set_matches_shapely() -> None:
    rng = np.random.default_rng(11)
    bev, score = detections(rng, 1500, 150, 50.0)
    label = rng.integers(0, 2, len(bev))
    boxes = Boxes(np.column_stack([bev[:, :2], np.zeros(len(bev))]),
                  np.column_stack([bev[:, 2:4], np.ones(len(bev))]), bev[:, 4], label, score=score)
    polys = [Polygon(c) for c in box_corners(bev)]
    expected: list[int] = []
    for i in sorted(range(len(bev)), key=lambda k: (-score[k], k)):
        near = [j for j in expected if label[j] == label[i]
                and abs(bev[j, 0] - bev[i, 0]) < 8 and abs(bev[j, 1] - bev[i, 1]) < 8]
        if all((inter := polys[i].intersection(polys[j]).area) / (polys[i].area + polys[j].area - inter) <= 0.2
               for j in near):
            expected.append(i)
    kept = rotated_nms(boxes, 0.2, top_k=None, pre_top_k=None)
    assert 100 < len(expected) < 1400
    assert kept.tolist() == expected


@pytest.mark.parametrize("kind", ["blobs", "ties_and_duplicates", "aligned_lattice", "degenerate"])
@pytest.mark.parametrize("threshold", THRESHOLDS)
def test_all_pairs_path_equals_the_plain_greedy(kind: str, threshold: float) -> None:
    """nms_all_pairs (rotated_nms's path for small sets) on one class gives the plain greedy's result."""
    bev, score = box_set(kind)
    kept = nms.nms_all_pairs(bev, score, np.zeros(len(bev), np.int64), threshold)
    assert kept.tolist() == plain_greedy(kind, threshold).tolist()


@pytest.mark.parametrize("kind", ["blobs", "ties_and_duplicates", "degenerate"])
def test_small_sets_take_the_all_pairs_path_with_the_same_result(kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """rotated_nms on 3 classes: the all-pairs path (up to SMALL_SET boxes) and the per-class grid path agree."""
    rng = np.random.default_rng(5)
    bev, score = box_set(kind)
    bev, score = bev[:nms.SMALL_SET], score[:nms.SMALL_SET]
    boxes = Boxes(np.column_stack([bev[:, :2], np.zeros(len(bev))]), np.column_stack([bev[:, 2:4], np.ones(len(bev))]),
                  bev[:, 4], rng.integers(0, 3, len(bev)), score=score)
    calls: list[int] = []
    monkeypatch.setattr(nms, "nms_bev", lambda *a: calls.append(1) or nms_bev(*a))
    small = rotated_nms(boxes, 0.2, top_k=None, pre_top_k=None)
    assert calls == []  # the grid path was not taken
    monkeypatch.setattr(nms, "SMALL_SET", 0)
    grid = rotated_nms(boxes, 0.2, top_k=None, pre_top_k=None)
    assert len(calls) == 3 and small.tolist() == grid.tolist()
    assert 20 < len(small) < len(bev) - 20
    assert rotated_nms(boxes, 0.2, top_k=7, pre_top_k=None).tolist() == small[:7].tolist()


def test_all_pairs_path_clips_only_the_pairs_the_greedy_reads(monkeypatch: pytest.MonkeyPatch) -> None:
    """Open pairs whose source the greedy suppresses are not clipped (on these blobs 84 of 147 open pairs are;
    15% on a trained model's frames), and the result is still the plain greedy's."""
    from tp_plugin.postprocess.rotated_iou import iou_bounds

    bev, score = box_set("blobs")
    bev, score = bev[:nms.SMALL_SET], score[:nms.SMALL_SET]
    clipped: list[int] = []

    def counting(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        clipped.append(len(a))
        return rotated_iou_pairs(a, b)

    monkeypatch.setattr(nms, "rotated_iou_pairs", counting)
    kept = nms.nms_all_pairs(bev, score, np.zeros(len(bev), np.int64), 0.2)
    ranked = bev[np.argsort(-score, kind="stable")]
    src, dst = np.triu_indices(len(ranked), k=1)
    lower, upper = iou_bounds(ranked[src], ranked[dst])
    open_pairs = int(((lower <= 0.2 + 1e-5) & (upper > 0.2 - 1e-5)).sum())
    assert 0 < sum(clipped) < 0.75 * open_pairs, (sum(clipped), open_pairs)
    iou = np.zeros((len(bev), len(bev)))
    i, j = np.triu_indices(len(bev), k=1)
    iou[i, j] = iou[j, i] = rotated_iou_pairs(bev[i], bev[j])
    expected: list[int] = []
    for k in np.argsort(-score, kind="stable").tolist():
        if all(iou[k, m] <= 0.2 for m in expected):
            expected.append(k)
    assert kept.tolist() == expected
