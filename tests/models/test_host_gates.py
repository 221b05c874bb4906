"""The conv motion's gate maps on the host (tp_plugin.models.host_gates) against the torch module.

Oracles: the ShiftWarp's own gates (eager and exported form), a brute-force displacement from the explicit
feature products, and the stage arithmetic (box gates tile the line, tent gates interpolate, the offsets
the gates select add up to the clamped displacement).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from tp_plugin.data.transforms import pose_from_xy_yaw, reduce_to_2d, relative_transform
from tp_plugin.data.types import BevGrid
from tp_plugin.models.host_gates import HostGates, affine_displacement, gate_maps
from tp_plugin.models.motion import ConvMotion, make_ego_map
from tp_plugin.models.shift_warp import export_form

LITE = BevGrid((0.0, 120.0), (-40.0, 40.0), (-3.0, 5.0), 0.8)  # the lite-120m memory grid, 150 x 100
TINY = BevGrid((0.0, 25.6), (-12.8, 12.8), (-3.0, 5.0), 0.4)


def transforms(n: int, seed: int) -> torch.Tensor:
    """(n, 6) ZOD-like relative transforms: forward 0-3 m, lateral +-0.5 m, yaw +-0.03 rad per scan."""
    rng = np.random.default_rng(seed)
    rows = [reduce_to_2d(relative_transform(pose_from_xy_yaw(3.0 * rng.random(), rng.random() - 0.5,
                                                             0.06 * (rng.random() - 0.5)), np.eye(4)))
            for _ in range(n)]
    return torch.from_numpy(np.stack(rows)).float()


def warp(grid: BevGrid, learned: bool, seed: int = 0) -> ConvMotion:
    """The analytic warp of `grid`, or (learned) one with random displacement weights of the same size."""
    w = ConvMotion(4, max_shift_cells=11, init_cell_size=grid.cell_size).eval()
    if learned:
        gen = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for conv in w.displacement.values():
                conv.weight.add_(torch.randn(conv.weight.shape, generator=gen) * 0.5)
    return w


def host(w: ConvMotion, ego: torch.Tensor, b: int) -> np.ndarray:
    e = ego[b].numpy()
    return gate_maps(w.host_gates(), e[:6, 0, 0], e[6, :, 0], e[7, 0, :])


@pytest.mark.parametrize(("grid", "learned"), [(LITE, False), (LITE, True), (TINY, False), (TINY, True)])
def test_host_gates_equal_the_modules_gates_in_both_forms(grid: BevGrid, learned: bool) -> None:
    w = warp(grid, learned, seed=3)
    ego = make_ego_map(torch.cat([transforms(4, seed=1), torch.tensor([[1.0, 0, 0, 1, 0, 0]])]), grid)
    with torch.no_grad():
        eager = w.gate_maps(ego).numpy()
        with export_form():
            exported = w.gate_maps(ego).numpy()
    assert eager.shape == (5, w.gate_channels, grid.nx, grid.ny) and w.gate_channels == w.host_gates().channels
    for b in range(5):
        got = host(w, ego, b)
        assert got.shape == (1, *eager.shape[1:]) and got.dtype == np.float32
        np.testing.assert_allclose(got[0], eager[b], atol=2e-4, rtol=0)  # float32 rounding through 10/cell ramps
        np.testing.assert_allclose(got[0], exported[b], atol=2e-4, rtol=0)
    identity = host(w, ego, 4)[0]  # no motion: every stage picks offset 0 with weight 1
    expected = np.concatenate([np.eye(2 * r + 1)[r] for _, r in w.plan] * 2)
    np.testing.assert_array_equal(identity, np.broadcast_to(expected[:, None, None], identity.shape))


def test_shifts_of_the_gate_maps_are_the_warp() -> None:
    w = warp(LITE, learned=True, seed=5)
    h = torch.randn(2, 4, LITE.nx, LITE.ny)
    ego = make_ego_map(transforms(2, seed=4), LITE)
    with torch.no_grad():
        assert torch.equal(w.shifts(h, w.gate_maps(ego)), w(h, ego))
        from_host = torch.from_numpy(np.concatenate([host(w, ego, b) for b in range(2)]))
        torch.testing.assert_close(w.shifts(h, from_host), w(h, ego), atol=1e-4 * float(h.abs().max()), rtol=0)
    with pytest.raises(ValueError, match=r"motion gates must have shape \(2, 24, 150, 100\) \(taps \[5, 7, 5, 7\]"):
        w.shifts(h, from_host[:, :5])


def test_affine_displacement_is_the_feature_sum() -> None:
    """d = w . [m, m_i m_j, m_i c_k] by brute force at every cell, against a + b_x c_x + b_y c_y."""
    w = warp(TINY, learned=True, seed=8)
    spec = w.host_gates()
    ego = make_ego_map(transforms(1, seed=9), TINY)[0].double().numpy()
    feats = [ego[i] for i in range(6)] + [ego[i] * ego[j] for i, j in spec.pairs]
    for weights in (spec.displacement_x, spec.displacement_y):
        brute = sum(wk * f for wk, f in zip(weights, feats, strict=True))
        a, bx, by = affine_displacement(spec, weights, ego[:6, 0, 0])
        np.testing.assert_allclose(a + bx * ego[6] + by * ego[7], brute, atol=1e-9, rtol=0)


def test_stage_gates_tile_and_reconstruct_the_clamped_displacement() -> None:
    """Each stage's gates sum to 1, and sum_stage sum_k o_k g_k is clamp(d, reach) (to the ramp's precision)."""
    w = warp(LITE, learned=True, seed=11)
    spec = w.host_gates()
    t6 = transforms(1, seed=12)
    ego = make_ego_map(t6, LITE)[0].numpy()
    gates = gate_maps(spec, ego[:6, 0, 0], ego[6, :, 0], ego[7, 0, :])[0].astype(np.float64)
    parts = np.split(gates, np.cumsum(spec.taps)[:-1])
    stages = [*spec.stages, *spec.stages]
    for axis, weights in enumerate((spec.displacement_x, spec.displacement_y)):
        a, bx, by = affine_displacement(spec, weights, ego[:6, 0, 0])
        d = np.clip(a + bx * ego[6].astype(np.float64) + by * ego[7], -spec.reach, spec.reach)
        moved = np.zeros_like(d)
        for (step, radius), g in list(zip(stages, parts, strict=True))[axis * len(spec.stages):][:len(spec.stages)]:
            np.testing.assert_allclose(g.sum(0), 1.0, atol=1e-5)
            assert g.min() >= -1e-6 and g.max() <= 1 + 1e-6
            offsets = np.array([(k - radius) * step for k in range(2 * radius + 1)])[:, None, None]
            moved += (g * offsets).sum(0)
        assert np.abs(d).max() > 2.0  # the test moves features by several cells
        np.testing.assert_allclose(moved, d, atol=1e-4)


def test_the_record_round_trips_through_json_and_refuses_bad_values() -> None:
    spec = warp(LITE, learned=True).host_gates()
    assert HostGates.model_validate(json.loads(json.dumps(spec.to_json()))) == spec
    good = spec.to_json()
    for change, message in [
        ({"displacement_y": good["displacement_y"][:-1]}, "displacement_y has 38 weights, the features are 39"),
        ({"pairs": [[7, 7], *good["pairs"][1:]]}, r"pair \(7, 7\) is not a motion x motion or motion x coordinate"),
        ({"stages": [[1, 3], [4, 1]]}, "the last with step 1"),
        ({"coarse_low": 0.5}, "coarse_low"),
        ({"displacement_x": [float("nan")] * 39}, "displacement_x must be finite"),
        ({"extra": 1}, "Extra inputs are not permitted"),
    ]:
        with pytest.raises(ValidationError, match=message):
            HostGates.model_validate({**good, **change})
