"""TimePillars with `head_skip`: the head reads the backbone's output beside the hidden state.

The oracle is PointPillars itself: a head_skip TimePillars whose encoder, backbone and head come from a
PointPillars (the head widened with zeros for the memory's channels, `transfer_weights(widen=...)`) must
compute exactly the PointPillars maps, on a reset and on a warm state; once the memory's head weights
are not zero, the history must matter and reach the memory's parameters through the loss.
"""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from registry import ConfigError
from tp_plugin.export import export
from tp_plugin.models.detectors.timepillars_config import variant_config
from tp_plugin.models.host_gates import gate_maps as host_gate_maps
from tp_plugin.models.weights import transfer_weights
from tp_plugin.registries import MODELS, load_builtins

load_builtins()


def perturbed(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Non-trivial batch norms and a memory that matters (the fresh initialisation is near identity)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, buf in model.named_buffers():
            if name.endswith("running_mean"):
                buf.copy_(0.2 * torch.randn(buf.shape, generator=gen))
            elif name.endswith("running_var"):
                buf.copy_(0.5 + torch.rand(buf.shape, generator=gen))
        for name, p in model.named_parameters():
            if "memory" in name:
                p.mul_(4.0)
    return model


def pair(seed: int = 0) -> tuple[torch.nn.Module, torch.nn.Module]:
    torch.manual_seed(seed)
    pp = perturbed(MODELS.build(MODELS.preset_config("pointpillars", "tiny")), seed).eval()
    tp = perturbed(MODELS.build(variant_config("tiny", head_skip=True)), seed + 1).eval()
    report = transfer_weights(tp, pp.state_dict(), widen=["dense.head"])
    assert not report.shape_mismatch and not report.unexpected
    assert sorted(report.widened) == [f"dense.head.{m}.weight" for m in ("cls", "loc", "rot", "size")]
    assert all(n.startswith(("dense.memory", "dense.motion", "dense.project", "aux_head")) for n in report.missing)
    return pp, tp


def clouds(steps: int, n: int = 3000, seed: int = 0) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor([-1.0, -14.0, -2.5, 0.0]), torch.tensor([27.0, 14.0, 3.0, 1.0])
    return ([lo + (hi - lo) * torch.rand(2, n, 4, generator=gen) for _ in range(steps)],
            [torch.rand(2, n, generator=gen) < 0.8 for _ in range(steps)])


def moves(steps: int) -> torch.Tensor:
    out = torch.zeros(2, steps, 6)
    out[..., 0] = out[..., 3] = 1.0
    out[..., 4] = 1.2  # 1.2 m forward a scan
    return out


def test_config_checks_the_widened_head_and_the_placement() -> None:
    cfg = variant_config("tiny", head_skip=True)
    assert cfg["head_skip"] is True and cfg["head"]["in_channels"] == 6 * 16 + 16
    model = MODELS.build(cfg)
    assert model.dense.head_skip and MODELS.build(model.config).config == model.config  # round trip
    with pytest.raises(ConfigError, match=r"head.in_channels \(16\) must be the backbone's output channels \+ "
                                          r"memory.hidden_channels \(96 \+ 16 = 112\) with head_skip"):
        MODELS.validate({**cfg, "head": {**cfg["head"], "in_channels": 16}})
    with pytest.raises(ConfigError, match="head_skip needs memory_placement 'after_backbone'"):
        MODELS.validate({**variant_config("tiny", placement="before_backbone"), "head_skip": True})
    plain = MODELS.preset_config("timepillars", "tiny")  # the default: the head reads the hidden state only
    assert MODELS.build(plain).dense.head_skip is False and plain["head"]["in_channels"] == 16


def test_from_pointpillars_it_computes_pointpillars_on_a_reset_and_on_a_warm_state() -> None:
    pp, tp = pair()
    pts, masks = clouds(4)
    with torch.no_grad():
        whole = tp(pts, masks, moves(4))  # a stream of 4 scans from a reset
        for t in range(4):
            want = pp.dense(pp.encoder(pts[t], masks[t]))
            torch.testing.assert_close(whole[t].cls_logits, want.cls_logits, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(whole[t].box, want.box, atol=1e-5, rtol=1e-5)
        assert (whole[3].cls_logits - whole[0].cls_logits).abs().max() > 1e-3  # the scans differ


def test_once_the_head_reads_the_memory_the_history_matters_and_trains_it() -> None:
    pp, tp = pair(seed=3)
    hidden = tp.dense.memory.hidden_channels
    with torch.no_grad():
        for conv in (tp.dense.head.cls, tp.dense.head.loc, tp.dense.head.size, tp.dense.head.rot):
            conv.weight[:, -hidden:] = 0.3 * torch.randn_like(conv.weight[:, -hidden:])
    pts, masks = clouds(3, seed=5)
    with torch.no_grad():
        whole = tp(pts, masks, moves(3))
        alone, _ = tp.step(pts[2], masks[2])
        state, streamed = None, []
        for t in range(3):  # streaming step by step is the whole sequence
            head, state = tp.step(pts[t], masks[t], moves(3)[:, t], state)
            streamed.append(head)
        want = pp.dense(pp.encoder(pts[2], masks[2]))
    assert (alone.cls_logits - whole[2].cls_logits).abs().max() > 1e-3
    assert (whole[2].cls_logits - want.cls_logits).abs().max() > 1e-3
    for a, b in zip(whole, streamed, strict=True):
        torch.testing.assert_close(a.cls_logits, b.cls_logits, atol=1e-5, rtol=1e-5)
    tp.train()
    out = tp.forward_train(_batch(pts, masks, moves(3)), grad_steps=2)
    loss = sum(h.cls_logits.square().mean() + h.box.square().mean() for h in out.heads) + tp.aux_loss(out)
    loss.backward()
    for name in ("dense.memory.gates.weight", "dense.memory.candidate.weight", "dense.project.0.weight",
                 "dense.backbone.blocks.0.0.weight"):
        grad = dict(tp.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name


def _batch(pts: list[torch.Tensor], masks: list[torch.Tensor], tr: torch.Tensor):
    from tp_plugin.models.protocol import SequenceBatch

    return SequenceBatch(tuple(pts), tuple(masks), tr)


def test_widen_loads_only_a_grown_input_width() -> None:
    src = {"a.weight": torch.randn(4, 3, 1, 1), "b.weight": torch.randn(4, 3, 1, 1)}
    model = torch.nn.Module()
    model.a = torch.nn.Conv2d(5, 4, 1, bias=False)  # input 3 -> 5: widened
    model.b = torch.nn.Conv2d(3, 6, 1, bias=False)  # output 4 -> 6: not a widening, refused
    before = model.b.weight.detach().clone()
    report = transfer_weights(model, src, widen=["a", "b"])
    assert report.widened == ["a.weight"] and report.transferred == ["a.weight"]
    assert report.shape_mismatch == [("b.weight", (4, 3, 1, 1), (6, 3, 1, 1))]
    torch.testing.assert_close(model.a.weight[:, :3], src["a.weight"], atol=0, rtol=0)
    assert torch.count_nonzero(model.a.weight[:, 3:]) == 0
    torch.testing.assert_close(model.b.weight, before, atol=0, rtol=0)
    x = torch.randn(1, 3, 2, 2)  # on the old inputs plus anything in the new channels, the old output
    wide = torch.cat([x, torch.randn(1, 2, 2, 2)], dim=1)
    torch.testing.assert_close(model.a(wide), torch.nn.functional.conv2d(x, src["a.weight"]))
    plain = transfer_weights(model, src)  # without widen, a grown width is a mismatch as before
    assert not plain.widened and [m[0] for m in plain.shape_mismatch] == ["a.weight", "b.weight"]
    assert "widened 1 (a.weight)" in report.summary() and report.to_dict()["widened"] == ["a.weight"]


def test_exports_lints_and_matches_torch_on_onnxruntime(tmp_path) -> None:
    _, tp = pair(seed=7)
    hidden = tp.dense.memory.hidden_channels
    with torch.no_grad():
        tp.dense.head.cls.weight[:, -hidden:] = 0.2 * torch.randn_like(tp.dense.head.cls.weight[:, -hidden:])
    result = export(tp, tmp_path / "exp", parity_steps=3, threads=1)  # FP32 and FP16 parity, the DLA lint
    assert not result.report.errors and result.manifest is not None  # export raises LintError on a failing graph
    sess = ort.InferenceSession(str(tmp_path / "exp" / "dense.onnx"), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    bev = rng.random((1, 16, 128, 128), dtype=np.float32)
    h = rng.standard_normal(tuple(tp.zero_state(1).shape)).astype(np.float32)
    t6 = moves(1)[:1, 0]
    ego = tp.make_ego_map(t6, 1).numpy()
    gates = host_gate_maps(result.manifest.runtime.motion_gates, ego[0, :6, 0, 0], ego[0, 6, :, 0], ego[0, 7, 0, :])
    names = [o.name for o in sess.get_outputs()]
    got = dict(zip(names, sess.run(None, {"bev": bev, "h_prev": h, "motion_gates": gates}), strict=True))
    with torch.no_grad():
        want = tp.dense(torch.from_numpy(bev), torch.from_numpy(h), torch.from_numpy(ego))
    np.testing.assert_allclose(got["cls_logits"], want.head.cls_logits.numpy(), atol=1e-4)
    np.testing.assert_allclose(got["box"], want.head.box.numpy(), atol=1e-4)
