"""timepillars: presets and variants build and round-trip, streaming equals the whole sequence, reset
equals a zero state, gradients reach every parameter (aux head included), prepare, aux target, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from registry import ConfigError
from tp_plugin.data.transforms import pose_from_xy_yaw, reduce_to_2d, relative_transform
from tp_plugin.data.types import BevGrid, Frame, Scan
from tp_plugin.models.detectors.timepillars import PointWindow, TimePillars
from tp_plugin.models.detectors.timepillars_config import variant_config
from tp_plugin.models.head import HeadOutput
from tp_plugin.models.occupancy import aux_occupancy_loss, previous_occupancy_target
from tp_plugin.models.protocol import RecurrentDetector, SequenceBatch
from tp_plugin.registries import MODELS, load_builtins

load_builtins()
VARIANTS = [(m, p) for m in ("conv", "interpolation", "preprocessing") for p in ("after_backbone", "before_backbone")]


def build(motion: str = "conv", placement: str = "after_backbone", seed: int = 0) -> TimePillars:
    torch.manual_seed(seed)
    model = MODELS.build(variant_config("tiny", motion, placement))
    with torch.no_grad():  # non-trivial batch norms and a memory that matters
        for name, p in model.named_parameters():
            if "memory" in name:
                p.mul_(4.0)
    return model


def clouds(steps: int, batch: int = 2, n: int = 2048, seed: int = 0) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor([-1.0, -14.0, -2.5, 0.0]), torch.tensor([27.0, 14.0, 3.0, 1.0])
    pts = [lo + (hi - lo) * torch.rand(batch, n, 4, generator=gen) for _ in range(steps)]
    return pts, [torch.rand(batch, n, generator=gen) < 0.8 for _ in range(steps)]


def transforms(batch: int, steps: int) -> torch.Tensor:
    """(B, S, 6): the ego drives 1.0-1.6 m per scan and turns a little."""
    out = np.zeros((batch, steps, 6), np.float32)
    for b in range(batch):
        for t in range(steps):
            pose = pose_from_xy_yaw(1.0 + 0.2 * (b + t % 3), 0.1 * b, 0.02 * (-1) ** t)
            out[b, t] = reduce_to_2d(relative_transform(pose, np.eye(4)))
    return torch.from_numpy(out)


@pytest.mark.parametrize("preset", ["tiny", "zod-120m"])
def test_presets_build_from_their_config_and_round_trip(preset: str) -> None:
    cfg = MODELS.preset_config("timepillars", preset)
    model = MODELS.build(cfg)
    assert model.config == cfg and json.loads(json.dumps(cfg)) == cfg
    again = MODELS.build(json.loads(json.dumps(model.config)))
    assert again.config == model.config
    assert {k: v.shape for k, v in again.state_dict().items()} == {k: v.shape for k, v in model.state_dict().items()}
    assert model.state_kind == "hidden" and not model.preprocessing and model.aux_head is not None
    assert isinstance(model, RecurrentDetector)
    head = model.head_grid
    assert model.memory_grid == head and model.zero_state(1).shape == (1, 64 if preset == "zod-120m" else 16,
                                                                      head.nx, head.ny)
    assert (head.nx, head.ny) == ((300, 200) if preset == "zod-120m" else (64, 64))


@pytest.mark.parametrize(("motion", "placement"), VARIANTS)
def test_variants_build_round_trip_and_stream_like_the_whole_sequence(motion: str, placement: str) -> None:
    model = build(motion, placement).eval()
    again = MODELS.build(model.config)
    again.load_state_dict(model.state_dict())
    again.eval()
    pts, masks = clouds(4)
    tr = transforms(2, 4)
    with torch.no_grad():
        whole = model(pts, masks, tr)
        state, steps = None, []
        for t in range(4):
            head, state = again.step(pts[t], masks[t], tr[:, t], state)
            steps.append(head)
    assert len(whole) == 4 and all(isinstance(h, HeadOutput) for h in whole)
    assert whole[0].cls_logits.shape == (2, 4, 64, 64) and whole[0].box.shape == (2, 8, 64, 64)
    for a, b in zip(whole, steps, strict=True):
        torch.testing.assert_close(a.cls_logits, b.cls_logits, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(a.box, b.box, atol=1e-5, rtol=1e-5)
    assert isinstance(state, PointWindow if motion == "preprocessing" else torch.Tensor)
    # the history matters: the last scan alone (a reset) gives other maps
    with torch.no_grad():
        alone, _ = model.step(pts[3], masks[3])
    assert (alone.cls_logits - whole[3].cls_logits).abs().max() > 1e-4


@pytest.mark.parametrize("motion", ["conv", "interpolation"])
def test_reset_equals_feeding_a_zero_state_through_the_same_graph(motion: str) -> None:
    model = build(motion).eval()
    pts, masks = clouds(1)
    with torch.no_grad():
        reset, h = model.step(pts[0], masks[0], None, None)
        bev = model.encoder(pts[0], masks[0])
        for t6 in (None, transforms(2, 1)[:, 0]):  # the transform does not matter for a zero state
            out = model.dense(bev, model.zero_state(2), model.make_ego_map(t6, 2))
            torch.testing.assert_close(out.head.cls_logits, reset.cls_logits, atol=0, rtol=0)
            torch.testing.assert_close(out.hidden, h, atol=0, rtol=0)
        zero_in, _ = model.step(pts[0], masks[0], transforms(2, 1)[:, 0], model.zero_state(2))
    torch.testing.assert_close(zero_in.box, reset.box, atol=0, rtol=0)


@pytest.mark.parametrize("placement", ["after_backbone", "before_backbone"])
def test_gradients_reach_every_trainable_parameter_with_the_aux_loss(placement: str) -> None:
    model = build("conv", placement).train()
    pts, masks = clouds(3, batch=2)
    out = model.forward_train(SequenceBatch(tuple(pts), tuple(masks), transforms(2, 3)))
    side = 64 if placement == "after_backbone" else 128
    assert len(out.heads) == 3 and len(out.aux_logits) == len(out.aux_targets) == 2
    assert out.aux_logits[0].shape == out.aux_targets[0].shape == (2, 1, side, side)
    assert 0 < float(out.aux_targets[0].mean()) < 1
    det = sum(h.cls_logits.logsumexp(1).mean() + h.box.square().mean() for h in out.heads)
    (det + model.aux_loss(out)).backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert not missing, missing
    assert any(n.startswith("aux_head.") for n, _ in model.named_parameters())


@pytest.mark.parametrize("motion", ["interpolation", "preprocessing"])
def test_other_variants_have_no_aux_task(motion: str) -> None:
    model = build(motion)
    pts, masks = clouds(2)
    out = model.forward_train(SequenceBatch(tuple(pts), tuple(masks), transforms(2, 2)))
    assert model.aux_head is None and out.aux_logits == () and float(model.aux_loss(out)) == 0.0


@pytest.mark.parametrize("motion", ["conv", "preprocessing"])
def test_truncated_warm_up_gives_the_full_sequence_maps_and_grads_only_on_the_keyframe(motion: str) -> None:
    model = build(motion).eval()
    pts, masks = clouds(4)
    batch = SequenceBatch(tuple(pts), tuple(masks), transforms(2, 4) if motion == "conv" else None)
    if motion == "preprocessing":  # as prepare gives it: one window already in the key frame
        model.num_scans = 4
        batch = SequenceBatch(tuple(pts), tuple(masks), torch.tensor([1.0, 0, 0, 1, 0, 0]).repeat(2, 4, 1))
    with torch.no_grad():
        full = model.forward_train(batch, grad_steps=None)
    cut = model.forward_train(batch, grad_steps=1)
    assert len(full.heads) == 4 and len(cut.heads) == 1
    torch.testing.assert_close(cut.heads[0].cls_logits, full.heads[-1].cls_logits, atol=1e-5, rtol=1e-5)
    cut.heads[0].cls_logits.sum().backward()  # the keyframe pass carries gradients
    assert model.encoder.linear.weight.grad is not None
    if motion == "conv":
        torch.testing.assert_close(cut.state, full.state, atol=1e-5, rtol=1e-5)
        assert len(cut.aux_logits) == 1  # the keyframe's compensated state, supervised by scan 3


def test_forward_train_continues_from_a_given_state_like_the_stream() -> None:
    model = build("conv").eval()
    pts, masks = clouds(4)
    tr = transforms(2, 4)
    with torch.no_grad():
        first = model.forward_train(SequenceBatch(tuple(pts[:2]), tuple(masks[:2]), tr[:, :2]))
        rest = model.forward_train(SequenceBatch(tuple(pts[2:]), tuple(masks[2:]), tr[:, 2:]), state=first.state)
        whole = model(pts, masks, tr)
    torch.testing.assert_close(rest.heads[-1].box, whole[-1].box, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="SequenceBatch"):
        model.forward_train((pts, masks))
    with pytest.raises(ValueError, match="grad_steps"):
        model.forward_train(SequenceBatch(tuple(pts), tuple(masks), tr), grad_steps=0)


def test_previous_occupancy_target_against_a_hand_computation() -> None:
    pillar = BevGrid((0.0, 25.6), (-12.8, 12.8), (-3.0, 5.0), 0.2)
    memory = pillar.downsampled(2)
    pts = torch.tensor([[[5.0, 1.0, 0.0, 0.5], [10.1, -3.3, 1.0, 0.5], [30.0, 0.0, 0.0, 0.5],  # 3rd: unseen
                         [8.0, 2.0, 9.0, 0.5], [0.3, 0.3, 0.0, 0.5], [6.0, 6.0, 0.0, 0.5]]])
    mask = torch.tensor([[True, True, True, True, True, False]])
    t6 = torch.from_numpy(reduce_to_2d(relative_transform(pose_from_xy_yaw(2.0, 0.0, 0.1), np.eye(4))))[None]
    got = previous_occupancy_target(pts, mask, t6, pillar, memory)
    want = np.zeros((1, 1, 64, 64), np.float32)
    rel = relative_transform(pose_from_xy_yaw(2.0, 0.0, 0.1), np.eye(4))
    for x, y in ((5.0, 1.0), (10.1, -3.3)):  # seen (in range, valid); the one at x=0.3 moves behind the ego
        q = rel @ np.array([x, y, 0.0, 1.0])
        i, j = int(np.floor(q[0] / 0.4)), int(np.floor((q[1] + 12.8) / 0.4))
        if 0 <= i < 64 and 0 <= j < 64:
            want[0, 0, i, j] = 1
    assert want.sum() == 2
    np.testing.assert_array_equal(got.numpy(), want)


def test_aux_loss_is_class_balanced_bce() -> None:
    logits = torch.tensor([[[[2.0, -1.0], [0.5, -3.0]]]])
    target = torch.tensor([[[[1.0, 0.0], [0.0, 0.0]]]])
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="none").flatten()
    want = 0.5 * (bce[0] + bce[1:].mean())
    torch.testing.assert_close(aux_occupancy_loss(logits, target), want)
    torch.testing.assert_close(aux_occupancy_loss(logits, torch.zeros_like(target)),
                               torch.nn.functional.binary_cross_entropy_with_logits(logits, torch.zeros_like(target)))
    with pytest.raises(ValueError, match="shapes differ"):
        aux_occupancy_loss(logits, target[..., :1])


def test_prepare_builds_sequences_from_frames() -> None:
    rng = np.random.default_rng(0)

    def scan(t: float, x: float) -> Scan:
        pts = np.c_[rng.uniform(0, 25, 3000), rng.uniform(-12, 12, 3000), rng.uniform(-2, 3, 3000),
                    rng.uniform(0, 1, 3000)]
        return Scan(pts.astype(np.float32), t, pose_from_xy_yaw(x, 0.0, 0.01 * x))

    frames = [Frame(scan(1.0, 3.0), [scan(0.9, 2.0), scan(0.8, 1.0), scan(0.7, 0.0)]),
              Frame(scan(1.0, 5.0), [scan(0.9, 4.0), scan(0.8, 3.0)])]
    conv = build("conv")
    batch = conv.prepare(frames)
    assert len(batch.points) == 3 and batch.points[0].shape == (2, conv.n_points, 4)
    assert batch.transforms.shape == (2, 3, 6)
    want = reduce_to_2d(relative_transform(frames[0].key.pose, frames[0].past[0].pose))
    np.testing.assert_allclose(batch.transforms[0, 2].numpy(), want, atol=1e-6)
    np.testing.assert_allclose(batch.transforms[:, 0].numpy(), [[1, 0, 0, 1, 0, 0]] * 2)
    pre_model = build("preprocessing").eval()
    pre = pre_model.prepare(frames, num_scans=2)
    assert len(pre.points) == 2 and torch.equal(pre.transforms, torch.tensor([[1.0, 0, 0, 1, 0, 0]]).repeat(2, 2, 1))
    with torch.no_grad():  # one run over the prepared window (the fast path) equals stepping through it
        fast = pre_model(pre.points, pre.masks, pre.transforms)
        _, state = pre_model.step(pre.points[0], pre.masks[0])
        last, _ = pre_model.step(pre.points[1], pre.masks[1], pre.transforms[:, 1], state)
    torch.testing.assert_close(fast[-1].cls_logits, last.cls_logits, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        heads = conv(batch.points, batch.masks, batch.transforms)
    assert torch.isfinite(heads[-1].cls_logits).all()


def test_bad_inputs_and_configs_give_clear_errors() -> None:
    model = build("conv").eval()
    pts, masks = clouds(2)
    with pytest.raises(ValueError, match=r"transform6 must have shape \(2, 6\)"):
        model.step(pts[1], masks[1], torch.zeros(2, 4), model.zero_state(2))
    with pytest.raises(ValueError, match=r"transforms must have shape \(B, S, 6\)"):
        model(pts, masks, torch.zeros(2, 3, 6))
    with pytest.raises(ValueError, match=r"points must have shape \(B, N, 4\)"):
        model.step(torch.zeros(2, 10, 3), torch.ones(2, 10, dtype=torch.bool))
    with pytest.raises(ValueError, match="state must be None or the hidden map"):
        model.step(pts[0], masks[0], None, PointWindow((), ()))
    empty_out, _ = model.step(torch.zeros(1, 64, 4), torch.zeros(1, 64, dtype=torch.bool))
    assert torch.isfinite(empty_out.cls_logits).all()
    assert (empty_out.cls_logits.argmax(1) == 0).all()  # an empty cloud: all background
    cfg = MODELS.preset_config("timepillars", "tiny")
    with pytest.raises(ConfigError, match=r"motion\.channels \(8\) must equal memory\.hidden_channels \(16\)"):
        MODELS.build({**cfg, "motion": {**cfg["motion"], "channels": 8}})
    with pytest.raises(ConfigError, match=r"head\.in_channels \(96\) must equal memory\.hidden_channels"):
        MODELS.build({**cfg, "head": {**cfg["head"], "in_channels": 96}})
    with pytest.raises(ConfigError, match="max_shift_cells"):
        MODELS.build({**cfg, "memory_placement": "before_backbone", "head": {**cfg["head"], "in_channels": 96}})
    with pytest.raises(ConfigError, match=r"motion\.x_range \(\[0\.0, 120\.0\]\) is no longer a setting: the "
                                          r"interpolation warp works on the memory grid \(x_range \(0\.0, 25\.6\)\)"):
        MODELS.build({**cfg, "motion": {"type": "interpolation", "channels": 16, "x_range": [0.0, 120.0]}})
