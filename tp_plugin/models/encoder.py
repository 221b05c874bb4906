"""Pillar feature encoder (the paper's section 3.3.1): points -> BEV pseudo-image (B, C, L, W).

Dynamic pillarization decorates every point, a per-point Linear (1x1 Conv1d) + BN + ReLU lifts it
to C channels, and a scatter-max puts each pillar's channel-wise maximum on a fixed L x W canvas
(no max-pool over a fixed points-per-pillar axis: there is none). H indexes x, W indexes y.

Padding and invalid points never matter: their encoded features are zeroed before the scatter-max
(a max of non-negative values over a zero canvas), their pillar-mean weight is zero, and the batch
norm takes its training statistics over valid points only.
That form (`forward_graph`) is pure torch with static shapes and exports with torch.onnx at opset >= 18;
training and the export run it. Eager eval runs a fast path with the same output up to float rounding
(`PillarFeatureEncoder._fast`): the batch norm folded into the Linear at compute time (the state dict is
unchanged), only the valid points, sorted by cell, reduced per occupied pillar, one write per canvas
column. It has data-dependent shapes, so it is never what torch.onnx or torch.export traces.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tp_plugin.data.types import BevGrid
from tp_plugin.registries import ENCODERS

from .encoder_config import DynamicPillarsConfig
from .pillars import DynamicPillarizer, PillarPoints, check_point_batch, scatter_max


def _exporting() -> bool:
    """Whether torch.onnx, torch.export or torch.jit is tracing: they get the static-shape form (`forward_graph`)."""
    return bool(torch.onnx.is_in_onnx_export() or torch.compiler.is_exporting() or torch.jit.is_tracing())


class MaskedBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d over (B, C, N) whose training statistics use only the points where `valid` is True.

    In eval it is the ordinary affine normalisation with the running statistics. A batch with no
    valid point leaves the running statistics unchanged.
    """

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        mean_run, var_run, tracked = self.running_mean, self.running_var, self.num_batches_tracked
        if not self.training or mean_run is None or var_run is None or tracked is None:  # None together
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                                self.training, 0.0, self.eps)
        w = valid.unsqueeze(1).to(x.dtype)
        count = w.sum()
        n = count.clamp(min=1.0)
        mean = (x * w).sum(dim=(0, 2)) / n
        var = ((x - mean[None, :, None]).square() * w).sum(dim=(0, 2)) / n
        assert self.momentum is not None  # built with one (None would be a cumulative average)
        with torch.no_grad():
            step = self.momentum * (count > 0).to(x.dtype)
            unbiased = var * n / (n - 1.0).clamp(min=1.0)
            mean_run.mul_(1 - step).add_(step * mean)
            var_run.mul_(1 - step).add_(step * unbiased)
            tracked.add_((count > 0).long())
        out = (x - mean[None, :, None]) * torch.rsqrt(var[None, :, None] + self.eps)
        return out * self.weight[None, :, None] + self.bias[None, :, None]


class PillarFeatureEncoder(nn.Module):
    """Padded points (B, N, D) float32 + validity mask (B, N) -> BEV pseudo-image (B, C, L, W)."""

    FAST_CHUNK = 32768
    """Points per run of whole pillars on the eval fast path (the run's (m, C) features stay in cache)."""

    def __init__(self, grid: BevGrid, point_dims: int = 4, out_channels: int = 64, center_z: bool = False,
                 bn_eps: float = 1e-3, bn_momentum: float = 0.01) -> None:
        super().__init__()
        self.pillarizer = DynamicPillarizer(grid, point_dims, center_z)
        self.linear = nn.Conv1d(self.pillarizer.num_features, out_channels, kernel_size=1, bias=False)
        self.norm = MaskedBatchNorm1d(out_channels, eps=bn_eps, momentum=bn_momentum)
        self.out_channels = out_channels

    @property
    def grid(self) -> BevGrid:
        return self.pillarizer.grid

    @property
    def point_dims(self) -> int:
        return self.pillarizer.point_dims

    def point_features(self, points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, PillarPoints]:
        """Per-point encoded features (B, C, N) (>= 0, zero where invalid) and the pillarized points.

        On the eval fast path (see `forward`) the features come from that path's own arithmetic, so the BEV
        is bit for bit their per-pillar maximum there too.
        """
        pp = self.pillarizer(points, mask)
        if self.uses_fast_path():
            return self._fast(points, mask, per_point=True), pp
        return self._point_features(pp), pp

    def _point_features(self, pp: PillarPoints) -> torch.Tensor:
        feats = torch.relu(self.norm(self.linear(pp.features), pp.valid))
        return feats * pp.valid.unsqueeze(1).to(feats.dtype)

    def uses_fast_path(self) -> bool:
        """Whether `forward` takes the eager eval fast path: eval mode, eval-form batch norm, not exporting."""
        norm = self.norm
        return (not self.training and not norm.training and isinstance(norm, MaskedBatchNorm1d)
                and norm.running_mean is not None and norm.running_var is not None and not _exporting())

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if self.uses_fast_path():
            return self._fast(points, mask)
        return self.forward_graph(points, mask)

    def forward_graph(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The static-shape form (the one training and the ONNX export run): per-point Linear + BN + ReLU over
        all N slots, then ScatterElements(max) onto the zero canvas."""
        pp = self.pillarizer(points, mask)
        feats = self._point_features(pp)
        g = self.grid
        canvas = scatter_max(feats, pp.index, self.pillarizer.num_cells)
        return canvas.view(feats.shape[0], self.out_channels, g.nx, g.ny)

    def folded_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The eval batch norm folded into the Linear: (C, F) weight and (C,) bias, computed from the current
        parameters and running statistics (nothing is stored, so the state dict is unchanged)."""
        norm = self.norm
        assert norm.running_mean is not None and norm.running_var is not None  # uses_fast_path checked it
        scale = torch.rsqrt(norm.running_var + norm.eps)
        if norm.weight is not None:
            scale = scale * norm.weight
        shift = -norm.running_mean * scale
        if norm.bias is not None:
            shift = shift + norm.bias
        return self.linear.weight[:, :, 0] * scale[:, None], shift

    def _fast(self, points: torch.Tensor, mask: torch.Tensor, per_point: bool = False) -> torch.Tensor:
        """Eval-mode pillarize + encode with the batch norm folded in and reductions per occupied pillar.

        The decorated features are linear in the point, so W x_k + b splits into a per-point part
        Wq q_k (q_k: the offsets to the cell centre, then the non-xyz columns: D numbers) and a per-pillar
        part k_p (from the cell centre, the mean of the pillar's points and the bias). ReLU and the float
        rounding of `+ k_p` are monotone, so the pillar's value relu(max_k(Wq q_k) + k_p) is exactly the
        maximum of the per-point relu(Wq q_k + k_p). Only the valid points are touched, sorted by cell;
        runs of whole pillars (about `FAST_CHUNK` points) go through the (m, C) matmul, the max per pillar
        (a scatter over sorted indices) and the write of their pillars' canvas columns in turn. The
        canvas comes zeroed from calloc, and each pillar's column is written once, in cell order. Cells
        and offsets use `DynamicPillarizer.forward`'s float32 operations, so every point lands in the same
        cell as on the graph path.
        `per_point`: the per-point features (B, C, N) instead (what `point_features` returns here).
        """
        pz = self.pillarizer
        g = pz.grid
        mask = check_point_batch(points, mask, pz.point_dims)
        b, n, d = points.shape
        cells, channels = pz.num_cells, self.out_channels
        flat = points.reshape(b * n, d)
        lo = flat.new_tensor([g.x_range[0], g.y_range[0], g.z_range[0]])
        hi = flat.new_tensor([g.x_range[1], g.y_range[1], g.z_range[1]])
        xyz = flat[:, :3]
        valid = mask.reshape(-1) & torch.isfinite(flat).all(dim=1) & ((xyz >= lo) & (xyz < hi)).all(dim=1)
        sel = torch.nonzero(valid).squeeze(1)  # (Nv,) slots of the flat (B * N)
        # cells as DynamicPillarizer.forward computes them (the same float32 ops), over all slots (garbage where
        # not valid, never read): fewer passes than on the valid points before and again after the sort
        ixy = torch.clamp(torch.floor((flat[:, :2] - lo[:2]) / g.cell_size), min=flat.new_zeros(2),
                          max=flat.new_tensor([g.nx - 1, g.ny - 1]))
        ij = ixy.long()
        key = ij[:, 0] * g.ny + ij[:, 1]
        if b > 1:
            key += torch.arange(b, device=flat.device).repeat_interleave(n) * cells
        sel = sel[_argsort(key[sel])]
        pts, ixy, key = flat[sel], ixy[sel], key[sel]  # (Nv, ...) sorted by cell
        # (P,) flat key and point count of each pillar; (Nv,) the pillar of each point
        cell_p, pillar, counts = torch.unique_consecutive(key, return_inverse=True, return_counts=True)
        num = cell_p.shape[0]
        if num == 0:  # no valid point anywhere
            return flat.new_zeros(b, channels, n) if per_point else flat.new_zeros(b, channels, g.nx, g.ny)
        centre = lo[:2] + (ixy + 0.5) * g.cell_size
        q = torch.cat([pts[:, :2] - centre, pts[:, 2:3] - pz.z_mid, pts[:, 3:]], dim=1)  # (Nv, D), by cell
        ends = torch.cumsum(counts, 0)
        stats = q.new_empty(num, 7)  # per pillar: centre x, y, z; mean of the offsets (x, y, z); 1
        stats[:, :2] = centre[ends - counts]  # its first point's cell centre
        stats[:, 2] = pz.z_mid
        stats[:, 3:6] = torch.segment_reduce(q[:, :3], "sum", lengths=counts, axis=0) / counts[:, None].to(q.dtype)
        stats[:, 6] = 1.0

        w, bias = self.folded_weights()  # columns: raw (D), to-centre (2 or 3), to-mean (3)
        n_centre = 3 if pz.center_z else 2
        w_raw, w_centre, w_mean = w[:, :d], w[:, d:d + n_centre], w[:, d + n_centre:d + n_centre + 3]
        w_xyz = w_raw[:, :3] + w_mean + F.pad(w_centre, (0, 3 - n_centre))
        w_point = torch.cat([w_xyz, w_raw[:, 3:]], dim=1).T  # (D, C) on q
        w_pillar = torch.cat([w_raw[:, :3], -w_mean, bias[:, None]], dim=1).T  # (7, C) on stats

        # runs of whole pillars of one batch item: cut at batch items and about every FAST_CHUNK points
        total = int(sel.shape[0])
        if b == 1 and total <= self.FAST_CHUNK:
            edges, starts, item_of = [0, num], [0, total], [0]
        else:
            marks = torch.arange(self.FAST_CHUNK, max(total, self.FAST_CHUNK), self.FAST_CHUNK, device=q.device)
            items = torch.arange(1, b, device=q.device) * cells
            cuts = torch.cat([torch.searchsorted(ends, marks, right=True), torch.searchsorted(cell_p, items)])
            edges = sorted(set(cuts.tolist()) | {0, num})
            starts = torch.cat([ends.new_zeros(1), ends])[edges].tolist()
            item_of = (torch.cat([cell_p, cell_p.new_zeros(1)])[edges] // cells).tolist()
        if per_point:
            out = q.new_zeros(b * n, channels)
        else:
            canvas = _zeros((b, channels, cells), q)
        for k in range(len(edges) - 1):
            p0, p1, s0, s1 = edges[k], edges[k + 1], starts[k], starts[k + 1]
            if p1 <= p0:
                continue
            y = q[s0:s1] @ w_point  # (m, C)
            k_pillar = stats[p0:p1] @ w_pillar  # (pc, C)
            if per_point:
                out[sel[s0:s1]] = torch.relu(y + k_pillar[pillar[s0:s1] - p0])
                continue
            seg = (pillar[s0:s1] - p0 if p0 else pillar[s0:s1])[:, None].expand_as(y)  # sorted: a segment max
            if torch.is_grad_enabled():
                peak = y.new_empty(p1 - p0, channels).scatter_reduce_(0, seg, y, "amax", include_self=False)
                value = torch.relu(peak + k_pillar)
            else:  # relu(max y + k) == max(max y, -k) + k, exactly in float: the ReLU folds into the max
                value = torch.neg(k_pillar).scatter_reduce_(0, seg, y, "amax").add_(k_pillar)
            it = item_of[k]
            canvas[it].index_copy_(1, cell_p[p0:p1] - it * cells if it else cell_p[p0:p1], value.T)
        if per_point:
            return out.view(b, n, channels).transpose(1, 2)
        return canvas.view(b, channels, g.nx, g.ny)


def _zeros(shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
    """A zero float32 tensor; on the CPU from calloc (numpy), whose fresh pages the kernel hands out already
    zeroed, so the canvas is not written twice (torch.zeros would memset the pages the kernel just cleared)."""
    if like.device.type == "cpu" and like.dtype == torch.float32:
        return torch.from_numpy(np.zeros(shape, dtype=np.float32))
    return like.new_zeros(shape)


def _argsort(key: torch.Tensor) -> torch.Tensor:
    """Indices that sort an int64 vector (numpy's on the CPU: several times faster there than torch.sort)."""
    if key.device.type == "cpu":
        return torch.from_numpy(np.argsort(key.numpy()))
    return torch.argsort(key)


# ---------------------------------------------------------------------------------------------
# config + registration
# ---------------------------------------------------------------------------------------------
@ENCODERS.register("dynamic_pillars", config=DynamicPillarsConfig,
                   summary="dynamic-voxelization pillars: per-point Linear+BN+ReLU, scatter-max to (C, L, W)")
def build_dynamic_pillars(cfg: DynamicPillarsConfig) -> PillarFeatureEncoder:
    return PillarFeatureEncoder(grid=cfg.grid, point_dims=cfg.point_dims, out_channels=cfg.out_channels,
                                center_z=cfg.center_z)
