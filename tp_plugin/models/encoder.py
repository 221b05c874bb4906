"""Pillar feature encoder (the paper's section 3.3.1): points -> BEV pseudo-image (B, C, L, W).

Dynamic pillarization decorates every point, a per-point Linear (1x1 Conv1d) + BN + ReLU lifts it
to C channels, and a scatter-max puts each pillar's channel-wise maximum on a fixed L x W canvas
(no max-pool over a fixed points-per-pillar axis: there is none). H indexes x, W indexes y.

Padding and invalid points never matter: their encoded features are zeroed before the scatter-max
(a max of non-negative values over a zero canvas), their pillar-mean weight is zero, and the batch
norm takes its training statistics over valid points only.
The whole module is pure torch with static shapes and exports with torch.onnx at opset >= 18.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from tp_plugin.data.types import BevGrid
from tp_plugin.registries import ENCODERS

from .encoder_config import DynamicPillarsConfig
from .pillars import DynamicPillarizer, PillarPoints, scatter_max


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
        """Per-point encoded features (B, C, N) (>= 0, zero where invalid) and the pillarized points."""
        pp = self.pillarizer(points, mask)
        feats = torch.relu(self.norm(self.linear(pp.features), pp.valid))
        return feats * pp.valid.unsqueeze(1).to(feats.dtype), pp

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        feats, pp = self.point_features(points, mask)
        g = self.grid
        canvas = scatter_max(feats, pp.index, self.pillarizer.num_cells)
        return canvas.view(feats.shape[0], self.out_channels, g.nx, g.ny)


# ---------------------------------------------------------------------------------------------
# config + registration
# ---------------------------------------------------------------------------------------------
@ENCODERS.register("dynamic_pillars", config=DynamicPillarsConfig,
                   summary="dynamic-voxelization pillars: per-point Linear+BN+ReLU, scatter-max to (C, L, W)")
def build_dynamic_pillars(cfg: DynamicPillarsConfig) -> PillarFeatureEncoder:
    return PillarFeatureEncoder(grid=cfg.grid, point_dims=cfg.point_dims, out_channels=cfg.out_channels,
                                center_z=cfg.center_z)
