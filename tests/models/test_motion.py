"""Ego-motion compensation: the ego map, the interpolation warp's exact geometry, the conv variant's
graph (DLA ops only, equal eager/export forms, exact analytic geometry, learns), and the registry."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

from registry import ConfigError, RegistryError
from tp_plugin.data.transforms import pose_from_xy_yaw, reduce_to_2d, relative_transform
from tp_plugin.data.types import BevGrid
from tp_plugin.models.motion import (
    EGO_CHANNELS,
    BilinearWarp,
    ConvMotion,
    NoWarp,
    denormalise_transform6,
    identity_transform6,
    make_ego_map,
    normalise_transform6,
    required_shift_cells,
)
from tp_plugin.models.shift_warp import ShiftStage, axis_reach, cbuf_banks, dla_chunk_channels, export_form, plan_axis
from tp_plugin.models.warp_study import blob_warp_batch, random_crop, relative_warp_error, train_warp
from tp_plugin.registries import MOTION, load_builtins

load_builtins()
GRID = BevGrid((0.0, 25.6), (-12.8, 12.8), (-3.0, 5.0), 0.4)  # 64 x 64 memory grid (tiny preset)


def motion6(forward: float, lateral: float, yaw: float) -> torch.Tensor:
    """(1, 6) T(t-1 -> t) when the ego moves by (forward, lateral, yaw) in the previous frame."""
    rel = relative_transform(pose_from_xy_yaw(forward, lateral, yaw), np.eye(4))
    return torch.from_numpy(reduce_to_2d(rel))[None]


def blob(grid: BevGrid, x: float, y: float, sigma_cells: float = 1.5, channels: int = 3) -> torch.Tensor:
    """A Gaussian blob at (x, y) metres, with a different amplitude per channel."""
    xs = grid.x_range[0] + (torch.arange(grid.nx) + 0.5) * grid.cell_size
    ys = grid.y_range[0] + (torch.arange(grid.ny) + 0.5) * grid.cell_size
    g = torch.exp(-((xs[:, None] - x) ** 2 + (ys[None] - y) ** 2) / (2 * (sigma_cells * grid.cell_size) ** 2))
    return torch.stack([g * (k + 1) for k in range(channels)])[None]


def centroid(h: torch.Tensor, grid: BevGrid) -> tuple[float, float]:
    """Mass centre (metres) of channel 0."""
    w = h[0, 0].clamp(min=0)
    xs = grid.x_range[0] + (torch.arange(grid.nx) + 0.5) * grid.cell_size
    ys = grid.y_range[0] + (torch.arange(grid.ny) + 0.5) * grid.cell_size
    return float((w.sum(1) * xs).sum() / w.sum()), float((w.sum(0) * ys).sum() / w.sum())


def warps() -> dict[str, torch.nn.Module]:
    return {"interpolation": BilinearWarp(3, GRID), "conv (analytic)": ConvMotion(3, init_cell_size=0.4).eval()}


def test_ego_map_layout_and_normalisation() -> None:
    t6 = torch.cat([motion6(2.5, 0.2, 0.02), identity_transform6(1)])
    ego = make_ego_map(t6, GRID)
    assert ego.shape == (2, len(EGO_CHANNELS), 64, 64) and ego.dtype == torch.float32
    norm = normalise_transform6(t6)
    torch.testing.assert_close(ego[:, :6], norm[:, :, None, None].expand(2, 6, 64, 64))
    assert torch.equal(ego[1, :6], torch.zeros(6, 64, 64))  # no motion: zeros
    assert norm[0].abs().max() < 1.5  # order 1 in the ZOD-like range (FP16-friendly)
    torch.testing.assert_close(denormalise_transform6(norm), t6, atol=1e-6, rtol=0)
    torch.testing.assert_close(ego[0, 6, :, 0], (0.2 + 0.4 * torch.arange(64)) / 50)  # x centres / 50 m
    torch.testing.assert_close(ego[0, 7, 0, :], (-12.6 + 0.4 * torch.arange(64)) / 50)
    with pytest.raises(ValueError, match=r"\(B, 6\)"):
        make_ego_map(torch.zeros(1, 4), GRID)
    with pytest.raises(ValueError, match="finite"):
        make_ego_map(torch.full((1, 6), float("nan")), GRID)


@pytest.mark.parametrize("name", ["interpolation", "conv (analytic)"])
def test_known_translation_moves_features_by_exactly_that_many_cells(name: str) -> None:
    warp = warps()[name]
    torch.manual_seed(0)
    h = torch.zeros(1, 3, 64, 64)
    h[:, :, 30:33, 20:24] = torch.rand(1, 3, 3, 4) + 0.5
    # ego drives 1.2 m forward and 0.8 m left: static features move 3 cells towards -x and 2 towards -y
    with torch.no_grad():
        out = warp(h, make_ego_map(motion6(1.2, 0.8, 0.0), GRID))
    want = torch.zeros_like(h)
    want[:, :, 27:30, 18:22] = h[:, :, 30:33, 20:24]
    torch.testing.assert_close(out, want, atol=1e-4, rtol=0)


@pytest.mark.parametrize("name", ["interpolation", "conv (analytic)"])
def test_known_yaw_rotates_features_about_the_ego(name: str) -> None:
    warp = warps()[name]
    x, y, yaw = 20.0, 6.0, 0.05  # the ego turns left by 0.05 rad: a static point rotates by -0.05 about it
    with torch.no_grad():
        out = warp(blob(GRID, x, y), make_ego_map(motion6(0.0, 0.0, yaw), GRID))
    c, s = np.cos(-yaw), np.sin(-yaw)
    want = (c * x - s * y, s * x + c * y)
    got = centroid(out, GRID)
    assert np.hypot(want[0] - x, want[1] - y) > 2.5 * GRID.cell_size  # a real move (~2.6 cells)
    assert abs(got[0] - want[0]) < 0.1 * GRID.cell_size and abs(got[1] - want[1]) < 0.1 * GRID.cell_size
    assert out[0, 0].max() > 0.8  # moved, not smeared


def test_conv_graph_with_analytic_displacement_matches_interpolation_on_random_maps() -> None:
    gen = torch.Generator().manual_seed(0)
    far = BevGrid((80.0, 105.6), (-12.8, 12.8), (-3.0, 5.0), 0.4)  # far from the ego: rotation shifts ~3 cells
    batch = blob_warp_batch(far, 4, 3, gen)
    with torch.no_grad():
        conv = ConvMotion(3, init_cell_size=0.4).eval()(batch.prev, batch.ego_map)
        interp = BilinearWarp(3, far)(batch.prev, batch.ego_map)
    err_conv = relative_warp_error(conv, batch.target, batch.valid)
    err_interp = relative_warp_error(interp, batch.target, batch.valid)
    err_none = relative_warp_error(batch.prev, batch.target, batch.valid)
    assert err_none > 1.0 and err_interp < 0.2 and err_conv < 0.25


def test_conv_learns_the_warp_alone_and_clearly_beats_no_warp() -> None:
    """A tiny version of benchmarks/bench_motion_warp.py: trained from no warp on ZOD-like motion."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    full = BevGrid().downsampled(2)  # crops anywhere on the zod-120m memory grid: shifts up to ~11 cells
    conv = ConvMotion(2)
    losses = train_warp(conv, full, steps=300, gen=gen, crop=40, batch=8, channels=2, lr=0.15)
    assert np.mean(losses[-30:]) < 0.5 * np.mean(losses[:10])
    errs: dict[str, list[float]] = {"conv": [], "none": []}
    with torch.no_grad():
        for _ in range(4):
            b = blob_warp_batch(random_crop(full, 40, gen), 4, 2, gen, margin_cells=4)
            errs["conv"].append(relative_warp_error(conv(b.prev, b.ego_map), b.target, b.valid))
            errs["none"].append(relative_warp_error(b.prev, b.target, b.valid))
    assert np.mean(errs["none"]) > 1.0
    assert np.mean(errs["conv"]) < 0.6 * np.mean(errs["none"]), errs


def test_every_variant_keeps_a_zero_state_zero() -> None:
    ego = make_ego_map(motion6(2.8, -0.3, -0.025), GRID)
    zero = torch.zeros(1, 3, 64, 64)
    for warp in [*warps().values(), ConvMotion(3), NoWarp(3)]:
        with torch.no_grad():
            assert torch.equal(warp(zero, ego), zero)


def test_eager_and_exported_forms_agree_and_chunks_change_nothing() -> None:
    torch.manual_seed(0)
    h, gates = torch.randn(2, 8, 20, 24), torch.rand(2, 5, 20, 24)
    for axis in ("x", "y"):
        stage = ShiftStage(8, axis, 4, 2)
        chunked = ShiftStage(8, axis, 4, 2, chunk_channels=2)
        eager = stage(h, gates)
        torch.testing.assert_close(stage._forward_conv(h, gates), eager, atol=1e-6, rtol=0)
        torch.testing.assert_close(chunked._forward_conv(h, gates), eager, atol=1e-6, rtol=0)
        shift = 8  # tap 0 reads offset -8: out[i] = h[i - 8]
        one_hot = torch.zeros_like(gates)
        one_hot[:, 0] = 1
        out = stage(h, one_hot)
        if axis == "x":
            torch.testing.assert_close(out[:, :, shift:], h[:, :, :-shift])
        else:
            torch.testing.assert_close(out[..., shift:], h[..., :-shift])
    warp = ConvMotion(8, init_cell_size=0.4, chunk_channels=4).eval()
    h = torch.randn(2, 8, 64, 64)
    ego = make_ego_map(torch.cat([motion6(2.9, 0.4, 0.03), motion6(0.7, -0.2, -0.01)]), GRID)
    with torch.no_grad():
        eager = warp(h, ego)
        with export_form():
            exported = warp(h, ego)
    torch.testing.assert_close(exported, eager, atol=1e-4 * float(eager.abs().max()), rtol=0)


def test_conv_variant_exports_to_dla_ops_only(tmp_path) -> None:
    import onnx
    import onnxruntime as ort

    grid = BevGrid((40.0, 46.4), (0.0, 6.4), (-3.0, 5.0), 0.4)
    warp = ConvMotion(2, init_cell_size=0.4).eval()
    h, ego = torch.randn(1, 2, 16, 16), make_ego_map(motion6(2.0, 0.1, 0.02), grid)
    path = tmp_path / "motion.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(warp, (h, ego), str(path), dynamo=True, opset_version=18, external_data=False,
                          input_names=["h_prev", "ego_map"], output_names=["h"], verbose=False)
    ops = {n.op_type for n in onnx.load(str(path)).graph.node}
    assert ops <= {"Conv", "Relu", "Mul", "Add", "Concat"}, ops
    h2 = torch.randn(1, 2, 16, 16)
    got = ort.InferenceSession(str(path)).run(None, {"h_prev": h2.numpy(), "ego_map": ego.numpy()})[0]
    with torch.no_grad():
        want = warp(h2, ego).numpy()
    np.testing.assert_allclose(got, want, atol=1e-4 * np.abs(want).max(), rtol=0)


def test_stage_plan_reach_and_kernels() -> None:
    for m in (1, 3, 5, 9, 11, 17, 21, 40):
        plan = plan_axis(m)
        assert axis_reach(plan) >= m
        assert all(2 * r * s + 1 <= 17 for s, r in plan)  # DLA: kernel <= 32; 17 rows pass CBUF at 64 ch x 200
    assert plan_axis(11) == ((4, 2), (1, 3))
    assert cbuf_banks(64, 200, 17) == 15 and cbuf_banks(64, 400, 17) == 28  # the DLA CBUF formula (16 max)
    assert dla_chunk_channels(64, 200, 11) is None and dla_chunk_channels(64, 400, 21) == 32
    assert required_shift_cells(BevGrid().downsampled(2)) == 11  # zod-120m memory grid
    assert required_shift_cells(GRID) == 9  # tiny
    assert required_shift_cells(BevGrid()) == 21  # zod-120m pillar grid (memory before the backbone)
    with pytest.raises(ValueError, match="max_shift_cells"):
        plan_axis(0)


def test_registry_variants_build_validate_and_round_trip() -> None:
    for cfg in ({"type": "conv", "channels": 8, "max_shift_cells": 9, "chunk_channels": 4},
                {"type": "interpolation", "channels": 8},
                {"type": "preprocessing", "channels": 8}):
        module = MOTION.build(cfg)
        assert module.channels == 8
        again = MOTION.build(json.loads(json.dumps(module.config)))
        assert again.config == module.config
        assert again.state_dict().keys() == module.state_dict().keys()
    assert MOTION.build({"type": "preprocessing", "channels": 8}).needs_point_window
    with pytest.raises(ConfigError, match="chunk_channels"):
        MOTION.build({"type": "conv", "channels": 8, "chunk_channels": 3})
    with pytest.raises(RegistryError, match="unknown motion type 'interp'; did you mean 'interpolation'"):
        MOTION.build({"type": "interp"})
