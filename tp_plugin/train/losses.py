"""Detection losses on the head maps (the paper's section 4.1), against `HeadTargets`.

- Classification: softmax focal loss over the valid cells (alpha for foreground, 1 - alpha for
  background, focusing (1 - p_t)^gamma), optionally times a per-class weight derived from class
  frequencies (`class_weights`), normalised by the number of positive valid cells.
- Regression on positive valid cells, Huber (``F.huber_loss`` semantics), summed over the channels
  of a term and averaged over the cells: location (dx, dy, z) with delta_loc, size (l, w, h) with
  delta_size, heading (sin, cos) with delta_heading.
- Cells with ``valid`` False (ignored or invisible boxes) are dropped before any arithmetic, so
  they get exactly zero gradient whatever the network outputs there.

Heading both ways round. In a sparse scan the front and the back of a vehicle look alike; ~29% of
vehicle headings come out flipped by pi with plain sin/cos regression, and a squared or Huber loss
then pulls an ambiguous cell towards the average of the two answers, (0, 0), whose atan2 is
arbitrary. The heading term therefore learns the axis without caring about the sign:
``min(H(p, t), H(p, -t))`` with H the Huber loss summed over (sin, cos). The minimum is taken over
the whole vector, not per channel: a per-channel minimum would also accept (sin, -cos), the
mirrored axis pi - yaw. The sign is learnt by a separate direction term, a logistic loss
``softplus(-s <p, t>)`` on the projection of the predicted vector onto the target (s =
`DIRECTION_SHARPNESS`). Where the data shows the direction it pushes p towards +t; where a cell is
truly ambiguous the pulls of t and -t cancel and only shrink |p| along the axis (the axis term's
pull of magnitude 1 away from p = 0 keeps |p| > 0), so the axis survives. The network's outputs
stay sin and cos and decode (atan2) is unchanged.

The direction term must not be too weak. Along the axis, p = a t with a in (-1, 0) (wrong sign),
the axis term pulls p to -t with force heading_weight (1 + a) while the direction term pushes to
+t with at least direction_weight s / 2. Unless ``direction_weight * s / 2 > heading_weight`` a
cell that starts on the wrong side stays in a wrong-sign minimum even when every label agrees
(direction_weight 0.2 with s = 4 leaves one at a = -0.35). Where a share rho of similar-looking
cells carries the opposite sign, the bound becomes ``direction_weight * s * (1 - 2 rho) / 2 >
heading_weight``. The default, 1.0 with s = 4, clears the first bound twice over and the second up
to rho = 0.25.

The logistic term has a cost where the sign is truly ambiguous: its pair softplus(-s a) + softplus(s a),
a = <p, t>, is smallest at a = 0, so it shrinks such a cell's vector to |p| ~ 0.1-0.3 and the axis is left
to a short, noisy vector. Measured on the `yard` scene kind (vehicles at any heading, nothing lining them
up; tiny PointPillars, 1,200 steps from scratch): axis error of the turned vehicles 29.8 deg with it
(|p| median 0.25), 15.6 deg without any direction term (|p| 0.92). ``direction_loss="hinge"`` uses
``relu(1 - <p, t>)`` instead: a push of constant size along t only, flat for |a| <= 1 where t and -t
are equally likely, so an ambiguous cell keeps its axis at full length; where the data shows the sign
it pushes to a >= 1 and stops. Its bound is ``direction_weight * (1 - 2 rho) > heading_weight``
(3.0 clears it up to rho = 1/3). It is not the default: on the same yard runs it kept |p| at 0.84 but the
axis error stayed at 29.7 deg, so what costs the axis there is the per-sample push of a sign the model
cannot see, not the shrinking.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field

from registry import ConfigModel
from tp_plugin.models.head import AnchorFreeHead, HeadOutput
from tp_plugin.train.targets import HeadTargets

DIRECTION_SHARPNESS = 4.0
"""Logit scale s of the direction term softplus(-s <p, t>): with |p| = 1 a right sign costs 0.018, a wrong one 4.02."""

Frequencies = Sequence[float] | np.ndarray | torch.Tensor


class LossConfig(ConfigModel):
    """Weights and shape parameters of the detection loss."""

    alpha: float = Field(0.5, ge=0.0, le=1.0, description="focal weight of foreground cells (1 - alpha: background)")
    gamma: float = Field(2.0, ge=0.0, description="focal loss focusing exponent on (1 - p_t)")
    delta_loc: float = Field(1.0, gt=0.0, description="Huber delta of the location terms dx, dy, z (m)")
    delta_size: float = Field(1.0, gt=0.0, description="Huber delta of the size terms l, w, h (m)")
    delta_heading: float = Field(3.0, gt=0.0, description="Huber delta of the sin/cos heading terms")
    cls_weight: float = Field(1.0, ge=0.0, description="weight of the classification loss in the total")
    loc_weight: float = Field(1.0, ge=0.0, description="weight of the location loss in the total")
    size_weight: float = Field(1.0, ge=0.0, description="weight of the size loss in the total")
    heading_weight: float = Field(1.0, ge=0.0, description="weight of the sign-free heading-axis loss in the total")
    direction_weight: float = Field(
        1.0, ge=0.0, description="weight of the heading-direction loss; keep it above 2 * heading_weight / "
        "DIRECTION_SHARPNESS (0.5) for the logistic form and above heading_weight for the hinge, or wrong-sign "
        "headings get stuck (module docstring)")
    direction_loss: Literal["logistic", "hinge"] = Field(
        "logistic", description="form of the direction term: logistic softplus(-s <p, t>), or hinge relu(1 - <p, t>), "
        "which leaves a cell whose sign the data does not show at full length (module docstring)")
    class_weight_power: float = Field(
        0.5, ge=0.0, le=1.0, description="class weights ~ frequency^-power: 0 uniform, 1 inverse frequency")
    aux_weight: float = Field(1.0, ge=0.0, description="weight of the TimePillars auxiliary loss (used by the trainer)")


class LossTerms(NamedTuple):
    """The total loss and its unweighted terms (0-d tensors), and the number of positive valid cells."""

    total: torch.Tensor
    cls: torch.Tensor
    loc: torch.Tensor
    size: torch.Tensor
    heading: torch.Tensor
    direction: torch.Tensor
    num_positive: int


def detection_loss(head: HeadOutput, targets: HeadTargets, cfg: LossConfig,
                   class_weights: torch.Tensor | None = None) -> LossTerms:
    """Focal classification plus Huber regression losses of head maps against targets (module docstring)."""
    _check_shapes(head, targets)
    valid = targets.valid.to(head.cls_logits.device)
    labels = targets.labels.to(head.cls_logits.device)
    cls = softmax_focal_loss(head.cls_logits, labels, valid, cfg.alpha, cfg.gamma, class_weights)
    positive = targets.positive.to(valid.device) & valid
    count = int(positive.sum())
    pred = head.box.permute(0, 2, 3, 1)[positive]  # (N, 8)
    want = targets.box.to(pred).permute(0, 2, 3, 1)[positive]
    norm = max(count, 1)
    loc = F.huber_loss(pred[:, 0:3], want[:, 0:3], reduction="sum", delta=cfg.delta_loc) / norm
    size = F.huber_loss(pred[:, 3:6], want[:, 3:6], reduction="sum", delta=cfg.delta_size) / norm
    heading = heading_axis_loss(pred[:, 6:8], want[:, 6:8], cfg.delta_heading).sum() / norm
    direction = DIRECTION_TERMS[cfg.direction_loss](pred[:, 6:8], want[:, 6:8]).sum() / norm
    total = (cfg.cls_weight * cls + cfg.loc_weight * loc + cfg.size_weight * size
             + cfg.heading_weight * heading + cfg.direction_weight * direction)
    return LossTerms(total, cls, loc, size, heading, direction, count)


def softmax_focal_loss(logits: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor, alpha: float,
                       gamma: float, class_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Softmax focal loss (0-d) of logits (B, C, H, W) against labels (B, H, W) over the valid cells.

    Per cell: -w * (1 - p_t)^gamma * log p_t with w = alpha (label > 0) or 1 - alpha (background),
    times class_weights[label] when given; summed and divided by max(1, #positive valid cells).
    """
    if logits.dim() != 4 or labels.shape != (logits.shape[0], *logits.shape[2:]) or valid.shape != labels.shape:
        raise ValueError(f"focal loss needs logits (B, C, H, W) and labels, valid (B, H, W); got "
                         f"{tuple(logits.shape)}, {tuple(labels.shape)}, {tuple(valid.shape)}")
    num_labels = logits.shape[1]
    cells = logits.permute(0, 2, 3, 1)[valid]  # (N, C): invalid cells are not in the graph's arithmetic
    target = labels[valid]
    if target.numel() and (target.min() < 0 or target.max() >= num_labels):
        raise ValueError(f"labels must lie in 0..{num_labels - 1} on valid cells, "
                         f"got {int(target.min())}..{int(target.max())}")
    cells = cells if cells.dtype == torch.float64 else cells.float()  # half precision is upcast
    log_p = F.log_softmax(cells, dim=1).gather(1, target[:, None]).squeeze(1)
    focus = (-torch.expm1(log_p)).pow(gamma)  # 1 - p_t, >= 0 without rounding below zero
    weight = torch.where(target > 0, alpha, 1.0 - alpha).to(log_p)
    if class_weights is not None:
        if class_weights.shape != (num_labels,):
            raise ValueError(f"class_weights must have shape ({num_labels},), got {tuple(class_weights.shape)}")
        weight = weight * class_weights.to(log_p)[target]
    num_positive = max(int((target > 0).sum()), 1)
    return -(weight * focus * log_p).sum() / num_positive


def heading_axis_loss(pred: torch.Tensor, target: torch.Tensor, delta: float) -> torch.Tensor:
    """Per-cell sign-free heading loss (N,): min(H(p, t), H(p, -t)), H the Huber loss summed over (sin, cos)."""
    same = F.huber_loss(pred, target, reduction="none", delta=delta).sum(dim=-1)
    flipped = F.huber_loss(pred, -target, reduction="none", delta=delta).sum(dim=-1)
    return torch.minimum(same, flipped)


def heading_direction_loss(pred: torch.Tensor, target: torch.Tensor,
                           sharpness: float = DIRECTION_SHARPNESS) -> torch.Tensor:
    """Per-cell direction loss (N,): softplus(-s <p, t>), a logistic loss on the sign of p along t."""
    return F.softplus(-sharpness * (pred * target).sum(dim=-1))


def heading_direction_hinge(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-cell hinge direction loss (N,): relu(1 - <p, t>), a push along t only, none once <p, t> >= 1."""
    return torch.relu(1.0 - (pred * target).sum(dim=-1))


DIRECTION_TERMS: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    "logistic": heading_direction_loss, "hinge": heading_direction_hinge}
"""The per-cell direction term of each `LossConfig.direction_loss`."""


def class_weights(frequencies: Frequencies, power: float) -> torch.Tensor:
    """Per-label weights (K + 1,) with w_c ~ f_c^-power, normalised so that sum_c f_c w_c = 1.

    frequencies (background first) may be counts; they are normalised to sum 1 first.
    """
    if power < 0:
        raise ValueError(f"class weight power must be >= 0, got {power}")
    f = _frequencies(frequencies)
    w = f.pow(-power)
    return (w / (f * w).sum()).float()


def prior_logits(frequencies: Frequencies) -> torch.Tensor:
    """log(f) of the normalised frequencies: the class bias whose softmax equals the frequencies."""
    return torch.log(_frequencies(frequencies)).float()


def init_class_bias(head: AnchorFreeHead, frequencies: Frequencies) -> None:
    """Set the head's class conv to bias prior_logits(frequencies) and zero weight: softmax == priors."""
    bias = prior_logits(frequencies)
    cls_bias = head.cls.bias
    assert cls_bias is not None  # AnchorFreeHead builds its convs with a bias
    if bias.shape != cls_bias.shape:
        raise ValueError(f"head has {cls_bias.numel()} class channels (background + {head.num_classes}) "
                         f"but {bias.numel()} frequencies were given")
    with torch.no_grad():
        cls_bias.copy_(bias.to(cls_bias))
        head.cls.weight.zero_()


def _frequencies(frequencies: Frequencies) -> torch.Tensor:
    """Float64 frequencies (K + 1,) normalised to sum 1; ValueError unless 1-D, finite and positive."""
    f = torch.as_tensor(np.asarray(frequencies, dtype=np.float64) if not isinstance(frequencies, torch.Tensor)
                        else frequencies.detach().cpu().double())
    if f.dim() != 1 or f.numel() < 2:
        raise ValueError(f"frequencies must be 1-D with background first and one value per class, "
                         f"got shape {tuple(f.shape)}")
    if not torch.isfinite(f).all() or (f <= 0).any():
        raise ValueError(f"class frequencies must be finite and positive, got {f.tolist()}")
    return f / f.sum()


def _check_shapes(head: HeadOutput, targets: HeadTargets) -> None:
    if head.cls_logits.dim() != 4:
        raise ValueError(f"cls_logits must have shape (B, 1 + K, H, W), got {tuple(head.cls_logits.shape)}")
    b, _, h, w = head.cls_logits.shape
    if tuple(head.box.shape) != (b, targets.box.shape[1], h, w) or tuple(targets.labels.shape) != (b, h, w):
        raise ValueError(f"head maps cls {tuple(head.cls_logits.shape)}, box {tuple(head.box.shape)} do not "
                         f"match targets labels {tuple(targets.labels.shape)}, box {tuple(targets.box.shape)}")
