"""Class-wise greedy non-maximum suppression on the exact BEV IoU of rotated boxes.

Boxes are visited by descending score; a box is kept unless a kept box of the same class overlaps
it with IoU strictly above the threshold. Only pairs whose circumscribed circles touch are
clipped (see rotated_iou.candidate_pairs), so the cost grows with the number of near neighbours,
not with N^2 polygon clippings.
"""

from __future__ import annotations

import numpy as np

from tp_plugin.data.types import Boxes
from tp_plugin.postprocess.rotated_iou import bev_boxes, candidate_pairs, rotated_iou_pairs


def nms_bev(bev: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS of one class: indices of the kept boxes, by descending score.

    Ties in score keep the lower index first (a stable sort), so the result is deterministic.
    """
    bev = np.asarray(bev, dtype=np.float64).reshape(-1, 5)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(bev) != len(scores):
        raise ValueError(f"nms_bev: {len(bev)} boxes but {len(scores)} scores")
    if not 0.0 <= iou_threshold <= 1.0:
        raise ValueError(f"nms_bev: iou_threshold must be in [0, 1], got {iou_threshold}")
    order = np.argsort(-scores, kind="stable")
    ranked = bev[order]
    n = len(ranked)
    ia, ib = candidate_pairs(ranked, ranked)
    later = ia < ib  # each unordered pair once, as (higher-ranked, lower-ranked)
    ia, ib = ia[later], ib[later]
    overlap = rotated_iou_pairs(ranked[ia], ranked[ib]) > iou_threshold
    ia, ib = ia[overlap], ib[overlap]
    # CSR adjacency: for ranked box i, the lower-ranked boxes it would suppress.
    by_src = np.argsort(ia, kind="stable")
    ia, ib = ia[by_src], ib[by_src]
    starts = np.searchsorted(ia, np.arange(n + 1))
    suppressed = np.zeros(n, dtype=bool)
    keep = []
    for i in range(n):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed[ib[starts[i]:starts[i + 1]]] = True
    return order[np.asarray(keep, dtype=np.int64)]


def rotated_nms(
    boxes: Boxes,
    iou_threshold: float = 0.5,
    top_k: int | None = 500,
    pre_top_k: int | None = 4096,
) -> np.ndarray:
    """Class-wise rotated NMS over scored Boxes: indices of the kept boxes, by descending score.

    pre_top_k caps the candidates per class before NMS (the highest scores), top_k caps the total
    number of boxes kept over all classes afterwards. None disables a cap.
    """
    if boxes.score is None:
        raise ValueError("rotated_nms needs scored boxes (Boxes.score is None)")
    for name, cap in (("top_k", top_k), ("pre_top_k", pre_top_k)):
        if cap is not None and cap < 1:
            raise ValueError(f"rotated_nms: {name} must be >= 1 or None, got {cap}")
    bev = bev_boxes(boxes)
    kept = []
    for label in np.unique(boxes.label):
        idx = np.nonzero(boxes.label == label)[0]
        if pre_top_k is not None and len(idx) > pre_top_k:
            idx = idx[np.argsort(-boxes.score[idx], kind="stable")[:pre_top_k]]
        kept.append(idx[nms_bev(bev[idx], boxes.score[idx], iou_threshold)])
    if not kept:
        return np.zeros(0, dtype=np.int64)
    kept_idx = np.concatenate(kept)
    # Merge classes by descending score; ties by index, for a deterministic order.
    kept_idx = kept_idx[np.lexsort((kept_idx, -boxes.score[kept_idx]))]
    if top_k is not None:
        kept_idx = kept_idx[:top_k]
    return kept_idx


def nms_boxes(
    boxes: Boxes,
    iou_threshold: float = 0.5,
    top_k: int | None = 500,
    pre_top_k: int | None = 4096,
) -> Boxes:
    """The Boxes kept by rotated_nms, ordered by descending score."""
    return boxes.select(rotated_nms(boxes, iou_threshold, top_k, pre_top_k))
