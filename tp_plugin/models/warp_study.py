"""The warp study: random feature maps with an exact ego-motion warp, to train and score motion modules.

Feature maps are sums of isotropic Gaussian blobs (random centres, widths of 0.6-1.5 cells and
per-channel amplitudes) defined in the previous ego frame. The exact warp into the current frame is
the same blobs at the moved centres R m + t, so the target needs no interpolation. A cell is scored
when its source point R^T (q - t) lies inside the previous map (minus a margin for crops, whose
borders are artificial). Relative warp error = ||(pred - target) . valid|| / ||target . valid||:
about 1.3 for no warp at all, 0 for a perfect warp.

Transforms are ZOD-like: forward motion U(0, 3 m) per scan (30 m/s at 10 Hz), lateral U(-0.5, 0.5 m),
yaw U(-0.03, 0.03 rad). Used by benchmarks/bench_motion_warp.py and by the motion tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from tp_plugin.data.types import BevGrid

from .motion import MAX_FORWARD_M, MAX_LATERAL_M, MAX_YAW_RAD, cell_centres, make_ego_map


class WarpBatch(NamedTuple):
    """One batch of the study: previous features, their exact warp, the scored cells and the inputs."""

    prev: torch.Tensor  # (B, C, H, W) in frame t-1
    target: torch.Tensor  # (B, C, H, W) the same scene in frame t
    valid: torch.Tensor  # (B, 1, H, W) 1 where the source lies inside the previous map
    ego_map: torch.Tensor  # (B, 8, H, W) make_ego_map(transform6, grid)
    transform6: torch.Tensor  # (B, 6) T(t-1 -> t)


def random_transforms(batch: int, gen: torch.Generator, forward_m: float = MAX_FORWARD_M,
                      lateral_m: float = MAX_LATERAL_M, yaw_rad: float = MAX_YAW_RAD) -> torch.Tensor:
    """(B, 6) T(t-1 -> t) = inv(pose_t) for pose_(t-1) = I and pose_t = (d, lateral, yaw)."""
    u = torch.rand(batch, 3, generator=gen, dtype=torch.float64)
    d, lat, yaw = forward_m * u[:, 0], lateral_m * (2 * u[:, 1] - 1), yaw_rad * (2 * u[:, 2] - 1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    tx, ty = -(c * d + s * lat), -(-s * d + c * lat)  # -R^T p
    return torch.stack([c, s, -s, c, tx, ty], dim=1).float()


def random_crop(grid: BevGrid, size: int, gen: torch.Generator) -> BevGrid:
    """A size x size cell window of `grid` at a random, cell-aligned position."""
    if size > min(grid.nx, grid.ny):
        raise ValueError(f"crop of {size} cells does not fit the {grid.nx} x {grid.ny} grid")
    i = int(torch.randint(0, grid.nx - size + 1, (1,), generator=gen))
    j = int(torch.randint(0, grid.ny - size + 1, (1,), generator=gen))
    c = grid.cell_size
    x0, y0 = grid.x_range[0] + i * c, grid.y_range[0] + j * c
    return BevGrid((x0, x0 + size * c), (y0, y0 + size * c), grid.z_range, c)


def _render(cx: torch.Tensor, cy: torch.Tensor, sigma: torch.Tensor, amp: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """Sum of blobs (B, n) with amplitudes (B, n, C) on the grid's cell centres -> (B, C, H, W) (separable)."""
    xs, ys = cell_centres(grid)
    gx = torch.exp(-((xs[None, None] - cx[..., None]) ** 2) / (2 * sigma[..., None] ** 2))  # (B, n, H)
    gy = torch.exp(-((ys[None, None] - cy[..., None]) ** 2) / (2 * sigma[..., None] ** 2))  # (B, n, W)
    b, n, c = amp.shape
    left = (amp.transpose(1, 2)[..., None] * gx[:, None]).permute(0, 1, 3, 2).reshape(b, c * gx.shape[2], n)
    return torch.bmm(left, gy).reshape(b, c, gx.shape[2], gy.shape[2])


def blob_warp_batch(grid: BevGrid, batch: int, channels: int, gen: torch.Generator, margin_cells: int = 0,
                    blobs_per_cell: float = 1 / 12, transform6: torch.Tensor | None = None,
                    motion: tuple[float, float, float] = (MAX_FORWARD_M, MAX_LATERAL_M, MAX_YAW_RAD)) -> WarpBatch:
    """A WarpBatch on `grid` (the memory grid or a crop of it) with random transforms.

    motion: (forward m, lateral m, yaw rad) bounds of `random_transforms` (ZOD-like by default).
    """
    t6 = random_transforms(batch, gen, *motion) if transform6 is None else transform6.float()
    c = grid.cell_size
    pad = 8.0  # metres of blobs around the map, so content enters the view as it would
    n = max(1, math.ceil(blobs_per_cell * grid.nx * grid.ny))
    u = torch.rand(batch, n, 3, generator=gen)
    cx = grid.x_range[0] - pad + u[..., 0] * (grid.x_range[1] - grid.x_range[0] + 2 * pad)
    cy = grid.y_range[0] - pad + u[..., 1] * (grid.y_range[1] - grid.y_range[0] + 2 * pad)
    sigma = (0.6 + 0.9 * u[..., 2]) * c
    amp = torch.randn(batch, n, channels, generator=gen)
    prev = _render(cx, cy, sigma, amp, grid)
    r11, r12, r21, r22, tx, ty = (t6[:, k : k + 1] for k in range(6))
    target = _render(r11 * cx + r12 * cy + tx, r21 * cx + r22 * cy + ty, sigma, amp, grid)
    xs, ys = cell_centres(grid)
    qx, qy = xs[None, :, None] - tx[..., None], ys[None, None, :] - ty[..., None]
    sx = r11[..., None] * qx + r21[..., None] * qy
    sy = r12[..., None] * qx + r22[..., None] * qy
    m = margin_cells * c
    valid = ((sx >= grid.x_range[0] + m) & (sx < grid.x_range[1] - m) & (sy >= grid.y_range[0] + m)
             & (sy < grid.y_range[1] - m)).float()[:, None]
    if margin_cells:
        valid[..., :margin_cells, :] = 0
        valid[..., -margin_cells:, :] = 0
        valid[..., :margin_cells] = 0
        valid[..., -margin_cells:] = 0
    return WarpBatch(prev, target, valid, make_ego_map(t6, grid), t6)


def relative_warp_error(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> float:
    """||(pred - target) . valid|| / ||target . valid||."""
    num = ((pred - target) * valid).pow(2).sum()
    den = (target * valid).pow(2).sum().clamp(min=1e-12)
    return float((num / den).sqrt())


class LiteralConvWarp(nn.Module):
    """The paper's literal form, for comparison: one k x k conv over concat[h, T broadcast (6 channels)]."""

    def __init__(self, channels: int, kernel_size: int = 7) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels + 6, channels, kernel_size, padding=kernel_size // 2)

    def forward(self, h: torch.Tensor, ego_map: torch.Tensor) -> torch.Tensor:
        return self.conv(torch.cat([h, ego_map[:, :6]], dim=1))


def train_warp(module: nn.Module, grid: BevGrid, steps: int, gen: torch.Generator, crop: int = 48,
               batch: int = 8, channels: int = 8, lr: float = 0.05, margin_cells: int = 4,
               motion: tuple[float, float, float] = (MAX_FORWARD_M, MAX_LATERAL_M, MAX_YAW_RAD)) -> list[float]:
    """Fit a motion module alone (h, ego_map) -> warped h by masked MSE on random crops of `grid`.

    Adam with a cosine-decayed learning rate; returns the loss of every step.
    """
    params = [p for p in module.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, steps))
    module.train()
    losses = []
    for _ in range(steps):
        b = blob_warp_batch(random_crop(grid, crop, gen), batch, channels, gen, margin_cells, motion=motion)
        out = module(b.prev, b.ego_map)
        loss = ((out - b.target) ** 2 * b.valid).sum() / (b.valid.sum().clamp(min=1.0) * channels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    module.eval()
    return losses
