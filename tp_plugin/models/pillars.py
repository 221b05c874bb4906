"""Dynamic-voxelization pillarization (the paper's section 3.2).

Two halves:

- Host-side preprocessing in numpy (`filter_points`, `match_point_count`, `prepare_points`,
  `collate`): drop out-of-range and non-finite points, then match the cloud to exactly N_t points
  (random subsampling in training, a deterministic even stride in evaluation, zero padding with a
  validity mask when there are fewer). This is the part an exported runtime calls before the graph.
- In-graph pillarization in torch (`DynamicPillarizer`): one flat pillar index per point, computed
  with floor() over a fixed canvas, and the decorated per-point features. Pure tensor ops with
  static shapes (no unique, no nonzero), so it exports to ONNX. Invalid slots (padding, or points
  the mask, the range check or a NaN/inf rejects) get index 0, zero features and zero weight: every
  reduction is a sum or a max of non-negative values into a zero canvas, so they change nothing.

Flat cell index: ``i * W + j`` with ``i`` along x (L cells) and ``j`` along y (W cells). There is no
cap on points per pillar and none on pillars.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from tp_plugin.data.types import BevGrid

from .sampling import SubsampleMode, decorated_feature_count

BASE_POINT_COLUMNS = ("x", "y", "z", "intensity")
"""The first four point columns every model takes; multi-frame models append a time-lag column."""



# ---------------------------------------------------------------------------------------------
# host-side preprocessing (numpy)
# ---------------------------------------------------------------------------------------------
def check_cloud(points: np.ndarray, point_dims: int, name: str = "points") -> np.ndarray:
    """`points` as a float32 (N, point_dims) array, or a ValueError naming the expected shape."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < point_dims:
        raise ValueError(f"{name} must have shape (N, {point_dims}) or wider, got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name} must be a real-valued (N, {point_dims}) array, got dtype {arr.dtype}")
    return arr[:, :point_dims].astype(np.float32, copy=False)


def in_range_mask(points: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Bool (N,): finite in every column and inside the grid's x, y and z ranges (upper bounds open).

    With finite ranges a NaN or an infinity in x, y or z already fails the range test, so only the other
    columns are tested for finiteness (the same mask, one pass fewer over the cloud). The cloud is first
    copied column by column (its transpose): a comparison over a contiguous column is 10x one over a strided
    column of an (N, 4) cloud, and the copy costs less than the 6 comparisons save (0.58 -> 0.3 ms at 128k).
    """
    columns = np.ascontiguousarray(points.T) if len(points) > _COPY_ABOVE else points.T
    bounds = (*grid.x_range, *grid.y_range, *grid.z_range)
    first = 3 if all(math.isfinite(b) for b in bounds) else 0
    keep = np.ones(len(points), dtype=bool)
    for column in columns[first:]:
        keep &= np.isfinite(column)
    with np.errstate(invalid="ignore"):  # one comparison at a time, ANDed in place: no temporary for the &
        for column, (lo, hi) in zip(columns[:3], (grid.x_range, grid.y_range, grid.z_range), strict=True):
            keep &= column >= lo
            keep &= column < hi
    return keep


_COPY_ABOVE = 4096  # rows: below, the transposed copy's fixed cost is not repaid


def filter_points(points: np.ndarray, grid: BevGrid) -> np.ndarray:
    """The points that are finite and inside the grid's range."""
    return points[in_range_mask(points, grid)]


def range_aware_keep(points: np.ndarray, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted indices of `n_points` of the points, thinning near points first.

    A spinning LiDAR's density falls as 1/r^2, so near objects hold thousands of points and far ones a
    handful. Each point is kept with probability w = min(1, (r / r0)^2), r its BEV range and r0 chosen
    so the probabilities sum to n_points: points beyond r0 are all kept, nearer ones are thinned to a
    roughly even density. Drawn by systematic sampling over a random order (each point's inclusion
    probability is exactly its w), then trimmed or topped up at random to exactly n_points.
    """
    r2 = np.square(points[:, 0].astype(np.float64)) + np.square(points[:, 1].astype(np.float64))
    r2 = np.maximum(r2, 1e-6)
    lo, hi = 0.0, float(r2.max())  # search r0^2: sum(min(1, r2 / r0^2)) decreases in r0^2
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if np.minimum(1.0, r2 / max(mid, 1e-12)).sum() > n_points:
            lo = mid
        else:
            hi = mid
    w = np.minimum(1.0, r2 / max(hi, 1e-12))
    order = rng.permutation(len(points))
    marks = np.floor(np.concatenate([[0.0], np.cumsum(w[order])]) + rng.random())
    chosen = order[np.diff(marks) > 0]  # w <= 1: each point at most once
    if len(chosen) > n_points:
        chosen = rng.choice(chosen, n_points, replace=False)
    elif len(chosen) < n_points:
        rest = np.setdiff1d(np.arange(len(points)), chosen, assume_unique=False)
        chosen = np.concatenate([chosen, rng.choice(rest, n_points - len(chosen), replace=False)])
    return np.sort(chosen)


def match_point_count(
    points: np.ndarray,
    n_points: int,
    training: bool = False,
    rng: np.random.Generator | None = None,
    mode: SubsampleMode = "random",
) -> tuple[np.ndarray, np.ndarray]:
    """Exactly `n_points` rows and a bool validity mask.

    More points than N_t: `random` keeps a random subset without replacement in training (from
    `rng`) and an even stride over the cloud in evaluation (deterministic, and spatially uniform for
    ordered scans); `range_aware` thins near points first (`range_aware_keep`; in evaluation with a
    fixed seed, so it stays deterministic). Fewer: the points, then zero rows with mask False.
    """
    if n_points <= 0:
        raise ValueError(f"n_points must be positive, got {n_points}")
    if mode not in ("random", "range_aware"):
        raise ValueError(f"subsample mode must be 'random' or 'range_aware', got {mode!r}")
    n = len(points)
    if n > n_points and mode == "range_aware":
        gen = (rng if rng is not None else np.random.default_rng()) if training else np.random.default_rng(0)
        keep = range_aware_keep(points, n_points, gen)
        return np.ascontiguousarray(points[keep], dtype=np.float32), np.ones(n_points, dtype=bool)
    if n > n_points:
        if training:
            rng = np.random.default_rng() if rng is None else rng
            keep = np.sort(rng.choice(n, size=n_points, replace=False))
        else:
            keep = (np.arange(n_points, dtype=np.int64) * n) // n_points
        return np.ascontiguousarray(points.take(keep, axis=0), dtype=np.float32), np.ones(n_points, dtype=bool)
    out = np.zeros((n_points, points.shape[1]), dtype=np.float32)
    out[:n] = points
    mask = np.zeros(n_points, dtype=bool)
    mask[:n] = True
    return out, mask


def prepare_points(
    points: np.ndarray,
    grid: BevGrid,
    n_points: int,
    point_dims: int = 4,
    training: bool = False,
    rng: np.random.Generator | None = None,
    mode: SubsampleMode = "random",
    in_range: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Raw cloud (N, >=point_dims) -> (points (n_points, point_dims) float32, mask (n_points,) bool).

    Range and finiteness filter, then N_t matching (`mode`, see match_point_count). Columns beyond
    `point_dims` are dropped. `in_range` says the cloud is already filtered (`inputs.aggregate_in_range`,
    `in_range_mask`): the filter is skipped, with the same result.
    """
    cloud = check_cloud(points, point_dims)
    if in_range:
        return match_point_count(cloud, n_points, training, rng, mode)
    index = np.flatnonzero(in_range_mask(cloud, grid))
    if not training and mode == "random" and len(index) > n_points > 0:
        # match_point_count's evaluation stride, taken through the kept indices (no filtered copy first)
        chosen = index[(np.arange(n_points, dtype=np.int64) * len(index)) // n_points]
        return cloud.take(chosen, axis=0), np.ones(n_points, dtype=bool)  # take: 7x an index on rows
    return match_point_count(cloud.take(index, axis=0), n_points, training, rng, mode)


def collate(samples: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[torch.Tensor, torch.Tensor]:
    """A list of prepared (points, mask) pairs -> batched tensors (B, N_t, D) float32 and (B, N_t) bool."""
    if not samples:
        raise ValueError("collate needs at least one (points, mask) sample")
    points = torch.from_numpy(np.stack([np.asarray(p, dtype=np.float32) for p, _ in samples]))
    mask = torch.from_numpy(np.stack([np.asarray(m, dtype=bool) for _, m in samples]))
    return points, mask


# ---------------------------------------------------------------------------------------------
# in-graph pillarization (torch)
# ---------------------------------------------------------------------------------------------
class PillarPoints(NamedTuple):
    """Pillarized points: decorated features, one flat cell index and validity per point."""

    features: torch.Tensor  # (B, F, N) float32, zero where not valid
    # (B, N) int64 in [0, L*W); 0 for invalid points (which carry zero weight). A namedtuple field may
    # shadow tuple.index; mypy reads it as overriding typeshed's tuple.index method.
    index: torch.Tensor  # type: ignore[assignment]
    valid: torch.Tensor  # (B, N) bool


def check_point_batch(points: torch.Tensor, mask: torch.Tensor, point_dims: int) -> torch.Tensor:
    """Validate the batched encoder inputs; returns the mask as bool. ValueError names the shapes."""
    expected = f"(B, N, {point_dims}) float32 ({', '.join(point_columns(point_dims))})"
    if not isinstance(points, torch.Tensor) or points.dim() != 3 or points.shape[-1] != point_dims:
        got = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
        raise ValueError(f"points must have shape {expected}, got {got}")
    if points.dtype != torch.float32:
        raise ValueError(f"points must have shape {expected}, got dtype {points.dtype}")
    if not isinstance(mask, torch.Tensor) or tuple(mask.shape) != tuple(points.shape[:2]):
        got = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise ValueError(f"mask must have shape (B, N) = {tuple(points.shape[:2])} matching points, got {got}")
    if mask.dtype == torch.bool:
        return mask
    if mask.dtype.is_complex:
        raise ValueError(f"mask must be bool or real (B, N), got dtype {mask.dtype}")
    return mask != 0


def point_columns(point_dims: int) -> tuple[str, ...]:
    """Names of the input point columns: x, y, z, intensity, then time_lag (5) or extra_k."""
    extra = ["time_lag"] if point_dims == 5 else [f"extra_{k}" for k in range(point_dims - 4)]
    return BASE_POINT_COLUMNS + tuple(extra)


class DynamicPillarizer(nn.Module):
    """Points (B, N, D) + mask (B, N) -> PillarPoints (decorated features, flat cell index, validity).

    Features per point, in order: the D raw columns (x, y, z, intensity[, time_lag...]); the
    offsets to the pillar centre x - xc, y - yc[, z - zc with zc the middle of the z range]; the
    offsets to the mean of the pillar's valid points (x, y, z), from scatter-add sums and counts.
    """

    def __init__(self, grid: BevGrid, point_dims: int = 4, center_z: bool = False) -> None:
        super().__init__()
        if point_dims < 4:
            raise ValueError(f"point_dims must be >= 4 (x, y, z, intensity), got {point_dims}")
        if grid.nx <= 0 or grid.ny <= 0:
            raise ValueError(f"the grid must have at least one cell, got {grid.nx} x {grid.ny}")
        self.grid = grid
        self.point_dims = point_dims
        self.center_z = center_z
        self.num_features = decorated_feature_count(point_dims, center_z)

    @property
    def num_cells(self) -> int:
        """L * W, the size of the flat canvas."""
        return self.grid.nx * self.grid.ny

    @property
    def z_mid(self) -> float:
        """The z of every pillar centre: the middle of the z range."""
        return 0.5 * (self.grid.z_range[0] + self.grid.z_range[1])

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> PillarPoints:
        mask = check_point_batch(points, mask, self.point_dims)
        g = self.grid
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        valid = mask & torch.isfinite(points).all(dim=-1)
        valid = valid & (x >= g.x_range[0]) & (x < g.x_range[1]) & (y >= g.y_range[0]) & (y < g.y_range[1])
        valid = valid & (z >= g.z_range[0]) & (z < g.z_range[1])
        pts = torch.where(valid.unsqueeze(-1), points, torch.zeros_like(points))  # no NaN past here

        ix = torch.floor((pts[..., 0] - g.x_range[0]) / g.cell_size).clamp(0, g.nx - 1)
        iy = torch.floor((pts[..., 1] - g.y_range[0]) / g.cell_size).clamp(0, g.ny - 1)
        cell = ix.long() * g.ny + iy.long()
        index = torch.where(valid, cell, torch.zeros_like(cell))

        # offsets to the pillar centre; small numbers, so their per-pillar sums stay accurate in float32
        dx = pts[..., 0] - (g.x_range[0] + (ix + 0.5) * g.cell_size)
        dy = pts[..., 1] - (g.y_range[0] + (iy + 0.5) * g.cell_size)
        dz = pts[..., 2] - self.z_mid
        vf = valid.to(points.dtype)
        local = torch.stack([dx, dy, dz], dim=1) * vf.unsqueeze(1)  # (B, 3, N)

        sums = scatter_sum(torch.cat([local, vf.unsqueeze(1)], dim=1), index, self.num_cells)
        per_point = torch.gather(sums, 2, index.unsqueeze(1).expand(-1, 4, -1))  # (B, 4, N)
        mean_local = per_point[:, :3] / per_point[:, 3:4].clamp(min=1.0)
        to_mean = (local - mean_local) * vf.unsqueeze(1)

        to_center = local if self.center_z else local[:, :2]
        features = torch.cat([pts.transpose(1, 2), to_center, to_mean], dim=1)
        return PillarPoints(features, index, valid)


def scatter_sum(values: torch.Tensor, index: torch.Tensor, num_cells: int) -> torch.Tensor:
    """(B, K, N) values summed per cell of a (B, N) index into (B, K, num_cells) (ScatterElements add)."""
    out = values.new_zeros(values.shape[0], values.shape[1], num_cells)
    return out.scatter_add(2, index.unsqueeze(1).expand_as(values), values)


def scatter_max(values: torch.Tensor, index: torch.Tensor, num_cells: int) -> torch.Tensor:
    """(B, C, N) values, max per cell of a (B, N) index, into a zero canvas (B, C, num_cells).

    Empty cells stay 0, so use it on non-negative values (after a ReLU) to get the exact per-cell max.
    Exports as ScatterElements(reduction="max") (opset >= 18).
    """
    out = values.new_zeros(values.shape[0], values.shape[1], num_cells)
    return out.scatter_reduce(2, index.unsqueeze(1).expand_as(values), values, reduce="amax", include_self=True)
