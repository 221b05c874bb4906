"""Score calibration: make a detector's class scores mean what a display threshold assumes.

Why. The class-weighted focal loss (the paper's section 4.1.1, weights ~ frequency^-0.5) trains
the head to over-state every rare class: with the study's weights (background 0.9, Vehicle 10,
VulnerableVehicle 78, Pedestrian 53) the second PointPillars cosine of the study puts out 5,505
Vehicle boxes at score >= 0.3 on 60 synthetic val frames, 367 of them true, while its ranking is
sound (AP 0.45). AP, which integrates over scores, does not see this; a fixed threshold (``tp run``'s
0.3, a user's display) does: on the real Ouster drive it showed 231-262 boxes a frame.

Method: Platt scaling per class on the detections of annotated frames (Platt 1999; for detectors
e.g. Kueppers et al., CVPR-W 2020). After decode and NMS at a low floor, each detection is a true
positive or not under the evaluation's own matching (`metrics.detection_outcomes`, 2 m centre
distance); a logistic regression ``P(true | z) = sigmoid(a_c z + b_c)`` on the score's logit z
gives two numbers per class. They are folded into the head's 1x1 class conv,
``l'_c - l'_0 = a_c (l_c - l_0) + b_c`` (channel 0, background, unchanged), so the calibrated model
is the same graph (ONNX, DLA, INT8): only its weights differ. Decode's score is the class's
softmax, ``sigmoid(l_c - l_0)`` where one foreground class dominates a cell, so z = logit(score)
is that difference up to the other classes' share; `calibrate` removes the rest by refitting on
the folded model (``rounds``), each round composing with the last.

Within a class the map is monotone, so the ranking (AP) is unchanged up to cells where two
foreground classes compete. Calibrate on the training world's val split, never on the data a
result is reported on.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from tp_plugin.data.types import CLASS_NAMES, Frame

if TYPE_CHECKING:
    from tp_plugin.eval.metrics import Outcomes

ROUNDS = 3
"""Fit-and-fold rounds by default: the third moved the study's maps by a ~ 1.05, b ~ -0.04 (Vehicle), -0.2 to
-0.5 (the small classes); a fourth changes little."""

MIN_OUTCOMES = 5
"""A class is calibrated only with at least this many true and this many false positives."""


class ClassCalibration(NamedTuple):
    """One class's fitted map (slope, offset on the logit) and what it was fitted on."""

    name: str
    slope: float
    offset: float
    detections: int  # detections at or above the floor, last round
    true_positives: int
    fitted: bool  # False: too few outcomes (MIN_OUTCOMES), the class is left as it was


class Reliability(NamedTuple):
    """How well one class's scores state its precision: counts at 0.3 / 0.5 and the expected calibration error."""

    name: str
    objects: int  # ground-truth objects of the class on the frames
    at_03: int  # detections with score >= 0.3
    true_at_03: int
    at_05: int
    true_at_05: int
    ece: float  # sum over 10 score bins of |mean score - precision| weighted by the bin's share


class CalibrationResult(NamedTuple):
    """Per-class maps (composed over rounds) and the reliability before and after, on the fit frames."""

    classes: tuple[ClassCalibration, ...]
    frames: int
    floor: float
    before: tuple[Reliability, ...]
    after: tuple[Reliability, ...]

    def to_json(self) -> dict[str, Any]:
        return {"frames": self.frames, "floor": self.floor,
                "classes": {c.name: {**c._asdict(), "before": b._asdict(), "after": a._asdict()}
                            for c, b, a in zip(self.classes, self.before, self.after, strict=True)}}


def platt_fit(z: np.ndarray, y: np.ndarray, l2: float = 1e-4, iterations: int = 100) -> tuple[float, float]:
    """(a, b) of the logistic regression P(y | z) = sigmoid(a z + b): damped Newton on the log loss.

    A small ridge `l2` (times the count) on a and b keeps separable data finite. It starts from the better
    of the identity map (1, 0) and the constant (0, logit(mean y)), and halves each Newton step until the
    loss falls, so saturated inputs (every score near 1, most of them false) converge too. ValueError when
    y is all one value, or when the fit does not converge to finite numbers.
    """
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if len(z) != len(y):
        raise ValueError(f"platt_fit: {len(z)} logits but {len(y)} outcomes")
    if not 0 < y.sum() < len(y):
        raise ValueError("platt_fit needs both true and false outcomes")
    x = np.stack([z, np.ones_like(z)], axis=1)
    ridge = l2 * len(y)

    def loss(w: np.ndarray) -> float:
        t = x @ w  # log(1 + e^t) - y t, stably
        return float(np.sum(np.logaddexp(0.0, t) - y * t) + 0.5 * ridge * (w @ w))

    mean = y.mean()
    starts = [np.array([1.0, 0.0]), np.array([0.0, np.log(mean / (1 - mean))])]
    w = min(starts, key=loss)
    current = loss(w)
    for _ in range(iterations):
        q = _sigmoid(x @ w)
        grad = x.T @ (q - y) + ridge * w
        hess = (x * (q * (1 - q))[:, None]).T @ x + ridge * np.eye(2)
        step = np.linalg.solve(hess, grad)
        scale = 1.0
        while scale > 1e-8:
            trial = w - scale * step
            value = loss(trial)
            if value <= current:
                break
            scale *= 0.5
        else:
            break  # no descent along Newton's direction: at the minimum to rounding
        w, current = trial, value
        if np.abs(scale * step).max() < 1e-10:
            break
    grad = x.T @ (_sigmoid(x @ w) - y) + ridge * w
    if not np.isfinite(w).all() or np.abs(grad).max() > 1e-6 * len(y):
        raise ValueError(f"platt_fit did not converge (a, b = {w.tolist()}, gradient {grad.tolist()})")
    return float(w[0]), float(w[1])


def class_conv(model: torch.nn.Module) -> torch.nn.Conv2d:
    """The class conv of the model's one AnchorFreeHead; ValueError unless there is exactly one."""
    from tp_plugin.models.head import AnchorFreeHead

    heads = [m for m in model.modules() if isinstance(m, AnchorFreeHead)]
    if len(heads) != 1:
        raise ValueError(f"score calibration needs a model with one AnchorFreeHead, found {len(heads)}")
    return heads[0].cls


def fold_calibration(conv: torch.nn.Conv2d, slopes: Sequence[float], offsets: Sequence[float]) -> None:
    """Rewrite a class conv in place so that l'_c - l'_0 = a_c (l_c - l_0) + b_c for classes c = 1..K."""
    k = conv.out_channels - 1
    if len(slopes) != k or len(offsets) != k:
        raise ValueError(f"need {k} slopes and offsets (one per foreground class), got {len(slopes)}, {len(offsets)}")
    if any(not a > 0 for a in slopes):
        raise ValueError(f"calibration slopes must be > 0 (a monotone map), got {list(slopes)}")
    assert conv.bias is not None
    with torch.no_grad():
        w, b = conv.weight.double(), conv.bias.double()
        a = torch.tensor(slopes, dtype=torch.float64)
        shift = torch.tensor(offsets, dtype=torch.float64)
        w_new, b_new = w.clone(), b.clone()
        w_new[1:] = w[:1] + a.view(-1, *([1] * (w.dim() - 1))) * (w[1:] - w[:1])
        b_new[1:] = b[:1] + a * (b[1:] - b[:1]) + shift
        conv.weight.copy_(w_new.to(conv.weight.dtype))
        conv.bias.copy_(b_new.to(conv.bias.dtype))


def reliability(name: str, scores: np.ndarray, true: np.ndarray, objects: int = 0, bins: int = 10) -> Reliability:
    """Counts at 0.3 and 0.5 and the expected calibration error of one class's detections."""
    s, t = np.asarray(scores, dtype=np.float64), np.asarray(true, dtype=bool)
    ece = 0.0
    if len(s):
        which = np.minimum((s * bins).astype(int), bins - 1)
        for k in range(bins):
            sel = which == k
            if sel.any():
                ece += sel.mean() * abs(s[sel].mean() - t[sel].mean())
    return Reliability(name, int(objects), int((s >= 0.3).sum()), int(t[s >= 0.3].sum()), int((s >= 0.5).sum()),
                       int(t[s >= 0.5].sum()), float(ece))


def calibrate(model: Any, frames: Iterable[Frame], *, past_scans: int = 10, floor: float = 0.05,
              rounds: int = ROUNDS, dist_th: float = 2.0, device: str | torch.device = "cpu",
              progress: Callable[[str], None] | None = None) -> CalibrationResult:
    """Fit per-class Platt maps on annotated frames and fold them into the model's class conv (module docstring).

    The model is changed in place. `frames` are read once; each round runs the model over all of them.
    """
    from tp_plugin.eval.inference import predict_frames
    from tp_plugin.eval.metrics import detection_outcomes
    from tp_plugin.postprocess.pipeline import PostprocessConfig

    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    if not 0 < floor < 1:
        raise ValueError(f"floor must be in (0, 1), got {floor}")
    frames = list(frames)
    if not frames:
        raise ValueError("calibration needs at least one annotated frame")
    conv = class_conv(model)
    post = PostprocessConfig(score_threshold=floor)
    total_a, total_b = np.ones(len(CLASS_NAMES)), np.zeros(len(CLASS_NAMES))

    def outcomes() -> list[Outcomes]:
        gt, pred = predict_frames(model, frames, post, device=device, past_scans=past_scans)
        return detection_outcomes(gt, pred, dist_th)

    seen = outcomes()
    before = tuple(reliability(n, *o) for n, o in zip(CLASS_NAMES, seen, strict=True))
    fitted = np.zeros(len(CLASS_NAMES), dtype=bool)
    last = seen
    for r in range(rounds):
        a, b = np.ones(len(CLASS_NAMES)), np.zeros(len(CLASS_NAMES))
        for c, (scores, true, _) in enumerate(last):
            if true.sum() >= MIN_OUTCOMES and (~true).sum() >= MIN_OUTCOMES:
                a[c], b[c] = platt_fit(_logit(scores), true)
                fitted[c] = True
        if (a <= 0).any():
            bad = [CLASS_NAMES[c] for c in np.flatnonzero(a <= 0)]
            raise ValueError(f"scores of {', '.join(bad)} do not rise with precision (fitted slope <= 0): "
                             "the model cannot be calibrated on these frames")
        fold_calibration(conv, a.tolist(), b.tolist())
        total_a, total_b = a * total_a, a * total_b + b
        if progress is not None:
            progress(f"round {r + 1}/{rounds}: " + ", ".join(
                f"{n} a={x:.3f} b={y:+.3f}" for n, x, y in zip(CLASS_NAMES, a, b, strict=True)))
        last = outcomes()
    after = tuple(reliability(n, *o) for n, o in zip(CLASS_NAMES, last, strict=True))
    classes = tuple(ClassCalibration(n, float(total_a[c]), float(total_b[c]), len(last[c][0]),
                                     int(last[c][1].sum()), bool(fitted[c])) for c, n in enumerate(CLASS_NAMES))
    return CalibrationResult(classes, len(frames), floor, before, after)


def save_calibrated(model: torch.nn.Module, report: dict[str, Any], out: Path, report_path: Path) -> None:
    """Write calibrated weights (the report in their metadata, under "calibration") and the report as JSON,
    each atomically. OSError on a failed write."""
    import json

    from tp_plugin.atomic import write_text_atomic
    from tp_plugin.models.weights import save_weights

    save_weights(model, out, metadata={"calibration": json.dumps(report, sort_keys=True)})
    write_text_atomic(report_path, json.dumps(report, indent=2) + "\n")


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, dtype=np.float64), 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))
