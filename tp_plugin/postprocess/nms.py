"""Class-wise greedy non-maximum suppression on the exact BEV IoU of rotated boxes.

Boxes are visited by descending score; a box is kept unless a kept box of the same class overlaps
it with IoU strictly above the threshold. The result equals that plain greedy over all pairs with
rotated_iou_pairs, computed with far fewer clippings:

- only boxes whose circumscribed circles touch are paired (rotated_iou.BoxGrid, a uniform grid);
- a pair is only formed where the greedy needs it: from a box still alive to a later box still
  alive (BoxGrid.near with later_alive reads only the later boxes of each cell and drops the
  suppressed ones before the circle test). Boxes are resolved in blocks of consecutive ranks
  with one vectorised step per block: the pairs inside the block and those from the previous
  block's kept boxes to later boxes, so the many duplicates that an early box suppresses never
  look for their own neighbours;
- a pair is only clipped where its cheap iou_bounds leave the threshold between them.

A frame's boxes at a display threshold are few (tens to a few hundred cells over all classes), where the
grid and the per-class calls cost more than the pairs: up to `SMALL_SET` boxes, `rotated_nms` tests every
same-class pair with the same circle test and bounds in one vectorised step for all classes at once, then runs
the greedy over the overlapping pairs. Both paths give the plain greedy's result (tests/postprocess).
"""

from __future__ import annotations

import numpy as np

from tp_plugin.data.types import Boxes
from tp_plugin.postprocess.rotated_iou import BoxGrid, bev_boxes, circle_radius, iou_bounds, rotated_iou_pairs, touching

_BLOCK = 128  # ranks resolved together: fewer numpy calls vs pairs from boxes the block suppresses
# A pair is decided by its bounds only when they clear the threshold by this much: far above the
# rounding of the bounds and the error of the clipping (< 1e-9 against shapely, tests/postprocess),
# so the decision is the one the clipped IoU would give.
_BOUND_MARGIN = 1e-5
SMALL_SET = 256  # rotated_nms: up to this many boxes in all, every same-class pair in one step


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
    grid = BoxGrid(ranked)
    suppressed = np.zeros(n, dtype=bool)
    kept = np.zeros(n, dtype=bool)
    s_prev = d_prev = np.zeros(0, np.int64)  # the previous block's pairs to later blocks
    for lo in range(0, n, _BLOCK):
        hi = min(n, lo + _BLOCK)
        outer = kept[s_prev] & ~suppressed[d_prev]
        # Pairs to later boxes still alive, grouped by s, ascending.
        s, d = grid.near(lo + np.flatnonzero(~suppressed[lo:hi]), later_alive=~suppressed)
        inner = d < hi
        s_all = np.concatenate([s_prev[outer], s[inner]])
        d_all = np.concatenate([d_prev[outer], d[inner]])
        if len(s_all):
            over = _overlaps(ranked[s_all], ranked[d_all], iou_threshold)
            n_outer = int(outer.sum())
            suppressed[d_all[:n_outer][over[:n_outer]]] = True
            _greedy_block(suppressed, s_all[n_outer:][over[n_outer:]], d_all[n_outer:][over[n_outer:]])
        kept[lo:hi] = ~suppressed[lo:hi]
        s_prev, d_prev = s[~inner], d[~inner]
    return order[np.nonzero(kept)[0]]


def nms_all_pairs(bev: np.ndarray, scores: np.ndarray, labels: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Class-wise greedy NMS over every same-class pair at once: kept indices by descending score (ties: lower
    index first), the order rotated_nms merges its classes in. For small sets; memory grows as len(bev) ** 2."""
    bev = np.asarray(bev, dtype=np.float64).reshape(-1, 5)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    labels = np.asarray(labels).reshape(-1)
    if not len(bev) == len(scores) == len(labels):
        raise ValueError(f"nms_all_pairs: {len(bev)} boxes, {len(scores)} scores and {len(labels)} labels")
    if not 0.0 <= iou_threshold <= 1.0:
        raise ValueError(f"nms_all_pairs: iou_threshold must be in [0, 1], got {iou_threshold}")
    order = np.argsort(-scores, kind="stable")
    ranked, ranked_label = bev[order], labels[order]
    # Every pair at once as (N, N) maps, then the upper triangle: pairs grouped by ascending src, as
    # _greedy_block needs (cheaper than gathering the N (N - 1) / 2 pairs' values first)
    x, y, radius = ranked[:, 0], ranked[:, 1], circle_radius(ranked)
    near = ranked_label[:, None] == ranked_label[None, :]
    near &= touching(x[:, None], y[:, None], radius[:, None], x[None, :], y[None, :], radius[None, :])
    src, dst = np.nonzero(np.triu(near, k=1))
    suppressed = np.zeros(len(ranked), dtype=bool)
    if len(src):
        _greedy_clipping_where_read(suppressed, src, dst, ranked[src], ranked[dst], iou_threshold)
    return order[~suppressed]


def _greedy_clipping_where_read(suppressed: np.ndarray, src: np.ndarray, dst: np.ndarray, a: np.ndarray,
                                b: np.ndarray, iou_threshold: float) -> None:
    """The greedy over the pairs (src < dst, grouped by ascending src) with boxes a, b, clipping only the pairs
    whose bounds leave the threshold open *and* whose source the greedy keeps: a suppressed box's pairs are never
    read (85% of the open pairs of a trained model's frame at the display threshold).

    An open pair counts as overlapping until it is clipped; the greedy runs again after each round of clipping,
    until every open pair of a kept source is exact. The last run then reads exact values only, box by box in rank
    order (a box's fate depends only on the pairs of the kept boxes before it), so it is the plain greedy's."""
    over, unknown = _bounded(a, b, iou_threshold)
    over |= unknown
    while True:
        suppressed[:] = False
        _greedy_block(suppressed, src[over], dst[over])
        read = unknown & ~suppressed[src]
        if not read.any():
            return
        over[read] = rotated_iou_pairs(a[read], b[read]) > iou_threshold
        unknown[read] = False


def _bounded(a: np.ndarray, b: np.ndarray, iou_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """What iou_bounds decide: the pairs surely over the threshold, and those the bounds leave open."""
    lower, upper = iou_bounds(a, b)
    over = lower > iou_threshold + _BOUND_MARGIN
    return over, ~over & (upper > iou_threshold - _BOUND_MARGIN)


def _overlaps(a: np.ndarray, b: np.ndarray, iou_threshold: float) -> np.ndarray:
    """rotated_iou_pairs(a, b) > iou_threshold, clipping only the pairs the bounds leave open."""
    over, open_ = _bounded(a, b, iou_threshold)
    if open_.any():
        over[open_] = rotated_iou_pairs(a[open_], b[open_]) > iou_threshold
    return over


def _greedy_block(suppressed: np.ndarray, src: np.ndarray, dst: np.ndarray) -> None:
    """The greedy inside one block over its overlapping pairs (src < dst, grouped by ascending src).

    A source suppressed by an earlier one in the block suppresses nothing.
    """
    if len(src) == 0:
        return
    heads = np.flatnonzero(np.r_[True, src[1:] != src[:-1]])
    for i, a, b in zip(src[heads].tolist(), heads.tolist(), [*heads[1:].tolist(), len(src)], strict=True):
        if not suppressed[i]:
            suppressed[dst[a:b]] = True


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
    if len(bev) <= SMALL_SET and (pre_top_k is None or len(bev) <= pre_top_k):
        kept_idx = nms_all_pairs(bev, boxes.score, boxes.label, iou_threshold)
        return kept_idx if top_k is None else kept_idx[:top_k]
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
