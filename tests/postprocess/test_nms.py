"""Rotated NMS against a brute-force greedy NMS on shapely polygon IoU (the oracle)."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon

from tp_plugin.data.types import Boxes
from tp_plugin.postprocess.nms import nms_bev, nms_boxes, rotated_nms
from tp_plugin.postprocess.rotated_iou import bev_boxes, box_corners


def clustered_boxes(rng: np.random.Generator, n: int, classes: int = 3) -> Boxes:
    """Detections in clusters around a few objects: many overlapping duplicates, as a head makes."""
    k = n // 6 + 1
    centres = np.column_stack([rng.uniform(0, 60, k), rng.uniform(-20, 20, k)])
    dims = np.column_stack([rng.uniform(1.0, 5.0, k), rng.uniform(0.6, 2.2, k), np.ones(k)])
    yaws = rng.uniform(-np.pi, np.pi, k)
    pick = rng.integers(0, k, n)
    xy = centres[pick] + rng.normal(0, 0.4, (n, 2))
    size = dims[pick] * rng.uniform(0.85, 1.15, (n, 3))
    yaw = yaws[pick] + rng.normal(0, 0.15, n)
    return Boxes(np.column_stack([xy, np.zeros(n)]), size, yaw, rng.integers(0, classes, n),
                 score=rng.uniform(0, 1, n))


def oracle_nms(boxes: Boxes, iou_threshold: float) -> list[int]:
    """Greedy class-wise NMS on shapely IoU, box by box, then merged by descending score."""
    polys = [Polygon(c) for c in box_corners(bev_boxes(boxes))]
    kept: list[int] = []
    for i in sorted(range(len(boxes)), key=lambda k: (-boxes.score[k], k)):
        overlaps = False
        for j in kept:
            if boxes.label[j] != boxes.label[i]:
                continue
            inter = polys[i].intersection(polys[j]).area
            if inter / (polys[i].area + polys[j].area - inter) > iou_threshold:
                overlaps = True
                break
        if not overlaps:
            kept.append(i)
    return kept


@pytest.mark.parametrize("n", [120, 300])  # the all-pairs path (n <= SMALL_SET) and the grid path
@pytest.mark.parametrize(("seed", "threshold"), [(0, 0.1), (1, 0.3), (2, 0.5), (3, 0.7)])
def test_matches_shapely_oracle(seed: int, threshold: float, n: int) -> None:
    boxes = clustered_boxes(np.random.default_rng(seed), n)
    kept = rotated_nms(boxes, threshold, top_k=None, pre_top_k=None)
    expected = oracle_nms(boxes, threshold)
    assert 5 < len(expected) < n - 5  # suppression actually happens
    assert kept.tolist() == expected


def test_classes_never_suppress_each_other() -> None:
    same = Boxes(np.zeros((3, 3)), np.tile([4.0, 2.0, 1.5], (3, 1)), np.zeros(3), np.array([0, 1, 2]),
                 score=np.array([0.9, 0.8, 0.7]))
    assert rotated_nms(same, 0.1).tolist() == [0, 1, 2]
    one_class = Boxes(same.center, same.size, same.yaw, np.zeros(3, np.int64), score=same.score)
    assert rotated_nms(one_class, 0.1).tolist() == [0]


def test_threshold_is_strict() -> None:
    # Two 2x2 squares shifted by 1 m overlap with IoU exactly 1/3.
    boxes = Boxes(np.array([[0.0, 0, 0], [1.0, 0, 0]]), np.tile([2.0, 2.0, 1.0], (2, 1)), np.zeros(2),
                  np.zeros(2, np.int64), score=np.array([0.9, 0.8]))
    assert rotated_nms(boxes, 1 / 3 + 1e-9).tolist() == [0, 1]
    assert rotated_nms(boxes, 1 / 3 - 1e-9).tolist() == [0]


def test_top_k_and_pre_top_k_caps() -> None:
    boxes = clustered_boxes(np.random.default_rng(5), 400)
    full = rotated_nms(boxes, 0.3, top_k=None, pre_top_k=None)
    assert rotated_nms(boxes, 0.3, top_k=7, pre_top_k=None).tolist() == full[:7].tolist()
    assert np.all(np.diff(boxes.score[full]) <= 0)
    # pre_top_k = NMS over only the best pre_top_k boxes of each class.
    cap = 20
    best = np.concatenate([np.nonzero(boxes.label == c)[0][np.argsort(-boxes.score[boxes.label == c])[:cap]]
                           for c in range(3)])
    subset = boxes.select(best)
    expected = best[oracle_nms(subset, 0.3)]
    assert rotated_nms(boxes, 0.3, top_k=None, pre_top_k=cap).tolist() == expected.tolist()


def test_equal_scores_are_deterministic() -> None:
    boxes = clustered_boxes(np.random.default_rng(6), 120, classes=1)
    boxes.score = np.round(boxes.score, 1)  # many ties
    kept = rotated_nms(boxes, 0.2, top_k=None, pre_top_k=None)
    assert kept.tolist() == oracle_nms(boxes, 0.2)


def test_nms_boxes_and_edge_cases() -> None:
    boxes = clustered_boxes(np.random.default_rng(8), 50)
    out = nms_boxes(boxes, 0.3, top_k=5)
    assert len(out) == 5 and np.all(np.diff(out.score) <= 0)
    empty = Boxes.empty(with_score=True)
    assert rotated_nms(empty).tolist() == [] and len(nms_boxes(empty)) == 0
    assert nms_bev(np.zeros((0, 5)), np.zeros(0), 0.5).tolist() == []
    with pytest.raises(ValueError, match="scored boxes"):
        rotated_nms(Boxes.empty())
    with pytest.raises(ValueError, match="top_k"):
        rotated_nms(boxes, top_k=0)
    with pytest.raises(ValueError, match="iou_threshold"):
        rotated_nms(boxes, iou_threshold=1.5)
