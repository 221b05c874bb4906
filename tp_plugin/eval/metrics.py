"""ZOD / nuScenes detection metrics: per-class AP and TP errors, the summary, NDS and distance bins.

``evaluate(gt, pred)`` takes ``{frame_id: Boxes}`` for ground truth and predictions (ego frame).
Per class (CLASS_NAMES), it gives AP (mean over the 0.5 / 1 / 2 / 4 m centre-distance thresholds)
and ATE / ASE / AOE at 2 m, equal to the official devkit's per-class numbers. The summary (mAP,
mATE, mASE, mAOE, NDS) averages over the classes actually evaluated (those with ground truth in
range), which is where it differs from the devkit: see docs/evaluation.md and
``devkit_summary`` for the devkit's 27-class-diluted values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal, NamedTuple, TypeVar, overload

import numpy as np
from pydantic import ConfigDict, Field, model_validator

from registry import ConfigModel
from tp_plugin.data.types import CLASS_NAMES, Boxes
from tp_plugin.eval.matching import (
    ClassBoxes,
    GtClassBoxes,
    PredClassBoxes,
    accumulate_thresholds,
    average_precision,
    match_outcomes,
    tp_error,
)

ZOD_DEVKIT_NUM_CLASSES = 27  # len(zod.eval.detection.EVALUATION_CLASSES): the devkit's summary divisor
TP_NAMES = {"ATE": "trans", "ASE": "scale", "AOE": "orient"}


class EvalSettings(ConfigModel):
    """The protocol's parameters; the defaults are the ZOD devkit's (ZOD_DEFAULT_SETTINGS)."""

    model_config = ConfigDict(allow_inf_nan=True)  # the last range bin is open: (100, inf)

    dist_ths: tuple[float, ...] = Field((0.5, 1.0, 2.0, 4.0), description="matching thresholds (m)")
    dist_th_tp: float = Field(2.0, description="threshold at which ATE / ASE / AOE are measured (m)")
    min_recall: float = Field(0.1, ge=0.0, le=1.0)
    min_precision: float = Field(0.1, ge=0.0, lt=1.0)
    max_range: float = Field(250.0, gt=0.0, description="boxes kept when 0 < BEV range <= max_range (m)")
    bins: tuple[tuple[float, float], ...] = Field(
        ((0.0, 50.0), (50.0, 100.0), (100.0, math.inf)), description="BEV range bins [lo, hi) (m)")
    mean_ap_weight: float = 5.0

    @model_validator(mode="after")
    def _check(self) -> EvalSettings:
        if not self.dist_ths or any(t <= 0 for t in self.dist_ths):
            raise ValueError(f"dist_ths must be positive, got {self.dist_ths}")
        if self.dist_th_tp not in self.dist_ths:
            raise ValueError(f"dist_th_tp {self.dist_th_tp} must be one of dist_ths {self.dist_ths}")
        for lo, hi in self.bins:
            if not 0 <= lo < hi:
                raise ValueError(f"bin [{lo}, {hi}) must have 0 <= lo < hi")
        return self


@dataclass(frozen=True)
class ClassMetrics:
    """One evaluated class: AP (mean over thresholds), TP errors at dist_th_tp, and counts in range."""

    ap: float
    ate: float
    ase: float
    aoe: float
    ap_per_threshold: dict[float, float]
    num_gt: int
    num_pred: int
    num_ignore: int = 0


@dataclass(frozen=True)
class EvalResult:
    """Summary over evaluated classes; classes / bins hold None where a class has no ground truth."""

    nds: float
    map: float
    mate: float
    mase: float
    maoe: float
    classes: dict[str, ClassMetrics | None]
    bins: dict[str, dict[str, float | None]]
    devkit_summary: dict[str, float]
    num_frames: int
    settings: EvalSettings = field(default_factory=EvalSettings)

    @property
    def evaluated_classes(self) -> list[str]:
        return [name for name, m in self.classes.items() if m is not None]


def bin_label(lo: float, hi: float) -> str:
    """'0-50', '50-100', '100-inf'."""
    return f"{lo:g}-{'inf' if math.isinf(hi) else format(hi, 'g')}"


def nd_score(map_: float, tp_errors: Mapping[str, float], weight: float = 5.0) -> float:
    """NDS = (weight * mAP + sum of (1 - min(1, mTP))) / (weight + number of TP metrics)."""
    scores = [max(0.0, 1.0 - err) for err in tp_errors.values()]
    return float((weight * map_ + sum(scores)) / (weight + len(scores)))


def evaluate(gt: Mapping[str, Boxes], pred: Mapping[str, Boxes],
             settings: EvalSettings | None = None) -> EvalResult:
    """Evaluate predictions against ground truth, both ``{frame_id: Boxes}`` in the ego frame.

    Frames with predictions but no ground-truth entry count as frames without objects. Raises
    ValueError when no class has ground truth in range or a box is malformed.
    """
    cfg = settings or EvalSettings()
    frames = {name: i for i, name in enumerate(dict.fromkeys([*gt, *pred]))}
    gt_all = _flatten(gt, frames, is_pred=False)
    pred_all = _flatten(pred, frames, is_pred=True)
    classes: dict[str, ClassMetrics | None] = {}
    bins: dict[str, dict[str, float | None]] = {bin_label(lo, hi): {} for lo, hi in cfg.bins}
    for label, name in enumerate(CLASS_NAMES):
        g, p = _in_range(gt_all[label], cfg.max_range), _in_range(pred_all[label], cfg.max_range)
        classes[name] = _class_metrics(g, p, cfg)
        for lo, hi in cfg.bins:
            bins[bin_label(lo, hi)][name] = _bin_ap(g, p, lo, hi, cfg)
    evaluated = [m for m in classes.values() if m is not None]
    if not evaluated:
        raise ValueError(f"the ground truth has no box of {', '.join(CLASS_NAMES)} within "
                         f"0 < range <= {cfg.max_range:g} m: nothing to evaluate")
    map_ = float(np.mean([m.ap for m in evaluated]))
    tp = {key: float(np.mean([getattr(m, key.lower()) for m in evaluated])) for key in TP_NAMES}
    devkit_tp = {key: float(sum(getattr(m, key.lower()) for m in evaluated) / ZOD_DEVKIT_NUM_CLASSES)
                 for key in TP_NAMES}
    devkit = {"NDS": nd_score(map_, devkit_tp, cfg.mean_ap_weight), "mAP": map_,
              **{f"m{k}": v for k, v in devkit_tp.items()}}
    return EvalResult(nd_score(map_, tp, cfg.mean_ap_weight), map_, tp["ATE"], tp["ASE"], tp["AOE"],
                      classes, bins, devkit, len(frames), cfg)


class Outcomes(NamedTuple):
    """One class's predictions as the metrics score them at one distance threshold, and its objects."""

    score: np.ndarray  # (P,) the scored predictions (those dropped near ignore boxes left out)
    true: np.ndarray  # (P,) bool: matched to an object
    objects: int  # care ground-truth boxes of the class in range


def detection_outcomes(gt: Mapping[str, Boxes], pred: Mapping[str, Boxes], dist_th: float = 2.0,
                       max_range: float = 250.0) -> list[Outcomes]:
    """Per class id, the Outcomes of the predictions at `dist_th`.

    The same frames, range filter and matching as `evaluate` (the TP-error threshold, 2 m, by
    default); predictions the metrics drop near ignore boxes are left out.
    """
    frames = {name: i for i, name in enumerate(dict.fromkeys([*gt, *pred]))}
    gt_all, pred_all = _flatten(gt, frames, is_pred=False), _flatten(pred, frames, is_pred=True)
    out = []
    for label in range(len(CLASS_NAMES)):
        g, p = _in_range(gt_all[label], max_range), _in_range(pred_all[label], max_range)
        is_tp, dropped = match_outcomes(g, p, dist_th)
        out.append(Outcomes(p.score[~dropped], is_tp[~dropped], int((~g.ignore).sum())))
    return out


def _class_metrics(gt: GtClassBoxes, pred: PredClassBoxes, cfg: EvalSettings) -> ClassMetrics | None:
    num_gt = int((~gt.ignore).sum())
    if num_gt == 0:
        return None
    aps, tp = {}, {}
    for th, curves in zip(cfg.dist_ths, accumulate_thresholds(gt, pred, cfg.dist_ths), strict=True):
        aps[th] = average_precision(curves, cfg.min_recall, cfg.min_precision)
        if th == cfg.dist_th_tp:
            tp = {key: tp_error(curves, err, cfg.min_recall) for key, err in TP_NAMES.items()}
    return ClassMetrics(float(np.mean(list(aps.values()))), tp["ATE"], tp["ASE"], tp["AOE"], aps,
                        num_gt, len(pred), int(gt.ignore.sum()))


def _bin_ap(gt: GtClassBoxes, pred: PredClassBoxes, lo: float, hi: float, cfg: EvalSettings) -> float | None:
    """AP of the boxes whose BEV range is in [lo, hi); ignore boxes are kept whatever their range."""
    g_range, p_range = _ranges(gt), _ranges(pred)
    g = gt.subset(gt.ignore | ((g_range >= lo) & (g_range < hi)))
    if not (~g.ignore).any():
        return None
    p = pred.subset((p_range >= lo) & (p_range < hi))
    return float(np.mean([average_precision(c, cfg.min_recall, cfg.min_precision)
                          for c in accumulate_thresholds(g, p, cfg.dist_ths)]))


def _ranges(boxes: ClassBoxes) -> np.ndarray:
    xy = boxes.center[:, :2]
    return np.sqrt(np.sum(xy * xy, axis=1))


_Boxes = TypeVar("_Boxes", GtClassBoxes, PredClassBoxes)


def _in_range(boxes: _Boxes, max_range: float) -> _Boxes:
    """Boxes with 0 < range <= max_range (the devkit's class_range filter); ignore boxes all stay."""
    r = _ranges(boxes)
    keep = (r > 0) & (r <= max_range)
    if isinstance(boxes, GtClassBoxes):
        keep |= boxes.ignore
    return boxes.subset(keep)


@overload
def _flatten(frames: Mapping[str, Boxes], index: Mapping[str, int], is_pred: Literal[False]) -> list[GtClassBoxes]:
    ...


@overload
def _flatten(frames: Mapping[str, Boxes], index: Mapping[str, int], is_pred: Literal[True]) -> list[PredClassBoxes]:
    ...


def _flatten(frames: Mapping[str, Boxes], index: Mapping[str, int],
             is_pred: bool) -> list[GtClassBoxes] | list[PredClassBoxes]:
    """Per class id, the boxes of all frames in frame order, checked in one vectorised pass."""
    what = "prediction" if is_pred else "ground truth"
    names = list(frames)
    parts = [frames[n] for n in names]
    for name, boxes in zip(names, parts, strict=True):
        if is_pred and len(boxes) and boxes.score is None:
            raise ValueError(f"{what} frame {name!r}: boxes have no scores")
    owner = np.repeat(np.arange(len(parts)), [len(b) for b in parts])
    frame = np.array([index[n] for n in names], dtype=np.int64)[owner]

    def cat(arrays: list[np.ndarray], shape: tuple[int, ...], dtype: type) -> np.ndarray:
        return np.concatenate(arrays).astype(dtype) if arrays else np.zeros(shape, dtype)

    center = cat([b.center for b in parts], (0, 3), np.float64)
    size = cat([b.size for b in parts], (0, 3), np.float64)
    yaw = cat([b.yaw for b in parts], (0,), np.float64)
    label = cat([b.label for b in parts], (0,), np.int64)
    # every prediction frame with boxes has scores (checked above)
    score = cat([b.score for b in parts if b.score is not None and len(b)], (0,), np.float64) if is_pred else None
    checks = [
        ((label < 0) | (label >= len(CLASS_NAMES)), f"labels must be class ids 0..{len(CLASS_NAMES) - 1}"),
        (~(np.isfinite(center).all(1) & np.isfinite(size).all(1) & np.isfinite(yaw)
           & (np.isfinite(score) if score is not None else True)), "boxes contain NaN or infinite values"),
        ((size <= 0).any(1), "box sizes must be > 0"),
    ]
    if score is not None:
        checks.append(((score < 0) | (score > 1), "scores must be in [0, 1]"))
    for bad, message in checks:
        if bad.any():
            raise ValueError(f"{what} frame {names[owner[np.argmax(bad)]]!r}: {message}")
    if score is not None:
        pred = PredClassBoxes(frame, center, size, yaw, score)
        return [pred.subset(label == k) for k in range(len(CLASS_NAMES))]
    gt = GtClassBoxes(frame, center, size, yaw, cat([b.ignore for b in parts], (0,), bool))
    return [gt.subset(label == k) for k in range(len(CLASS_NAMES))]
