"""Detection losses: focal loss by hand, masking, Huber terms, the flip-tolerant heading, priors, a fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from pydantic import ValidationError

from tp_plugin.data.types import CLASS_NAMES, BevGrid, Boxes
from tp_plugin.models.head import AnchorFreeHead, HeadOutput
from tp_plugin.postprocess.decode import decode_head_maps
from tp_plugin.train.losses import (
    DIRECTION_TERMS,
    LossConfig,
    class_weights,
    detection_loss,
    heading_axis_loss,
    heading_direction_loss,
    init_class_bias,
    prior_logits,
    softmax_focal_loss,
)
from tp_plugin.train.targets import HeadTargets, assign_targets, class_cell_counts

GRID = BevGrid(x_range=(0.0, 16.0), y_range=(-4.0, 8.0), cell_size=0.8)  # 20 x 15 head cells
K1 = 1 + len(CLASS_NAMES)


def scene() -> tuple[Boxes, HeadTargets]:
    boxes = Boxes([[4.1, 1.3, 0.2], [10.7, -1.9, -0.3], [13.0, 5.5, 0.8], [6.0, 5.0, 0.0]],
                  [[4.6, 1.9, 1.6], [1.8, 0.7, 1.4], [0.6, 0.6, 1.8], [4.0, 2.0, 1.5]],
                  [0.4, -2.2, 2.9, 1.0], [0, 1, 2, 0], ignore=[False, False, False, True])
    return boxes, assign_targets([boxes], GRID)


def random_head(rng: torch.Generator, shape: tuple[int, int, int]) -> HeadOutput:
    b, h, w = shape
    return HeadOutput(torch.randn(b, K1, h, w, generator=rng) * 2, torch.randn(b, 8, h, w, generator=rng) * 2)


def test_focal_loss_matches_a_per_cell_computation() -> None:
    rng = torch.Generator().manual_seed(0)
    logits = torch.randn(2, K1, 4, 5, generator=rng, dtype=torch.float64) * 3
    labels = torch.randint(0, K1, (2, 4, 5), generator=rng)
    valid = torch.rand(2, 4, 5, generator=rng) > 0.3
    weights = torch.tensor([0.3, 2.0, 5.0, 1.5])
    for alpha, gamma, cw in [(0.5, 2.0, None), (0.25, 0.0, None), (0.75, 1.5, weights)]:
        total, positives = 0.0, 0
        for b, i, j in np.ndindex(2, 4, 5):
            if not valid[b, i, j]:
                continue
            z = logits[b, :, i, j].tolist()
            k = int(labels[b, i, j])
            p = math.exp(z[k]) / sum(math.exp(v) for v in z)
            w = (alpha if k > 0 else 1 - alpha) * (1.0 if cw is None else float(cw[k]))
            total += -w * (1 - p) ** gamma * math.log(p)
            positives += k > 0
        got = softmax_focal_loss(logits, labels, valid, alpha, gamma, cw)
        assert got.dim() == 0
        assert got.item() == pytest.approx(total / max(positives, 1), rel=1e-10)


def test_focal_loss_normalisation_and_stability() -> None:
    logits = torch.zeros(1, K1, 3, 3)
    labels = torch.zeros(1, 3, 3, dtype=torch.long)
    valid = torch.ones(1, 3, 3, dtype=torch.bool)
    # No positive: divided by 1, so 9 background cells at p = 1/4 each.
    want = 9 * 0.5 * 0.75**2 * math.log(4)
    assert softmax_focal_loss(logits, labels, valid, 0.5, 2.0).item() == pytest.approx(want, rel=1e-6)
    # Extreme logits stay finite (log_softmax), including a confidently wrong cell.
    logits[0, 0] = 1e4
    labels[0, 1, 1] = 2
    value = softmax_focal_loss(logits, labels, valid, 0.5, 2.0)
    assert torch.isfinite(value) and value.item() == pytest.approx(0.5 * 1e4, rel=1e-4)


def test_invalid_cells_get_exactly_zero_gradient() -> None:
    _, targets = scene()
    assert (~targets.valid).any()
    head = random_head(torch.Generator().manual_seed(1), (1, GRID.nx, GRID.ny))
    cls = head.cls_logits.clone()
    box = head.box.clone()
    cls[:, :, ~targets.valid[0]] = float("nan")  # whatever the network says there does not matter
    box[:, :, ~targets.positive[0]] = float("inf")
    cls.requires_grad_(True)
    box.requires_grad_(True)
    terms = detection_loss(HeadOutput(cls, box), targets, LossConfig(), class_weights([0.9, 0.05, 0.03, 0.02], 0.5))
    terms.total.backward()
    assert torch.isfinite(terms.total)
    assert (cls.grad[:, :, ~targets.valid[0]] == 0).all()
    assert (box.grad[:, :, ~targets.positive[0]] == 0).all()
    assert (cls.grad[:, :, targets.valid[0]] != 0).any() and (box.grad[:, :, targets.positive[0]] != 0).any()


def test_regression_terms_are_huber_on_positive_cells() -> None:
    _, targets = scene()
    head = random_head(torch.Generator().manual_seed(2), (1, GRID.nx, GRID.ny))
    cfg = LossConfig(delta_loc=0.5, delta_size=2.0)
    terms = detection_loss(head, targets, cfg, None)
    pos = targets.positive[0]
    n = int(pos.sum())
    assert terms.num_positive == n > 0
    p, t = head.box[0][:, pos], targets.box[0][:, pos]
    assert terms.loc.item() == pytest.approx(F.huber_loss(p[0:3], t[0:3], reduction="sum", delta=0.5).item() / n)
    assert terms.size.item() == pytest.approx(F.huber_loss(p[3:6], t[3:6], reduction="sum", delta=2.0).item() / n)
    want = (cfg.cls_weight * terms.cls + cfg.loc_weight * terms.loc + cfg.size_weight * terms.size
            + cfg.heading_weight * terms.heading + cfg.direction_weight * terms.direction)
    assert terms.total.item() == pytest.approx(want.item())
    # No positive cell: regression terms are zero, the classification term stays.
    empty = assign_targets([Boxes.empty()], GRID)
    terms = detection_loss(head, empty, cfg, None)
    assert terms.num_positive == 0 and terms.loc.item() == terms.size.item() == terms.heading.item() == 0.0
    assert terms.cls.item() > 0


def test_heading_axis_term_ignores_the_sign_of_the_vector() -> None:
    rng = torch.Generator().manual_seed(3)
    yaw = torch.rand(64, generator=rng) * 2 * math.pi
    t = torch.stack([torch.sin(yaw), torch.cos(yaw)], dim=1)
    p = torch.randn(64, 2, generator=rng) * 2
    torch.testing.assert_close(heading_axis_loss(p, t, 3.0), heading_axis_loss(-p, t, 3.0))
    assert (heading_axis_loss(-t, t, 3.0) == 0).all()
    # The minimum is over the vector: the mirrored axis (sin, -cos), i.e. pi - yaw, is not accepted.
    mirrored = torch.stack([t[:, 0], -t[:, 1]], dim=1)
    torch.testing.assert_close(heading_axis_loss(mirrored, t, 3.0), 2 * torch.minimum(t[:, 0] ** 2, t[:, 1] ** 2))
    near = t + 0.1 * torch.randn(64, 2, generator=rng)
    torch.testing.assert_close(heading_axis_loss(near, t, 3.0), F.huber_loss(near, t, reduction="none",
                                                                            delta=3.0).sum(dim=1))


def test_direction_term_rewards_the_right_sign() -> None:
    rng = torch.Generator().manual_seed(4)
    yaw = torch.rand(32, generator=rng) * 2 * math.pi
    t = torch.stack([torch.sin(yaw), torch.cos(yaw)], dim=1)
    for p0 in (t, -t, torch.zeros_like(t), torch.randn(32, 2, generator=rng)):
        p = p0.clone().requires_grad_(True)
        heading_direction_loss(p, t).sum().backward()
        assert ((p.grad * t).sum(dim=1) < 0).all()  # descent moves p towards +t
    assert (heading_direction_loss(t, t) < heading_direction_loss(-t, t)).all()
    # In the full loss, flipping the predicted vector leaves the heading term alone and costs direction.
    _, targets = scene()
    head = random_head(torch.Generator().manual_seed(5), (1, GRID.nx, GRID.ny))
    box = head.box.clone()
    box[:, 6:8] = targets.box[:, 6:8]
    right = detection_loss(HeadOutput(head.cls_logits, box), targets, LossConfig(), None)
    box[:, 6:8] = -targets.box[:, 6:8]
    wrong = detection_loss(HeadOutput(head.cls_logits, box), targets, LossConfig(), None)
    assert right.heading.item() == wrong.heading.item() == 0.0
    assert wrong.direction.item() > right.direction.item() + 3.0


@pytest.mark.parametrize(("direction_weight", "recovers"), [(1.0, True), (0.2, False)])
def test_wrong_sign_start_recovers_only_with_a_strong_enough_direction_term(direction_weight: float,
                                                                            recovers: bool) -> None:
    # Cells starting at -0.9 t with consistent labels: the default weight flips them to +t, while
    # 0.2 (direction_weight * s / 2 < heading_weight) leaves them in the wrong-sign minimum (docstring).
    rng = torch.Generator().manual_seed(9)
    yaw = torch.rand(32, generator=rng) * 2 * math.pi
    t = torch.stack([torch.sin(yaw), torch.cos(yaw)], dim=1)
    p = (-0.9 * t + 0.05 * torch.randn(32, 2, generator=rng)).requires_grad_(True)
    cfg = LossConfig(direction_weight=direction_weight)
    opt = torch.optim.SGD([p], lr=0.1)
    for _ in range(200):
        opt.zero_grad()
        loss = cfg.heading_weight * heading_axis_loss(p, t, cfg.delta_heading) + cfg.direction_weight * (
            heading_direction_loss(p, t))
        loss.sum().backward()
        opt.step()
    assert bool(((p * t).sum(dim=1) > 0).all()) is recovers


def _descend(p0: torch.Tensor, targets: list[torch.Tensor], shares: list[float], cfg: LossConfig,
             steps: int = 400) -> torch.Tensor:
    """p after gradient descent on the expected heading + direction loss over targets drawn with `shares`."""
    p = p0.clone().requires_grad_(True)
    direction = DIRECTION_TERMS[cfg.direction_loss]
    opt = torch.optim.SGD([p], lr=0.05)
    for _ in range(steps):
        opt.zero_grad()
        loss = sum(w * (cfg.heading_weight * heading_axis_loss(p, t, cfg.delta_heading)
                        + cfg.direction_weight * direction(p, t)) for t, w in zip(targets, shares, strict=True))
        loss.sum().backward()
        opt.step()
    return p.detach()


def test_a_cell_whose_sign_the_data_does_not_show_keeps_its_axis_at_full_length_only_with_the_hinge() -> None:
    # Half the labels say t, half -t (a vehicle whose front and back look alike). The logistic direction
    # term's pair softplus(-s a) + softplus(s a) is smallest at a = <p, t> = 0, so it shrinks p along the
    # axis (to ~0.1 against the axis term's pull to 1); the hinge's relu(1 - a) + relu(1 + a) is flat for
    # |a| <= 1, so p stays on the axis at length ~1. The oracle is plain gradient descent on the loss.
    rng = torch.Generator().manual_seed(11)
    yaw = torch.rand(32, generator=rng) * 2 * math.pi
    t = torch.stack([torch.sin(yaw), torch.cos(yaw)], dim=1)
    p0 = 0.8 * t + 0.1 * torch.randn(32, 2, generator=rng)
    logistic = _descend(p0, [t, -t], [0.5, 0.5], LossConfig())
    hinge = _descend(p0, [t, -t], [0.5, 0.5], LossConfig(direction_loss="hinge", direction_weight=1.5))
    assert logistic.norm(dim=1).max() < 0.3
    assert (hinge.norm(dim=1) > 0.95).all()
    cos = (hinge * t).sum(dim=1).abs() / hinge.norm(dim=1)
    assert (cos > 0.999).all()  # the hinge pushes along t only: the axis is kept
    # With a majority sign the hinge settles on it from the wrong side when its net push
    # (1 - 2 rho) * direction_weight beats the axis term's pull back, heading_weight (1 + a): rho = 0.3 needs
    # direction_weight > 2.5; at 1.5 the cell stays at a = 0.6 - 1 = -0.4.
    for weight, settles in ((3.0, True), (1.5, False)):
        major = _descend(-0.5 * t, [t, -t], [0.7, 0.3], LossConfig(direction_loss="hinge", direction_weight=weight))
        assert bool(((major * t).sum(dim=1) > 0.9).all()) is settles


@pytest.mark.parametrize(("direction_weight", "recovers"), [(1.5, True), (0.5, False)])
def test_hinge_direction_recovers_a_wrong_sign_only_above_the_heading_weight(direction_weight: float,
                                                                             recovers: bool) -> None:
    # The hinge pushes with direction_weight, the axis term pulls back to -t with heading_weight (1 + a):
    # a cell starting at -0.9 t escapes only when direction_weight > heading_weight.
    rng = torch.Generator().manual_seed(12)
    yaw = torch.rand(32, generator=rng) * 2 * math.pi
    t = torch.stack([torch.sin(yaw), torch.cos(yaw)], dim=1)
    p = _descend(-0.9 * t + 0.05 * torch.randn(32, 2, generator=rng), [t], [1.0],
                 LossConfig(direction_loss="hinge", direction_weight=direction_weight))
    assert bool(((p * t).sum(dim=1) > 0).all()) is recovers


def test_class_weights_are_normalised_to_mean_cell_weight_one() -> None:
    f = torch.tensor([0.97, 0.02, 0.004, 0.006], dtype=torch.float64)
    for power in (0.0, 0.5, 1.0):
        w = class_weights(f, power)
        assert w.shape == (K1,) and w.dtype == torch.float32
        assert float((f * w.double()).sum()) == pytest.approx(1.0, rel=1e-6)
        assert float(w[1] / w[2]) == pytest.approx(float((f[1] / f[2]) ** -power), rel=1e-5)
    torch.testing.assert_close(class_weights(f, 0.0), torch.ones(K1))
    torch.testing.assert_close(class_weights([9700, 200, 40, 60], 0.5), class_weights(f, 0.5))  # counts work
    for bad, message in [([0.9, 0.1, 0.0, 0.0], "positive"), ([[0.5, 0.5]], "1-D"), ([0.9, math.nan, 0.1], "finite")]:
        with pytest.raises(ValueError, match=message):
            class_weights(bad, 0.5)
    with pytest.raises(ValueError, match="power"):
        class_weights(f, -1.0)


def test_init_class_bias_makes_the_first_softmax_the_priors() -> None:
    priors = torch.tensor([0.95, 0.03, 0.008, 0.012])
    torch.testing.assert_close(torch.softmax(prior_logits(priors * 10), 0), priors)
    torch.manual_seed(6)
    head = AnchorFreeHead(16)
    init_class_bias(head, priors)
    out = head(torch.randn(2, 16, 6, 5) * 5)
    torch.testing.assert_close(torch.softmax(out.cls_logits, 1), priors[None, :, None, None].expand(2, K1, 6, 5),
                               atol=1e-3, rtol=0)
    with pytest.raises(ValueError, match="class channels"):
        init_class_bias(head, [0.5, 0.5])


def test_loss_config_validates() -> None:
    assert LossConfig().alpha == 0.5 and LossConfig().delta_heading == 3.0
    for bad in ({"alpha": 1.5}, {"gamma": -1.0}, {"delta_loc": 0.0}, {"class_weight_power": 2.0}, {"alhpa": 0.5}):
        with pytest.raises(ValidationError):
            LossConfig(**bad)


def test_shape_mismatch_is_a_value_error() -> None:
    _, targets = scene()
    head = random_head(torch.Generator().manual_seed(7), (1, GRID.nx, GRID.ny + 1))
    with pytest.raises(ValueError, match="do not match targets"):
        detection_loss(head, targets, LossConfig(), None)


def test_a_free_head_fits_the_targets_and_decodes_to_the_boxes() -> None:
    boxes, targets = scene()
    weights = class_weights(class_cell_counts(targets) + 1, 0.5)
    torch.manual_seed(8)
    cls = prior_logits(class_cell_counts(targets) + 1)[None, :, None, None].repeat(1, 1, GRID.nx, GRID.ny)
    cls.requires_grad_(True)
    box = (0.01 * torch.randn(1, 8, GRID.nx, GRID.ny)).requires_grad_(True)
    opt = torch.optim.Adam([cls, box], lr=0.1)
    cfg = LossConfig()
    first = None
    for _ in range(200):
        opt.zero_grad()
        terms = detection_loss(HeadOutput(cls, box), targets, cfg, weights)
        terms.total.backward()
        opt.step()
        first = terms.total.item() if first is None else first
    assert terms.total.item() < 0.05 * first
    decoded = decode_head_maps(cls.detach(), box.detach(), GRID, score_threshold=0.5)[0]
    assert len(decoded) == targets.positive.sum()
    for k in range(3):  # the three positive boxes; the ignored one gives nothing
        mine = np.linalg.norm(decoded.center[:, :2] - boxes.center[k, :2], axis=1) < 0.1
        assert mine.any() and (decoded.label[mine] == boxes.label[k]).all()
        np.testing.assert_allclose(decoded.center[mine], boxes.center[k][None].repeat(mine.sum(), 0), atol=0.05)
        np.testing.assert_allclose(decoded.size[mine], boxes.size[k][None].repeat(mine.sum(), 0), atol=0.05)
        np.testing.assert_allclose(np.angle(np.exp(1j * (decoded.yaw[mine] - boxes.yaw[k]))), 0.0, atol=0.05)
    assert not (np.linalg.norm(decoded.center[:, :2] - boxes.center[3, :2], axis=1) < 0.5).any()
