"""nuScenes-style greedy matching on BEV centre distance, and the AP / TP-error curves built from it.

This follows the nuScenes detection protocol as the ZOD devkit runs it (zod.eval.detection):
predictions of one class, by descending score (equal scores: the later one first), each take the
closest not-yet-matched ground truth of that class in the same frame; a match needs a centre
distance strictly below the threshold. Precision is interpolated at 101 recall points; the TP
errors are cumulative means resampled on the same confidence axis. On top of the devkit, ground
truth may be marked *ignore*: ignore boxes are never positives, and a prediction left unmatched
that lies within the threshold of an ignore box of its class (or inside its footprint) is dropped,
counting neither as true nor as false positive.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields, replace
from typing import TypeVar

import numpy as np

N_RECALL_POINTS = 101


_Boxes = TypeVar("_Boxes", bound="ClassBoxes")


@dataclass(frozen=True)
class ClassBoxes:
    """Flat boxes of one class over all frames; frame is an integer frame index.

    Ground truth is a `GtClassBoxes` (with ignore flags), predictions a `PredClassBoxes` (with scores).
    """

    frame: np.ndarray  # (N,) int64
    center: np.ndarray  # (N, 3)
    size: np.ndarray  # (N, 3)
    yaw: np.ndarray  # (N,)

    def __len__(self) -> int:
        return len(self.frame)

    def subset(self: _Boxes, mask: np.ndarray) -> _Boxes:
        """The boxes picked by a boolean mask or an index array (every per-box array is indexed)."""
        return replace(self, **{f.name: getattr(self, f.name)[mask] for f in fields(self)})


@dataclass(frozen=True)
class GtClassBoxes(ClassBoxes):
    ignore: np.ndarray  # (N,) bool


@dataclass(frozen=True)
class PredClassBoxes(ClassBoxes):
    score: np.ndarray  # (N,)


@dataclass(frozen=True)
class Curves:
    """101-point curves of one class at one distance threshold (nuScenes DetectionMetricData)."""

    recall: np.ndarray
    precision: np.ndarray
    confidence: np.ndarray
    trans_err: np.ndarray
    scale_err: np.ndarray
    orient_err: np.ndarray

    @classmethod
    def no_predictions(cls) -> Curves:
        zeros, ones = np.zeros(N_RECALL_POINTS), np.ones(N_RECALL_POINTS)
        return cls(np.linspace(0, 1, N_RECALL_POINTS), zeros, zeros, ones, ones, ones)

    @property
    def max_recall_index(self) -> int:
        nonzero = np.nonzero(self.confidence)[0]
        return int(nonzero[-1]) if len(nonzero) else 0


def ranking(scores: np.ndarray) -> np.ndarray:
    """Indices by descending score; equal scores put the higher index first (as the devkit does)."""
    idx = np.arange(len(scores))
    return np.lexsort((-idx, -scores))


def angle_diff(a: np.ndarray, b: np.ndarray, period: float = 2 * np.pi) -> np.ndarray:
    """Smallest signed difference a - b, in (-pi, pi]."""
    diff = np.mod(a - b + period / 2, period) - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def aligned_iou(size_a: np.ndarray, size_b: np.ndarray) -> np.ndarray:
    """3D IoU of boxes with equal centre and heading: the ASE's similarity, (N, 3) x (N, 3) -> (N,)."""
    inter = np.prod(np.minimum(size_a, size_b), axis=1)
    union = np.prod(size_a, axis=1) + np.prod(size_b, axis=1) - inter
    return inter / union


def accumulate(gt: GtClassBoxes, pred: PredClassBoxes, dist_th: float) -> Curves:
    """Match one class at one distance threshold and build its 101-point curves."""
    return accumulate_thresholds(gt, pred, (dist_th,))[0]


def accumulate_thresholds(gt: GtClassBoxes, pred: PredClassBoxes, dist_ths: tuple[float, ...]) -> list[Curves]:
    """accumulate() at several thresholds, sharing one vectorised matching pass."""
    npos = int((~gt.ignore).sum())
    if npos == 0:
        return [Curves.no_predictions() for _ in dist_ths]
    order = ranking(pred.score)
    matched = _greedy_match(gt, pred, order, dist_ths)
    ignore_dist, in_ignore = _ignore_proximity(gt, pred)
    curves = []
    for t, th in enumerate(dist_ths):
        dropped = (matched[t] < 0) & ((ignore_dist < th) | in_ignore)
        curves.append(_curves(gt, pred, order[~dropped[order]], matched[t], npos))
    return curves


def match_outcomes(gt: GtClassBoxes, pred: PredClassBoxes, dist_th: float) -> tuple[np.ndarray, np.ndarray]:
    """Per prediction, as the AP curves see it at one threshold: (true positive, dropped).

    Dropped predictions are the unmatched ones near an ignore box of their class (module docstring):
    neither true nor false positives. Both arrays are (P,) bool in the predictions' own order.
    """
    if len(pred) == 0:
        return np.zeros(0, dtype=bool), np.zeros(0, dtype=bool)
    if not (~gt.ignore).any():
        matched = np.full(len(pred), -1, dtype=np.int64)
    else:
        matched = _greedy_match(gt, pred, ranking(pred.score), (dist_th,))[0]
    ignore_dist, in_ignore = _ignore_proximity(gt, pred)
    is_tp = matched >= 0
    return is_tp, ~is_tp & ((ignore_dist < dist_th) | in_ignore)


def _curves(gt: GtClassBoxes, pred: PredClassBoxes, order: np.ndarray, matched: np.ndarray, npos: int) -> Curves:
    """The nuScenes curves from the kept predictions (by rank) and their matched GT (-1: none)."""
    gt_idx = matched[order]
    is_tp = gt_idx >= 0
    if not is_tp.any():
        return Curves.no_predictions()
    conf = pred.score[order]
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    rec_interp = np.linspace(0, 1, N_RECALL_POINTS)
    prec = np.interp(rec_interp, rec, prec, right=0)
    conf_interp = np.interp(rec_interp, rec, conf, right=0)

    p_idx, g_idx = order[is_tp], gt_idx[is_tp]
    d = pred.center[p_idx, :2] - gt.center[g_idx, :2]
    errors = {
        "trans": np.sqrt(np.sum(d * d, axis=1)),
        "scale": 1.0 - aligned_iou(gt.size[g_idx], pred.size[p_idx]),
        "orient": np.abs(angle_diff(gt.yaw[g_idx], pred.yaw[p_idx])),
    }
    match_conf = conf[is_tp]
    resampled = {
        name: np.interp(conf_interp[::-1], match_conf[::-1], _cummean(err)[::-1])[::-1]
        for name, err in errors.items()
    }
    return Curves(rec_interp, prec, conf_interp, resampled["trans"], resampled["scale"], resampled["orient"])


def average_precision(curves: Curves, min_recall: float = 0.1, min_precision: float = 0.1) -> float:
    """Mean precision above min_recall, with precision below min_precision clipped and renormalised."""
    if not 0.0 <= min_precision < 1.0 or not 0.0 <= min_recall <= 1.0:
        raise ValueError(f"need 0 <= min_precision < 1 and 0 <= min_recall <= 1, got {min_precision}, {min_recall}")
    prec = curves.precision[round(100 * min_recall) + 1:] - min_precision
    prec[prec < 0] = 0.0
    return float(np.mean(prec)) / (1.0 - min_precision)


def tp_error(curves: Curves, name: str, min_recall: float = 0.1) -> float:
    """Mean of a TP error ('trans', 'scale' or 'orient') from min_recall up to the maximum recall.

    1.0 when the maximum recall does not exceed min_recall.
    """
    first = round(100 * min_recall) + 1
    last = curves.max_recall_index
    if last < first:
        return 1.0
    return float(np.mean(getattr(curves, f"{name}_err")[first:last + 1]))


def _cummean(x: np.ndarray) -> np.ndarray:
    counts = np.arange(1, len(x) + 1, dtype=float)
    return np.cumsum(x.astype(float)) / counts


def _greedy_match(gt: GtClassBoxes, pred: PredClassBoxes, order: np.ndarray,
                  dist_ths: tuple[float, ...]) -> np.ndarray:
    """(T, P): per threshold and prediction, the index of its matched care GT, -1 if none.

    Greedy matching is sequential only within a frame, so frames are batched: step r matches the
    r-th ranked prediction of every frame in a block at once, for all thresholds together.
    """
    matched = np.full((len(dist_ths), len(pred)), -1, dtype=np.int64)
    care_idx = np.nonzero(~gt.ignore)[0]
    gt_groups = _group(gt.frame[care_idx])
    rank = np.empty(len(pred), dtype=np.int64)
    rank[order] = np.arange(len(pred))
    work = [(p[np.argsort(rank[p])], care_idx[gt_groups[f]])
            for f, p in _group(pred.frame).items() if f in gt_groups]
    work.sort(key=lambda item: -len(item[0]))
    ths = np.asarray(dist_ths, dtype=np.float64)[:, None]
    for block in _blocks(work):
        p_pad = _pad([p for p, _ in block])
        g_pad = _pad([g for _, g in block])
        pc, gc = pred.center[np.maximum(p_pad, 0), :2], gt.center[np.maximum(g_pad, 0), :2]
        dx = pc[:, :, None, 0] - gc[:, None, :, 0]
        dy = pc[:, :, None, 1] - gc[:, None, :, 1]
        dist = np.sqrt(dx * dx + dy * dy)
        dist[(p_pad < 0)[:, :, None] | (g_pad < 0)[:, None, :]] = np.inf
        taken = np.zeros((len(ths), len(block), g_pad.shape[1]), dtype=bool)
        for r in range(p_pad.shape[1]):
            d = np.where(taken, np.inf, dist[None, :, r, :])  # (T, frames, G)
            j = np.argmin(d, axis=2)  # first minimum: the earliest GT, as the devkit
            hit_t, hit_f = np.nonzero(np.take_along_axis(d, j[..., None], axis=2)[..., 0] < ths)
            hit_j = j[hit_t, hit_f]
            taken[hit_t, hit_f, hit_j] = True
            matched[hit_t, p_pad[hit_f, r]] = g_pad[hit_f, hit_j]
    return matched


def _blocks(work: list[tuple[np.ndarray, np.ndarray]],
            budget: int = 1 << 21) -> Iterator[list[tuple[np.ndarray, np.ndarray]]]:
    """Consecutive frames (sorted by prediction count) whose padded P x G grids fit the budget."""
    block: list[tuple[np.ndarray, np.ndarray]] = []
    p_max = g_max = 0
    for item in work:
        p_new, g_new = max(p_max, len(item[0])), max(g_max, len(item[1]))
        if block and (len(block) + 1) * p_new * g_new > budget:
            yield block
            block, p_new, g_new = [], len(item[0]), len(item[1])
        block.append(item)
        p_max, g_max = p_new, g_new
    if block:
        yield block


def _pad(rows: list[np.ndarray]) -> np.ndarray:
    out = np.full((len(rows), max(len(r) for r in rows)), -1, dtype=np.int64)
    for k, r in enumerate(rows):
        out[k, :len(r)] = r
    return out


def _ignore_proximity(gt: GtClassBoxes, pred: PredClassBoxes) -> tuple[np.ndarray, np.ndarray]:
    """Per prediction: BEV distance to the nearest ignore box of its frame, and whether it lies in one."""
    nearest = np.full(len(pred), np.inf)
    inside = np.zeros(len(pred), dtype=bool)
    ign_idx = np.nonzero(gt.ignore)[0]
    if len(ign_idx) == 0 or len(pred) == 0:
        return nearest, inside
    pred_groups = _group(pred.frame)
    for frame, pos in _group(gt.frame[ign_idx]).items():
        p = pred_groups.get(frame)
        if p is None:
            continue
        ign = gt.subset(ign_idx[pos])
        nearest[p] = _bev_distance(pred.center[p], ign.center).min(axis=1)
        inside[p] = _inside_footprint(pred.center[p], ign).any(axis=1)
    return nearest, inside


def _group(frame: np.ndarray) -> dict[int, np.ndarray]:
    """Indices per frame value, each list ascending."""
    if len(frame) == 0:
        return {}
    order = np.argsort(frame, kind="stable")
    values, starts = np.unique(frame[order], return_index=True)
    return dict(zip(values.tolist(), np.split(order, starts[1:]), strict=True))


def _bev_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    dx = a[:, None, 0] - b[None, :, 0]
    dy = a[:, None, 1] - b[None, :, 1]
    return np.sqrt(dx * dx + dy * dy)


def _inside_footprint(points: np.ndarray, boxes: ClassBoxes) -> np.ndarray:
    """(P, B): whether each point's BEV position lies in each box's rotated BEV rectangle."""
    dx = points[:, None, 0] - boxes.center[None, :, 0]
    dy = points[:, None, 1] - boxes.center[None, :, 1]
    cos, sin = np.cos(boxes.yaw)[None, :], np.sin(boxes.yaw)[None, :]
    along = dx * cos + dy * sin
    across = -dx * sin + dy * cos
    return (np.abs(along) <= boxes.size[None, :, 0] / 2) & (np.abs(across) <= boxes.size[None, :, 1] / 2)
