"""The `conv` motion variant's auxiliary task (training only): decode the compensated state into the
previous scan's BEV occupancy expressed in the current frame.

Why this supervision. The paper adds an auxiliary head so that the transformed features "really sit
in the current frame", without saying what it predicts. We choose a label-free target that points
and poses alone give: take scan t-1's valid points (those the encoder saw: inside the pillar grid's
x, y, z ranges of frame t-1), move them into frame t with the same relative transform the network
gets, and mark the memory-grid cells they fall in. The head is two 1x1 convs, so it cannot move
anything itself: to predict the target from the compensated state, h(t-1) must hold the previous
occupancy and the motion module must put it in the right cells. Cells that only become visible at
t (outside frame t-1's grid) are simply empty in the target, which the warp also produces (zeros).

The loss is class-balanced binary cross-entropy (occupied and free cells weigh half each), because
occupancy on a 0.4 m grid is sparse (a few percent of the cells).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from tp_plugin.data.types import BevGrid


class AuxOccupancyHead(nn.Module):
    """Compensated state (B, C, H, W) -> occupancy logits (B, 1, H, W): 1x1 conv, ReLU, 1x1 conv."""

    def __init__(self, channels: int, hidden: int = 32) -> None:
        super().__init__()
        self.channels = channels
        self.net = nn.Sequential(nn.Conv2d(channels, hidden, 1), nn.ReLU(), nn.Conv2d(hidden, 1, 1))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        if h.dim() != 4 or h.shape[1] != self.channels:
            raise ValueError(f"aux head input must have shape (B, {self.channels}, H, W), got {tuple(h.shape)}")
        return self.net(h)


def previous_occupancy_target(points_prev: torch.Tensor, mask_prev: torch.Tensor, transform6: torch.Tensor,
                              pillar_grid: BevGrid, memory_grid: BevGrid) -> torch.Tensor:
    """Occupancy (B, 1, nx, ny) float {0, 1} of scan t-1's points in frame t on the memory grid.

    points_prev (B, N, D) x, y, z, ... in frame t-1; mask_prev (B, N) validity; transform6 (B, 6)
    T(t-1 -> t). Only points inside `pillar_grid` (frame t-1) count: what the encoder saw.
    """
    if points_prev.dim() != 3 or points_prev.shape[-1] < 3:
        raise ValueError(f"points_prev must have shape (B, N, >=3), got {tuple(points_prev.shape)}")
    if mask_prev.shape != points_prev.shape[:2]:
        raise ValueError(f"mask_prev must have shape {tuple(points_prev.shape[:2])}, got {tuple(mask_prev.shape)}")
    if transform6.shape != (points_prev.shape[0], 6):
        raise ValueError(f"transform6 must have shape ({points_prev.shape[0]}, 6), got {tuple(transform6.shape)}")
    with torch.no_grad():
        x, y, z = points_prev[..., 0], points_prev[..., 1], points_prev[..., 2]
        g = pillar_grid
        seen = mask_prev.bool() & torch.isfinite(points_prev[..., :3]).all(dim=-1)
        seen &= (x >= g.x_range[0]) & (x < g.x_range[1]) & (y >= g.y_range[0]) & (y < g.y_range[1])
        seen &= (z >= g.z_range[0]) & (z < g.z_range[1])
        t = transform6.to(points_prev.dtype)
        xc = t[:, 0:1] * x + t[:, 1:2] * y + t[:, 4:5]
        yc = t[:, 2:3] * x + t[:, 3:4] * y + t[:, 5:6]
        m = memory_grid
        ix = torch.floor((xc - m.x_range[0]) / m.cell_size)
        iy = torch.floor((yc - m.y_range[0]) / m.cell_size)
        inside = seen & (ix >= 0) & (ix < m.nx) & (iy >= 0) & (iy < m.ny)
        flat = torch.where(inside, ix.clamp(0, m.nx - 1).long() * m.ny + iy.clamp(0, m.ny - 1).long(),
                           torch.full_like(ix, m.nx * m.ny, dtype=torch.long))
        occ = points_prev.new_zeros(points_prev.shape[0], m.nx * m.ny + 1)
        occ.scatter_(1, flat, 1.0)
        return occ[:, : m.nx * m.ny].reshape(-1, 1, m.nx, m.ny)


def aux_occupancy_loss(logits: torch.Tensor | Sequence[torch.Tensor],
                       targets: torch.Tensor | Sequence[torch.Tensor]) -> torch.Tensor:
    """Class-balanced BCE between occupancy logits and {0, 1} targets (one pair or lists of pairs).

    Occupied and free cells each contribute half of the loss (over all pairs together); an
    all-free target reduces to plain BCE on the free cells.
    """
    if isinstance(logits, torch.Tensor):
        logits = [logits]
    if isinstance(targets, torch.Tensor):
        targets = [targets]
    if len(logits) != len(targets) or not logits:
        raise ValueError(f"need as many aux targets as logits (>= 1), got {len(logits)} and {len(targets)}")
    for lg, tg in zip(logits, targets, strict=True):
        if lg.shape != tg.shape:
            raise ValueError(f"aux logits {tuple(lg.shape)} and target {tuple(tg.shape)} shapes differ")
    lg = torch.cat([t.flatten() for t in logits])
    tg = torch.cat([t.flatten() for t in targets]).to(lg.dtype)
    bce = F.binary_cross_entropy_with_logits(lg, tg, reduction="none")
    pos = tg.sum()
    neg = tg.numel() - pos
    pos_term = (bce * tg).sum() / pos.clamp(min=1.0)
    neg_term = (bce * (1 - tg)).sum() / neg.clamp(min=1.0)
    return torch.where(pos > 0, 0.5 * (pos_term + neg_term), neg_term)
