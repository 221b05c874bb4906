"""pointpillars and mf_pointpillars: presets, round trips, forward contract, gradients, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from registry import ConfigError
from tp_plugin.data.transforms import pose_from_xy_yaw
from tp_plugin.data.types import Frame, Scan
from tp_plugin.models.head import HeadOutput
from tp_plugin.postprocess.pipeline import postprocess
from tp_plugin.registries import MODELS

NAMES = ("pointpillars", "mf_pointpillars")
PRESETS = ("tiny", "zod-120m")


def tiny(name: str) -> torch.nn.Module:
    torch.manual_seed(0)
    return MODELS.build(MODELS.preset_config(name, "tiny"))


def scene(rng: np.random.Generator, n: int, t: float = 0.0, pose: np.ndarray | None = None) -> Scan:
    pts = np.c_[rng.uniform(-2, 30, n), rng.uniform(-15, 15, n), rng.uniform(-2, 3, n), rng.uniform(0, 1, n)]
    return Scan(pts.astype(np.float32), t, np.eye(4) if pose is None else pose)


def frame(rng: np.random.Generator, n: int = 4000) -> Frame:
    key = scene(rng, n, 1.0, pose_from_xy_yaw(2.0, 0.0, 0.0))
    past = [scene(rng, n, 1.0 - 0.1 * k, pose_from_xy_yaw(2.0 - 0.1 * k, 0.0, 0.0)) for k in (1, 2)]
    return Frame(key, past)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("preset", PRESETS)
def test_presets_build_and_round_trip(name: str, preset: str) -> None:
    cfg = MODELS.preset_config(name, preset)
    model = MODELS.build(cfg)
    assert model.config == cfg
    again = MODELS.build(json.loads(json.dumps(model.config)))
    assert again.config == model.config
    shapes = {k: v.shape for k, v in model.state_dict().items()}
    assert shapes == {k: v.shape for k, v in again.state_dict().items()}
    c = 64 if preset == "zod-120m" else 16
    lw = (600, 400) if preset == "zod-120m" else (128, 128)
    assert (model.grid.nx, model.grid.ny) == lw and model.encoder.out_channels == c
    assert (model.head_grid.nx, model.head_grid.ny) == (lw[0] // 2, lw[1] // 2)
    assert model.head_grid.cell_size == pytest.approx(0.4)
    assert model.n_points == (200_000 if preset == "zod-120m" else 16_384)
    assert model.point_dims == (5 if name == "mf_pointpillars" else 4)
    assert model.num_scans == (3 if name == "mf_pointpillars" else 1) and model.state_kind == "none"


@pytest.mark.parametrize("name", NAMES)
def test_forward_equals_dense_of_encoder_and_shapes(name: str) -> None:
    model = tiny(name).eval()
    points, mask = model.prepare([frame(np.random.default_rng(1)), frame(np.random.default_rng(2))])
    assert points.shape == (2, 16_384, model.point_dims) and points.dtype == torch.float32
    assert mask.shape == (2, 16_384) and mask.dtype == torch.bool
    with torch.no_grad():
        out = model(points, mask)
        split = model.dense(model.encoder(points, mask))
    assert isinstance(out, HeadOutput)
    assert out.cls_logits.shape == (2, 4, 64, 64) and out.box.shape == (2, 8, 64, 64)
    assert torch.equal(out.cls_logits, split.cls_logits) and torch.equal(out.box, split.box)


@pytest.mark.parametrize("name", NAMES)
def test_gradients_reach_every_trainable_parameter(name: str) -> None:
    model = tiny(name).train()
    points, mask = model.prepare([frame(np.random.default_rng(3)), frame(np.random.default_rng(4))],
                                 training=True, rng=np.random.default_rng(0))
    out = model(points, mask)
    w = torch.randn_like(out.box)
    loss = torch.nn.functional.cross_entropy(out.cls_logits, torch.randint(0, 4, (2, 64, 64))) + (out.box * w).mean()
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert not missing


@pytest.mark.parametrize("name", NAMES)
def test_empty_cloud_gives_all_background(name: str) -> None:
    model = tiny(name).eval()
    empty = Scan(np.zeros((0, 4), np.float32), 1.0, np.eye(4))
    far = Scan(np.array([[500.0, 0, 0, 1], [np.nan, 1, 1, 1]], np.float32), 1.0, np.eye(4))
    points, mask = model.prepare([Frame(empty), Frame(far, [empty])])
    assert not mask.any()
    with torch.no_grad():
        assert (model.encoder(points, mask) == 0).all()
        out = model(points, mask)
    assert torch.isfinite(out.cls_logits).all() and torch.isfinite(out.box).all()
    assert (out.cls_logits.argmax(dim=1) == 0).all()
    assert all(len(b) == 0 for b in postprocess(out.cls_logits, out.box, model.head_grid))


def test_more_than_n_points_are_subsampled() -> None:
    model = tiny("pointpillars").eval()
    rng = np.random.default_rng(5)
    big = Frame(scene(rng, 50_000))
    p1, m1 = model.prepare([big])
    p2, _ = model.prepare([big])
    assert p1.shape == (1, 16_384, 4) and m1.all()
    assert torch.equal(p1, p2)  # deterministic in evaluation
    pt, _ = model.prepare([big], training=True, rng=np.random.default_rng(0))
    assert not torch.equal(pt, p1)
    with torch.no_grad():
        assert model(p1, m1).cls_logits.shape == (1, 4, 64, 64)


@pytest.mark.parametrize("name", NAMES)
def test_bad_inputs_name_the_expected_shape(name: str) -> None:
    model = tiny(name)
    d = model.point_dims
    ok_mask = torch.ones(1, 100, dtype=torch.bool)
    with pytest.raises(ValueError, match=rf"\(B, N, {d}\) float32"):
        model(torch.zeros(100, d), ok_mask[0])
    with pytest.raises(ValueError, match=rf"\(B, N, {d}\) float32.*float64"):
        model(torch.zeros(1, 100, d, dtype=torch.float64), ok_mask)
    with pytest.raises(ValueError, match=rf"\(B, N, {d}\)"):
        model(torch.zeros(1, 100, d + 1), ok_mask)
    with pytest.raises(ValueError, match=r"mask must have shape \(B, N\)"):
        model(torch.zeros(1, 100, d), torch.ones(1, 99, dtype=torch.bool))


def test_config_errors_are_clear() -> None:
    with pytest.raises(ConfigError, match=r"not a whole number of 0\.2 m cells"):
        MODELS.build({"type": "pointpillars", "encoder": {"type": "dynamic_pillars", "x_range": [0, 120.1]}})
    with pytest.raises(ConfigError, match="not divisible by the backbone's total stride 8"):
        MODELS.build({"type": "pointpillars", "encoder": {"type": "dynamic_pillars", "x_range": [0, 120.4]}})
    with pytest.raises(ConfigError, match=r"backbone.in_channels \(64\) must equal encoder.out_channels \(16\)"):
        MODELS.build({"type": "pointpillars", "encoder": {"type": "dynamic_pillars", "out_channels": 16}})
    with pytest.raises(ConfigError, match=r"head.in_channels \(96\) must equal the backbone"):
        MODELS.build({"type": "pointpillars", "head": {"type": "anchor_free_head", "in_channels": 96}})
    with pytest.raises(ConfigError, match="point_dims must be 5"):
        MODELS.build({"type": "mf_pointpillars", "encoder": {"type": "dynamic_pillars"}})
    with pytest.raises(ConfigError, match="point_dims must be 4"):
        MODELS.build({"type": "pointpillars", "encoder": {"type": "dynamic_pillars", "point_dims": 5}})
    with pytest.raises(ConfigError, match=r"model.backbone.layer_num.*layer_nums"):
        MODELS.build({"type": "pointpillars", "backbone": {"type": "pointpillars_backbone", "layer_num": [1]}})
    with pytest.raises(ConfigError, match="num_scans"):
        MODELS.build({"type": "mf_pointpillars", "num_scans": 1})
