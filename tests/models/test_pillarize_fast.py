"""The encoder's eval fast path (folded batch norm, per-pillar reductions) against a brute-force per-pillar
float64 loop, the static-shape graph path (the one training and the ONNX export run) and training mode."""

from __future__ import annotations

import warnings
from collections import defaultdict

import numpy as np
import pytest
import torch

from tp_plugin.data.types import BevGrid
from tp_plugin.models.encoder import PillarFeatureEncoder

GRID = BevGrid((0.0, 6.4), (-3.2, 3.2), (-3.0, 5.0), 0.2)  # 32 x 32 cells


def cloud(rng: np.random.Generator, n: int, point_dims: int = 4) -> np.ndarray:
    """Points in shared random cells, some exactly on cell borders, plus out-of-range and NaN rows."""
    cells = rng.integers(0, [GRID.nx, GRID.ny], size=(max(1, n // 6), 2))
    pick = cells[rng.integers(0, len(cells), size=n)]
    x = GRID.x_range[0] + (pick[:, 0] + rng.uniform(0, 1, n)) * GRID.cell_size
    y = GRID.y_range[0] + (pick[:, 1] + rng.uniform(0, 1, n)) * GRID.cell_size
    border = rng.uniform(size=n) < 0.05
    x[border] = GRID.x_range[0] + pick[border, 0] * GRID.cell_size
    cols = [x, y, rng.uniform(-2.9, 4.9, n), rng.uniform(0, 1, n)] + [rng.uniform(0, 0.3, n)] * (point_dims - 4)
    pts = np.stack(cols, axis=1).astype(np.float32)
    junk = rng.choice(n, size=n // 10, replace=False)
    pts[junk[0::3], 0] = 40.0
    pts[junk[1::3], 1] = np.nan
    pts[junk[2::3], 3] = np.inf
    return pts


def encoder(point_dims: int = 4, center_z: bool = False, channels: int = 8, seed: int = 0) -> PillarFeatureEncoder:
    """An eval-mode encoder with non-trivial weights and batch-norm statistics, as after training."""
    torch.manual_seed(seed)
    enc = PillarFeatureEncoder(GRID, point_dims, channels, center_z).eval()
    with torch.no_grad():
        torch.nn.init.normal_(enc.linear.weight)
        enc.norm.running_mean.uniform_(-1, 1)
        enc.norm.running_var.uniform_(0.5, 2)
        enc.norm.weight.uniform_(0.5, 1.5)
        enc.norm.bias.uniform_(-0.5, 0.5)
    return enc


def batch(seed: int, b: int, n: int, point_dims: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    pts = torch.from_numpy(np.stack([cloud(rng, n, point_dims) for _ in range(b)]))
    return pts, torch.from_numpy(rng.uniform(size=(b, n)) < 0.85)


def brute_force(enc: PillarFeatureEncoder, pts: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, L, W) by a per-pillar loop in float64: decorate, Linear, eval BatchNorm, ReLU, max."""
    p = pts.astype(np.float64)
    g, center_z = enc.grid, enc.pillarizer.center_z
    cs = np.float32(g.cell_size)
    x32, y32 = pts[:, 0].astype(np.float32), pts[:, 1].astype(np.float32)
    with np.errstate(invalid="ignore"):
        ok = mask & np.isfinite(p).all(axis=1)
        ok &= (p[:, 0] >= g.x_range[0]) & (p[:, 0] < g.x_range[1]) & (p[:, 1] >= g.y_range[0])
        ok &= (p[:, 1] < g.y_range[1]) & (p[:, 2] >= g.z_range[0]) & (p[:, 2] < g.z_range[1])
    groups: dict[tuple[int, int], list[int]] = defaultdict(list)
    for k in np.flatnonzero(ok):  # the cell exactly as float32 computes it, so border points agree
        i = int(np.floor((x32[k] - np.float32(g.x_range[0])) / cs))
        j = int(np.floor((y32[k] - np.float32(g.y_range[0])) / cs))
        groups[(min(i, g.nx - 1), min(j, g.ny - 1))].append(int(k))
    w = enc.linear.weight[:, :, 0].detach().double().numpy()
    norm = enc.norm
    scale = (norm.weight / torch.sqrt(norm.running_var + norm.eps)).detach().double().numpy()
    shift = (norm.bias.detach().double() - norm.running_mean.double() * torch.from_numpy(scale)).numpy()
    out = np.zeros((w.shape[0], g.nx, g.ny))
    z_mid = 0.5 * (g.z_range[0] + g.z_range[1])
    for (i, j), ids in groups.items():
        centre = np.array([g.x_range[0] + (i + 0.5) * g.cell_size, g.y_range[0] + (j + 0.5) * g.cell_size, z_mid])
        mean = p[ids, :3].mean(axis=0)
        feats = np.concatenate([p[ids], (p[ids, :3] - centre)[:, : 3 if center_z else 2], p[ids, :3] - mean], 1)
        out[:, i, j] = np.maximum(feats @ w.T * scale + shift, 0).max(axis=0)
    return out


@pytest.mark.parametrize(("point_dims", "center_z"), [(4, False), (5, True)])
def test_fast_path_matches_brute_force_per_pillar_loop(point_dims: int, center_z: bool) -> None:
    enc = encoder(point_dims, center_z)
    pts, mask = batch(1, 2, 700, point_dims)
    assert enc.uses_fast_path()
    with torch.no_grad():
        bev = enc(pts, mask)
    assert bev.shape == (2, 8, GRID.nx, GRID.ny) and bev.dtype == torch.float32 and bev.is_contiguous()
    for b in range(2):
        want = brute_force(enc, pts[b].numpy(), mask[b].numpy())
        assert (want > 0).mean() > 0.05
        np.testing.assert_allclose(bev[b].numpy(), want, atol=2e-5 * max(1.0, np.abs(want).max()), rtol=0)


@pytest.mark.parametrize(("b", "point_dims", "center_z"), [(1, 4, False), (3, 4, True), (2, 5, False)])
def test_fast_path_matches_graph_path_on_the_same_weights(b: int, point_dims: int, center_z: bool) -> None:
    enc = encoder(point_dims, center_z, seed=b)
    pts, mask = batch(b, b, 900, point_dims)
    with torch.no_grad():
        fast, graph = enc(pts, mask), enc.forward_graph(pts, mask)
        assert torch.equal(fast > 0, graph > 0) or (fast - graph).abs().max() < 1e-5
        torch.testing.assert_close(fast, graph, atol=1e-5, rtol=1e-5)
        enc.FAST_CHUNK = 5  # many runs of whole pillars: the same values
        torch.testing.assert_close(enc(pts, mask), fast, atol=1e-6, rtol=1e-6)


def test_fast_path_matches_training_mode_on_the_batch_statistics() -> None:
    """Training mode normalises with the batch's statistics; with those as running statistics, eval agrees."""
    enc = encoder(seed=3)
    pts, mask = batch(3, 2, 800)
    with torch.no_grad():
        pp = enc.pillarizer(pts, mask)
        h = enc.linear(pp.features)  # (B, C, N)
        w = pp.valid.unsqueeze(1).to(h.dtype)
        mean = (h * w).sum(dim=(0, 2)) / w.sum()
        var = ((h - mean[None, :, None]).square() * w).sum(dim=(0, 2)) / w.sum()
        trained = enc.train()(pts, mask)
        enc.eval()
        enc.norm.running_mean.copy_(mean)
        enc.norm.running_var.copy_(var)
        torch.testing.assert_close(enc(pts, mask), trained, atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize("chunk", [PillarFeatureEncoder.FAST_CHUNK, 7])
def test_bev_is_the_exact_per_pillar_max_of_the_fast_point_features(chunk: int) -> None:
    enc = encoder(seed=4)
    enc.FAST_CHUNK = chunk
    pts, mask = batch(4, 2, 600)
    with torch.no_grad():
        bev = enc(pts, mask)
        feats, pp = enc.point_features(pts, mask)
    assert (feats[~pp.valid.unsqueeze(1).expand_as(feats)] == 0).all()
    want = torch.zeros_like(bev)
    for b in range(2):
        for k in torch.nonzero(pp.valid[b]).flatten().tolist():
            i, j = divmod(int(pp.index[b, k]), GRID.ny)
            want[b, :, i, j] = torch.maximum(want[b, :, i, j], feats[b, :, k])
    assert torch.equal(bev, want)


def test_training_mode_and_export_take_the_graph_path_and_the_state_dict_is_unchanged() -> None:
    enc = encoder()
    assert set(enc.state_dict()) == {"linear.weight", "norm.weight", "norm.bias", "norm.running_mean",
                                     "norm.running_var", "norm.num_batches_tracked"}
    assert enc.uses_fast_path()
    assert not enc.train().uses_fast_path()
    enc.eval()
    enc.norm.train()  # a frozen encoder with a training norm: the graph path, as before
    assert not enc.uses_fast_path()


def test_empty_items_and_no_valid_point_give_zero_canvases() -> None:
    enc = encoder()
    pts, mask = batch(5, 3, 400)
    mask[1] = False
    with torch.no_grad():
        bev = enc(pts, mask)
        torch.testing.assert_close(bev, enc.forward_graph(pts, mask), atol=1e-5, rtol=1e-5)
        assert (bev[1] == 0).all() and (bev[0] > 0).any() and (bev[2] > 0).any()
        none = enc(pts, torch.zeros_like(mask))
    assert none.shape == bev.shape and (none == 0).all()


def test_fast_path_gradients_match_the_graph_path() -> None:
    enc = encoder(seed=6)
    pts, mask = batch(6, 1, 500)
    grads = []
    for forward in (enc, enc.forward_graph):
        enc.zero_grad()
        forward(pts, mask).square().sum().backward()
        grads.append([p.grad.clone() for p in (enc.linear.weight, enc.norm.weight, enc.norm.bias)])
    for fast, graph in zip(*grads, strict=True):
        torch.testing.assert_close(fast, graph, atol=1e-3, rtol=1e-4)


def test_fast_path_rejects_bad_batches_like_the_graph_path() -> None:
    enc = encoder()
    with pytest.raises(ValueError, match=r"points must have shape \(B, N, 4\)"):
        enc(torch.zeros(1, 8, 3), torch.ones(1, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"mask must have shape \(B, N\)"):
        enc(torch.zeros(1, 8, 4), torch.ones(1, 7, dtype=torch.bool))
    pts, mask = batch(7, 1, 300)
    with torch.no_grad():
        torch.testing.assert_close(enc(pts, mask.float()), enc(pts, mask))


def test_tracing_takes_the_graph_path() -> None:
    enc = encoder(seed=8)
    pts, mask = batch(8, 1, 300)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.jit's deprecation and tracer warnings
        traced = torch.jit.trace(enc, (pts, mask), check_trace=False)
        other, other_mask = batch(9, 1, 300)
        torch.testing.assert_close(traced(other, other_mask), enc(other, other_mask), atol=1e-5, rtol=1e-5)
