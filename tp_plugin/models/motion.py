"""Ego-motion compensation of the hidden state h(t-1) (the paper's section 3.5): three variants.

All of them are registered in MOTION and share one call, ``motion(h_prev, ego_map) -> h_prev in the
current frame``, so the dense graph is the same for all: ``(bev, h_prev, ego_map) -> (head, h_new)``.

- ``conv`` (the paper's method, made able to do its job): a learned gated multi-tap shift, see
  tp_plugin.models.shift_warp. DLA ops only. Trained with the auxiliary occupancy head
  (tp_plugin.models.occupancy) during training.
- ``interpolation``: an exact-geometry bilinear warp (grid_sample). Not DLA (GridSample runs on GPU):
  the documented GPU-fallback variant. Kept isolated in its own module inside the dense graph. Its
  grid is the model's memory grid, which the timepillars model gives it (`BilinearWarp.bind_grid`).
- ``preprocessing``: no feature warp (identity). Past points are moved into the current frame before
  pillarization instead, so the state is a window of past clouds, not a feature map (see
  tp_plugin.models.detectors.timepillars); the window is the model's ``num_scans``.

Configs written before these values were derived carry them as keys (interpolation: ``x_range``,
``y_range``, ``cell_size``; preprocessing: ``num_scans``). `LegacyKeysConfig` still accepts them so
those configs load, and the timepillars config refuses them unless they equal what it derives
(`check_legacy_motion`); they are never written back.

The ego map (computed OUTSIDE the graph by `make_ego_map`) has EGO_CHANNELS = 8 channels on the
memory grid: the relative transform T(t-1 -> t) = inv(T_t) @ T_(t-1) reduced to (r11, r12, r21, r22,
tx, ty) and normalised (see `normalise_transform6`), broadcast to every cell, then the cell-centre
coordinates x / 50 m and y / 50 m of the current frame.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tp_plugin.data.types import BevGrid
from tp_plugin.registries import MOTION

from .motion_config import (  # noqa: F401  (re-exported)
    MAX_FORWARD_M,
    MAX_LATERAL_M,
    MAX_SHIFT_CELLS,
    MAX_YAW_RAD,
    ConvMotionConfig,
    InterpolationMotionConfig,
    LegacyKeysConfig,
    MotionConfig,
    PreprocessingMotionConfig,
    check_legacy_motion,
    required_shift_cells,
)
from .shift_warp import ShiftWarp

EGO_CHANNELS = ("r11", "r12", "r21", "r22", "tx", "ty", "x", "y")
EGO_YAW_SCALE = 0.03  # rad: r12, r21 are divided by sin(0.03); r11, r22 - 1 by 1 - cos(0.03)
EGO_TRANSLATION_SCALE = 3.0  # m: tx, ty are divided by 3 m (30 m/s at 10 Hz)
EGO_COORD_SCALE = 50.0  # m: cell coordinates are divided by 50 m


# ---------------------------------------------------------------------------------------------
# the ego map (host side, outside the graph)
# ---------------------------------------------------------------------------------------------
def check_transform6(transform6: torch.Tensor | np.ndarray, batch: int | None = None) -> torch.Tensor:
    """(B, 6) float32 tensor (r11, r12, r21, r22, tx, ty), or a ValueError naming the expected shape."""
    t = torch.as_tensor(np.asarray(transform6) if not isinstance(transform6, torch.Tensor) else transform6)
    if t.dim() != 2 or t.shape[1] != 6 or (batch is not None and t.shape[0] != batch):
        rows = "B" if batch is None else str(batch)
        raise ValueError(f"transform6 must have shape ({rows}, 6) (r11, r12, r21, r22, tx, ty), "
                         f"got {tuple(t.shape)}")
    if not t.dtype.is_floating_point:
        raise ValueError(f"transform6 must be a float tensor of shape (B, 6), got dtype {t.dtype}")
    if not torch.isfinite(t).all():
        raise ValueError("transform6 must be finite")
    return t.float()


def identity_transform6(batch: int, device: torch.device | str | None = None) -> torch.Tensor:
    """(B, 6) identity transforms: no motion (used on a reset, where the state is zero anyway)."""
    return torch.tensor([1.0, 0.0, 0.0, 1.0, 0.0, 0.0], device=device).repeat(batch, 1)


def normalise_transform6(transform6: torch.Tensor | np.ndarray) -> torch.Tensor:
    """(B, 6) -> (B, 6) of order 1 within the ZOD-like range (keeps FP16 precision on the DLA)."""
    t = check_transform6(transform6)
    s, c = math.sin(EGO_YAW_SCALE), 1.0 - math.cos(EGO_YAW_SCALE)
    scale = t.new_tensor([c, s, s, c, EGO_TRANSLATION_SCALE, EGO_TRANSLATION_SCALE])
    shift = t.new_tensor([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    return (t - shift) / scale


def denormalise_transform6(norm: torch.Tensor) -> torch.Tensor:
    """Inverse of `normalise_transform6`, on any (..., 6, ...) layout with the 6 values on dim 1."""
    s, c = math.sin(EGO_YAW_SCALE), 1.0 - math.cos(EGO_YAW_SCALE)
    shape = [1, 6] + [1] * (norm.dim() - 2)
    scale = norm.new_tensor([c, s, s, c, EGO_TRANSLATION_SCALE, EGO_TRANSLATION_SCALE]).view(shape)
    shift = norm.new_tensor([1.0, 0.0, 0.0, 1.0, 0.0, 0.0]).view(shape)
    return norm * scale + shift


def cell_centres(grid: BevGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """x (nx,) and y (ny,) cell-centre coordinates in metres, float32."""
    c = grid.cell_size
    xs = grid.x_range[0] + (torch.arange(grid.nx, dtype=torch.float64) + 0.5) * c
    ys = grid.y_range[0] + (torch.arange(grid.ny, dtype=torch.float64) + 0.5) * c
    return xs.float(), ys.float()


def make_ego_map(transform6: torch.Tensor | np.ndarray, grid: BevGrid) -> torch.Tensor:
    """(B, 6) relative transforms -> the ego map (B, 8, nx, ny) on `grid` (the memory grid).

    Channels EGO_CHANNELS: the normalised transform broadcast to every cell, then x / 50 m and
    y / 50 m of each cell centre in the current frame. Plain torch outside any graph.
    """
    t = normalise_transform6(transform6)
    b = t.shape[0]
    xs, ys = cell_centres(grid)
    xs, ys = xs.to(t.device), ys.to(t.device)
    coords = torch.stack([xs[:, None].expand(grid.nx, grid.ny), ys[None, :].expand(grid.nx, grid.ny)])
    values = t[:, :, None, None].expand(b, 6, grid.nx, grid.ny)
    return torch.cat([values, (coords / EGO_COORD_SCALE)[None].expand(b, 2, grid.nx, grid.ny)], dim=1).contiguous()




# ---------------------------------------------------------------------------------------------
# the interpolation and preprocessing variants
# ---------------------------------------------------------------------------------------------
class BilinearWarp(nn.Module):
    """Exact-geometry warp: h_cur(q) = bilinear sample of h_prev at R^T (q - t); zeros outside.

    The transform and the cell coordinates are read from the ego map; the grid (the memory grid, to
    normalise the sample positions) is given here or by the model that holds the warp (`bind_grid`).
    Integer-cell translations are exact. Uses GridSample: not DLA (GPU fallback).
    """

    needs_point_window = False

    def __init__(self, channels: int, grid: BevGrid | None = None) -> None:
        super().__init__()
        self.channels = channels
        self.grid = grid

    def bind_grid(self, grid: BevGrid) -> None:
        """Work on `grid` (the model's memory grid); ValueError if the warp was made for another grid."""
        if self.grid is not None and self.grid != grid:
            raise ValueError(f"the interpolation warp was made for the grid {self.grid}, not the model's memory "
                             f"grid {grid}")
        self.grid = grid

    def forward(self, h: torch.Tensor, ego_map: torch.Tensor) -> torch.Tensor:
        if self.grid is None:
            raise ValueError("BilinearWarp has no grid: give it one, or build it inside a timepillars model, "
                             "which gives it its memory grid")
        if ego_map.shape[1] != len(EGO_CHANNELS) or ego_map.shape[2:] != h.shape[2:]:
            raise ValueError(f"ego_map must have shape (B, {len(EGO_CHANNELS)}, {h.shape[2]}, {h.shape[3]}), "
                             f"got {tuple(ego_map.shape)}")
        t = denormalise_transform6(ego_map[:, :6])
        r11, r12, r21, r22, tx, ty = (t[:, i] for i in range(6))
        x = ego_map[:, 6] * EGO_COORD_SCALE - tx
        y = ego_map[:, 7] * EGO_COORD_SCALE - ty
        sx = r11 * x + r21 * y  # R^T (q - t), in the previous frame
        sy = r12 * x + r22 * y
        g = self.grid
        gx = (sy - g.y_range[0]) / (g.y_range[1] - g.y_range[0]) * 2 - 1  # grid_sample x runs along W (y)
        gy = (sx - g.x_range[0]) / (g.x_range[1] - g.x_range[0]) * 2 - 1
        return F.grid_sample(h, torch.stack([gx, gy], dim=-1), mode="bilinear", padding_mode="zeros",
                             align_corners=False)


class NoWarp(nn.Module):
    """Identity: the `preprocessing` variant (points are compensated instead) and the no-warp baseline.

    The window of clouds is the model's `num_scans`; the warp itself has no scan count.
    """

    def __init__(self, channels: int, needs_point_window: bool = True) -> None:
        super().__init__()
        self.channels = channels
        self.needs_point_window = needs_point_window

    def forward(self, h: torch.Tensor, ego_map: torch.Tensor) -> torch.Tensor:
        return h


class ConvMotion(ShiftWarp):
    """The `conv` variant: ShiftWarp on the 8-channel ego map of `make_ego_map`."""

    needs_point_window = False

    def __init__(self, channels: int, max_shift_cells: int = 11, chunk_channels: int | None = None,
                 init_cell_size: float | None = None) -> None:
        super().__init__(channels, len(EGO_CHANNELS), 6, max_shift_cells, chunk_channels)
        if init_cell_size is not None:
            self.set_analytic(init_cell_size)

    def set_analytic(self, cell_size: float) -> None:  # type: ignore[override]
        """Start from the exact rigid warp for a memory grid of `cell_size` metres."""
        super().set_analytic(cell_size, EGO_TRANSLATION_SCALE, EGO_YAW_SCALE, EGO_COORD_SCALE)


# ---------------------------------------------------------------------------------------------
# configs + registration
# ---------------------------------------------------------------------------------------------
@MOTION.register("conv", config=ConvMotionConfig,
                 summary="learned gated multi-tap shift on [T, x, y] (DLA ops), with an auxiliary occupancy head")
def build_conv_motion(cfg: ConvMotionConfig) -> ConvMotion:
    return ConvMotion(cfg.channels, cfg.max_shift_cells, cfg.chunk_channels, cfg.init_cell_size)


@MOTION.register("interpolation", config=InterpolationMotionConfig,
                 summary="bilinear warp of h by the relative transform (grid_sample: GPU fallback, not DLA)")
def build_interpolation_motion(cfg: InterpolationMotionConfig) -> BilinearWarp:
    return BilinearWarp(cfg.channels)  # the timepillars model binds its memory grid


@MOTION.register("preprocessing", config=PreprocessingMotionConfig,
                 summary="no feature warp: past clouds are moved into the current frame before pillarization")
def build_preprocessing_motion(cfg: PreprocessingMotionConfig) -> NoWarp:
    return NoWarp(cfg.channels)
