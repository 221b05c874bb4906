"""Pillarization and the encoder against a brute-force per-pillar Python loop (float64 numpy oracle)."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
import torch

from tp_plugin.data.types import BevGrid
from tp_plugin.models.encoder import PillarFeatureEncoder
from tp_plugin.models.pillars import DynamicPillarizer, match_point_count, prepare_points

GRID = BevGrid((0.0, 6.4), (-3.2, 3.2), (-3.0, 5.0), 0.2)  # 32 x 32 cells


def random_cloud(rng: np.random.Generator, n: int, point_dims: int = 4) -> np.ndarray:
    """Points inside random cells (often shared), kept 5% away from cell borders, plus junk rows."""
    c = GRID.cell_size
    cells = rng.integers(0, [GRID.nx, GRID.ny], size=(n // 8, 2))
    pick = cells[rng.integers(0, len(cells), size=n)]
    x = GRID.x_range[0] + (pick[:, 0] + rng.uniform(0.05, 0.95, n)) * c
    y = GRID.y_range[0] + (pick[:, 1] + rng.uniform(0.05, 0.95, n)) * c
    z = rng.uniform(-2.9, 4.9, n)
    cols = [x, y, z, rng.uniform(0, 1, n)] + [rng.uniform(0, 0.3, n) for _ in range(point_dims - 4)]
    pts = np.stack(cols, axis=1)
    junk = rng.choice(n, size=n // 10, replace=False)
    pts[junk[0::4], 0] = rng.uniform(6.5, 50, len(junk[0::4]))  # x out of range
    pts[junk[1::4], 1] = np.nan
    pts[junk[2::4], 2] = rng.choice([np.inf, 9.0, -5.0], len(junk[2::4]))  # z non-finite / out of range
    pts[junk[3::4], 3] = np.nan  # intensity NaN: the point is dropped
    return pts.astype(np.float32)


def oracle_valid(pts: np.ndarray, mask: np.ndarray) -> np.ndarray:
    p = pts.astype(np.float64)
    ok = mask & np.isfinite(p).all(axis=1)
    with np.errstate(invalid="ignore"):
        ok &= (p[:, 0] >= 0.0) & (p[:, 0] < 6.4) & (p[:, 1] >= -3.2) & (p[:, 1] < 3.2)
        ok &= (p[:, 2] >= -3.0) & (p[:, 2] < 5.0)
    return ok


def oracle_features(pts: np.ndarray, mask: np.ndarray, center_z: bool) -> tuple[np.ndarray, dict]:
    """Per-point decorated features and {cell: [point ids]} by a per-pillar loop."""
    p = pts.astype(np.float64)
    ok = oracle_valid(pts, mask)
    groups: dict[tuple[int, int], list[int]] = defaultdict(list)
    for k in np.flatnonzero(ok):
        i = int(np.floor((p[k, 0] - 0.0) / 0.2))
        j = int(np.floor((p[k, 1] + 3.2) / 0.2))
        groups[(i, j)].append(int(k))
    n_feat = p.shape[1] + (3 if center_z else 2) + 3
    out = np.zeros((len(p), n_feat))
    for (i, j), ids in groups.items():
        mean = p[ids, :3].mean(axis=0)
        for k in ids:
            centre = [0.0 + (i + 0.5) * 0.2, -3.2 + (j + 0.5) * 0.2, 1.0]
            to_centre = p[k, :3] - centre
            out[k] = np.concatenate([p[k], to_centre[: 3 if center_z else 2], p[k, :3] - mean])
    return out, groups


@pytest.mark.parametrize(("point_dims", "center_z"), [(4, False), (5, True)])
def test_features_and_index_match_brute_force(point_dims: int, center_z: bool) -> None:
    rng = np.random.default_rng(point_dims)
    clouds = [random_cloud(rng, 600, point_dims) for _ in range(2)]
    masks = [rng.uniform(size=600) < 0.85 for _ in range(2)]
    pz = DynamicPillarizer(GRID, point_dims, center_z)
    out = pz(torch.from_numpy(np.stack(clouds)), torch.from_numpy(np.stack(masks)))
    for b in range(2):
        want, groups = oracle_features(clouds[b], masks[b], center_z)
        valid = oracle_valid(clouds[b], masks[b])
        assert np.array_equal(out.valid[b].numpy(), valid)
        got = out.features[b].T.numpy()
        np.testing.assert_allclose(got, want, atol=2e-5)
        index = out.index[b].numpy()
        assert (index[~valid] == 0).all() and (got[~valid] == 0).all()
        for (i, j), ids in groups.items():
            assert (index[ids] == i * GRID.ny + j).all()


@pytest.mark.parametrize("training", [False, True])
def test_encoder_bev_is_exact_per_pillar_max(training: bool) -> None:
    rng = np.random.default_rng(7)
    pts = torch.from_numpy(np.stack([random_cloud(rng, 800) for _ in range(2)]))
    mask = torch.from_numpy(rng.uniform(size=(2, 800)) < 0.9)
    enc = PillarFeatureEncoder(GRID, 4, 8).train(training)
    torch.nn.init.normal_(enc.linear.weight)
    with torch.no_grad():
        bev = enc(pts, mask)
        feats, pp = enc.point_features(pts, mask)
    assert bev.shape == (2, 8, GRID.nx, GRID.ny)
    want = torch.zeros_like(bev)
    for b in range(2):
        cells: dict[int, list[int]] = defaultdict(list)
        for k in torch.nonzero(pp.valid[b]).flatten().tolist():
            cells[int(pp.index[b, k])].append(k)
        for cell, ids in cells.items():
            want[b, :, cell // GRID.ny, cell % GRID.ny] = feats[b][:, ids].max(dim=1).values
    assert torch.equal(bev, want)
    assert (bev > 0).any()
    occupied = {(int(c) // GRID.ny, int(c) % GRID.ny) for c in pp.index[0][pp.valid[0]]}
    empty = torch.ones(GRID.nx, GRID.ny, dtype=torch.bool)
    for i, j in occupied:
        empty[i, j] = False
    assert (bev[0][:, empty] == 0).all()


@pytest.mark.parametrize("training", [False, True])
def test_invariant_to_point_order_and_padding_content(training: bool) -> None:
    rng = np.random.default_rng(3)
    pts = torch.from_numpy(random_cloud(rng, 1000))[None]
    mask = torch.from_numpy(rng.uniform(size=(1, 1000)) < 0.8)
    enc = PillarFeatureEncoder(GRID, 4, 8).train(training)
    perm = torch.from_numpy(rng.permutation(1000))
    junk = pts.clone()
    junk[~mask] = torch.tensor([1.0, 0.5, 0.0, 1e9])  # garbage in the masked-out slots, some in range
    junk[0, torch.nonzero(~mask[0])[::2, 0], 0] = float("nan")
    with torch.no_grad():
        ref = enc(pts, mask)
        torch.testing.assert_close(enc(pts[:, perm], mask[:, perm]), ref, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(enc(junk, mask), ref)
        torch.testing.assert_close(enc(pts, mask.float()), ref)


def test_training_batch_norm_statistics_ignore_padding() -> None:
    rng = np.random.default_rng(5)
    pts = torch.from_numpy(random_cloud(rng, 500))[None]
    mask = torch.ones(1, 500, dtype=torch.bool)
    padded = torch.cat([pts, torch.zeros(1, 1500, 4)], dim=1)
    pmask = torch.cat([mask, torch.zeros(1, 1500, dtype=torch.bool)], dim=1)
    a, b = PillarFeatureEncoder(GRID, 4, 8).train(), PillarFeatureEncoder(GRID, 4, 8).train()
    b.load_state_dict(a.state_dict())
    torch.testing.assert_close(b(padded, pmask), a(pts, mask))
    torch.testing.assert_close(b.norm.running_mean, a.norm.running_mean)
    torch.testing.assert_close(b.norm.running_var, a.norm.running_var)
    before = b.norm.running_var.clone()
    b(torch.zeros(1, 100, 4), torch.zeros(1, 100, dtype=torch.bool))  # no valid point: stats unchanged
    torch.testing.assert_close(b.norm.running_var, before)


def test_prepare_points_filters_range_and_non_finite() -> None:
    pts = np.array([
        [0.0, -3.2, -3.0, 0.5],  # lower bounds are inside
        [6.4, 0.0, 0.0, 0.5],  # x upper bound is outside
        [1.0, 3.2, 0.0, 0.5],  # y upper bound is outside
        [1.0, 0.0, 5.0, 0.5],  # z upper bound is outside
        [np.nan, 0.0, 0.0, 0.5],
        [1.0, np.inf, 0.0, 0.5],
        [1.0, 0.0, 0.0, np.nan],
        [6.39, 3.19, 4.99, 0.1],
    ], dtype=np.float32)
    out, mask = prepare_points(pts, GRID, n_points=10)
    assert out.shape == (10, 4) and out.dtype == np.float32 and mask.dtype == bool
    assert mask.sum() == 2
    np.testing.assert_array_equal(out[mask], pts[[0, 7]])
    assert (out[~mask] == 0).all()


def test_match_point_count_subsamples_and_pads() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, size=(1000, 4)).astype(np.float32)
    ev1, m1 = match_point_count(pts, 300, training=False)
    ev2, _ = match_point_count(pts, 300, training=False)
    assert ev1.shape == (300, 4) and m1.all()
    np.testing.assert_array_equal(ev1, ev2)  # deterministic in evaluation
    rows = {tuple(r) for r in pts}
    assert {tuple(r) for r in ev1} <= rows
    assert len({tuple(r) for r in ev1}) == 300  # no duplicates
    tr1, _ = match_point_count(pts, 300, training=True, rng=np.random.default_rng(1))
    tr1b, _ = match_point_count(pts, 300, training=True, rng=np.random.default_rng(1))
    tr2, _ = match_point_count(pts, 300, training=True, rng=np.random.default_rng(2))
    np.testing.assert_array_equal(tr1, tr1b)
    assert not np.array_equal(tr1, tr2)
    assert {tuple(r) for r in tr2} <= rows and len({tuple(r) for r in tr2}) == 300
    small, ms = match_point_count(pts[:10], 300)
    assert small.shape == (300, 4) and ms.sum() == 10
    np.testing.assert_array_equal(small[:10], pts[:10])
    exact, me = match_point_count(pts[:300], 300, training=True)
    np.testing.assert_array_equal(exact, pts[:300])
    assert me.all()


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((10, 3), np.float32), r"\(N, 4\)"),
        (np.zeros((10,), np.float32), r"\(N, 4\)"),
        (np.array([["a"] * 4]), r"dtype"),
    ],
)
def test_prepare_points_rejects_bad_clouds(points: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        prepare_points(points, GRID, 16)


def test_pillarizer_rejects_bad_batches() -> None:
    pz = DynamicPillarizer(GRID, 4)
    good = torch.zeros(1, 8, 4)
    with pytest.raises(ValueError, match=r"\(B, N, 4\) float32"):
        pz(torch.zeros(8, 4), torch.ones(8, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"\(B, N, 4\) float32.*float64"):
        pz(good.double(), torch.ones(1, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"\(B, N, 4\)"):
        pz(torch.zeros(1, 8, 5), torch.ones(1, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"mask must have shape \(B, N\)"):
        pz(good, torch.ones(1, 7, dtype=torch.bool))


def test_range_aware_subsampling_thins_near_points_first() -> None:
    from tp_plugin.models.pillars import range_aware_keep

    rng = np.random.default_rng(0)
    r = np.concatenate([rng.uniform(2, 20, 90_000), rng.uniform(100, 120, 1_000)])  # dense near, sparse far
    phi = rng.uniform(-0.5, 0.5, len(r))
    pts = np.stack([r * np.cos(phi), r * np.sin(phi), np.zeros_like(r), np.ones_like(r)], 1).astype(np.float32)
    keep = range_aware_keep(pts, 20_000, np.random.default_rng(1))
    assert len(keep) == 20_000 and len(np.unique(keep)) == 20_000 and np.all(np.diff(keep) > 0)
    far = r[keep] >= 100
    assert far.sum() >= 990  # (nearly) every far point survives
    uniform = np.random.default_rng(1).choice(len(r), 20_000, replace=False)
    assert (r[uniform] >= 100).sum() < 300  # uniform thinning keeps about 22% of them
    a, ma = match_point_count(pts, 20_000, training=False, mode="range_aware")
    b, _ = match_point_count(pts, 20_000, training=False, mode="range_aware")
    assert np.array_equal(a, b) and ma.all()  # deterministic in evaluation
    _, mask = match_point_count(pts[:100], 20_000, training=True, mode="range_aware")
    assert mask.sum() == 100  # fewer points than N_t: padded as before
    with pytest.raises(ValueError, match="subsample mode"):
        match_point_count(pts, 10, mode="nearest")


@pytest.mark.parametrize("x_range", [(0.0, 120.0), (-np.inf, np.inf)])
def test_prepare_points_equals_filter_then_match_on_hostile_clouds(x_range):
    """The evaluation path (finite-range shortcut, stride through the kept indices) equals filter-then-match."""
    from tp_plugin.models.pillars import check_cloud

    grid = BevGrid(x_range, (-40.0, 40.0), (-3.0, 5.0), 0.4)
    rng = np.random.default_rng(3)
    cloud = rng.normal(0.0, 60.0, (20000, 6)).astype(np.float32)
    cloud[rng.random(20000) < 0.05, 2] = np.nan
    cloud[rng.random(20000) < 0.02, 0] = -np.inf
    cloud[rng.random(20000) < 0.02, 3] = np.inf
    for dims in (4, 5):
        flat = check_cloud(cloud, dims)
        keep = np.isfinite(flat).all(axis=1)
        for lo_hi, col in ((grid.x_range, 0), (grid.y_range, 1), (grid.z_range, 2)):
            with np.errstate(invalid="ignore"):
                keep &= (flat[:, col] >= lo_hi[0]) & (flat[:, col] < lo_hi[1])
        for n_points in (500, 8000, 30000):
            got = prepare_points(cloud, grid, n_points, dims)
            want = match_point_count(flat[keep], n_points)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
