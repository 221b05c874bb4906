"""Training targets on the head grid: which cells are positives of which box, and which are masked.

Assignment rule (H indexes x, W indexes y; cell (i, j) has its centre at
``x_min + (i + 0.5) c, y_min + (j + 0.5) c`` with c the head cell size):

1. A box's cells are the cells whose centre lies inside its rotated BEV footprint (length along the
   heading, width across it; a centre on the boundary counts as inside), plus always the cell that
   contains the box centre when that centre is inside the grid. A box smaller than a cell (a 0.6 m
   pedestrian on 0.8 m cells) therefore still gets a positive.
2. Boxes with ``ignore`` True, or whose ``visible[b][m]`` is False (no point of the box in the
   model's input scans; ``visible`` None means every box is visible), are not positives. Every
   other box is a positive box and claims its cells.
3. A cell claimed by several positive boxes goes to the box whose centre is nearest (in BEV) to the
   cell centre; an exact tie goes to the box listed first.
4. Cells of ignored or invisible boxes are masked out of both losses (``valid`` False) unless a
   positive box claims them. All other cells are valid: positives of their box, or background.
5. Boxes partly outside the grid keep their cells inside it; boxes wholly outside give nothing.

Regression targets per positive cell, in the head's encoding (``tp_plugin.models.head``):
``dx = cx - cell_x, dy = cy - cell_y, z = cz, l, w, h, sin(yaw), cos(yaw)``; zero elsewhere, so
``decode_head_maps`` on the targets gives the owning box back at every positive cell.

The loop runs over boxes only; each step is vectorised over the window of cells around its box.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from tp_plugin.data.types import CLASS_NAMES, BevGrid, Boxes

BOX_TARGET_CHANNELS = 8


class HeadTargets(NamedTuple):
    """Per-cell targets for a batch, on the head grid (H = grid.nx along x, W = grid.ny along y)."""

    labels: torch.Tensor  # (B, H, W) int64: 0 background, k + 1 = CLASS_NAMES[k]
    box: torch.Tensor  # (B, 8, H, W) float32: dx, dy, z, l, w, h, sin, cos (0 off positives)
    positive: torch.Tensor  # (B, H, W) bool
    valid: torch.Tensor  # (B, H, W) bool: False where a cell is masked out of both losses


class _Window(NamedTuple):
    """A box's cells as a boolean mask over the index window [i0, i1) x [j0, j1)."""

    i0: int
    i1: int
    j0: int
    j1: int
    mask: np.ndarray  # (i1 - i0, j1 - j0) bool
    dist2: np.ndarray  # (i1 - i0, j1 - j0) float64: squared BEV distance of cell centre to box centre


def assign_targets(boxes: Sequence[Boxes], grid: BevGrid,
                   visible: Sequence[np.ndarray | None] | None = None) -> HeadTargets:
    """HeadTargets for one Boxes per batch item on the head grid; see the module docstring for the rule.

    visible, when given, holds one (M,) bool array (or None: all visible) per batch item.
    """
    if visible is not None and len(visible) != len(boxes):
        raise ValueError(f"visible has {len(visible)} entries but boxes has {len(boxes)} batch items")
    if len(boxes) == 0:
        raise ValueError("assign_targets needs at least one batch item")
    shape = (len(boxes), grid.nx, grid.ny)
    labels = np.zeros(shape, dtype=np.int64)
    box = np.zeros((len(boxes), BOX_TARGET_CHANNELS, grid.nx, grid.ny), dtype=np.float32)
    positive = np.zeros(shape, dtype=bool)
    valid = np.zeros(shape, dtype=bool)
    for n, frame in enumerate(boxes):
        _assign_frame(frame, grid, None if visible is None else visible[n], labels[n], box[n], positive[n], valid[n])
    return HeadTargets(torch.from_numpy(labels), torch.from_numpy(box), torch.from_numpy(positive),
                       torch.from_numpy(valid))


def class_cell_counts(targets: HeadTargets) -> np.ndarray:
    """Number of valid cells per label 0..K (background first): the input of class frequencies."""
    counts = torch.bincount(targets.labels[targets.valid].reshape(-1), minlength=1 + len(CLASS_NAMES))
    return counts.cpu().numpy().astype(np.int64)


def _assign_frame(boxes: Boxes, grid: BevGrid, visible: np.ndarray | None, labels: np.ndarray, box: np.ndarray,
                  positive: np.ndarray, valid: np.ndarray) -> None:
    """Fill one frame's zeroed labels (H, W), box (8, H, W), positive (H, W) and valid (H, W) in place."""
    _check_boxes(boxes)
    m = len(boxes)
    if visible is None:
        shown = np.ones(m, dtype=bool)
    else:
        shown = np.asarray(visible, dtype=bool).reshape(-1)
        if len(shown) != m:
            raise ValueError(f"visible has {len(shown)} entries for a frame with {m} boxes")
    is_positive = shown & ~boxes.ignore
    nx, ny = grid.nx, grid.ny
    best = np.full((nx, ny), np.inf)
    owner = np.full((nx, ny), -1, dtype=np.int64)
    masked = np.zeros((nx, ny), dtype=bool)
    for k in range(m):
        win = _box_window(boxes, k, grid)
        if win is None:
            continue
        cells = (slice(win.i0, win.i1), slice(win.j0, win.j1))
        if is_positive[k]:
            best_view, owner_view = best[cells], owner[cells]  # views: written in place
            wins = win.mask & (win.dist2 < best_view)
            best_view[wins] = win.dist2[wins]
            owner_view[wins] = k
        else:
            masked[cells] |= win.mask
    np.greater_equal(owner, 0, out=positive)
    np.logical_or(positive, ~masked, out=valid)
    ii, jj = np.nonzero(positive)
    own = owner[ii, jj]
    labels[ii, jj] = boxes.label[own] + 1
    cell_x, cell_y = _cell_centres(grid, ii, jj)
    box[:, ii, jj] = np.stack([
        boxes.center[own, 0] - cell_x, boxes.center[own, 1] - cell_y, boxes.center[own, 2],
        boxes.size[own, 0], boxes.size[own, 1], boxes.size[own, 2],
        np.sin(boxes.yaw[own]), np.cos(boxes.yaw[own]),
    ])


def _box_window(boxes: Boxes, k: int, grid: BevGrid) -> _Window | None:
    """The footprint cells plus the centre cell of box k, or None when it has no cell in the grid."""
    c = grid.cell_size
    x0, y0 = grid.x_range[0], grid.y_range[0]
    cx, cy = boxes.center[k, 0], boxes.center[k, 1]
    length, width = boxes.size[k, 0], boxes.size[k, 1]
    cos, sin = np.cos(boxes.yaw[k]), np.sin(boxes.yaw[k])
    half_x = 0.5 * (abs(cos) * length + abs(sin) * width)  # half extents of the axis-aligned hull
    half_y = 0.5 * (abs(sin) * length + abs(cos) * width)
    ci, cj = int(np.floor((cx - x0) / c)), int(np.floor((cy - y0) / c))  # the centre cell
    # Cells whose centre may lie in the hull, one spare cell each side against rounding.
    i0 = min(int(np.floor((cx - half_x - x0) / c - 0.5)) - 1, ci)
    i1 = max(int(np.ceil((cx + half_x - x0) / c - 0.5)) + 1, ci) + 1
    j0 = min(int(np.floor((cy - half_y - y0) / c - 0.5)) - 1, cj)
    j1 = max(int(np.ceil((cy + half_y - y0) / c - 0.5)) + 1, cj) + 1
    i0, i1 = max(i0, 0), min(i1, grid.nx)
    j0, j1 = max(j0, 0), min(j1, grid.ny)
    if i0 >= i1 or j0 >= j1:
        return None
    xs, ys = _cell_centres(grid, np.arange(i0, i1), np.arange(j0, j1))
    rel_x, rel_y = xs[:, None] - cx, ys[None, :] - cy
    along = rel_x * cos + rel_y * sin
    across = -rel_x * sin + rel_y * cos
    mask = (np.abs(along) <= 0.5 * length) & (np.abs(across) <= 0.5 * width)
    if i0 <= ci < i1 and j0 <= cj < j1:
        mask[ci - i0, cj - j0] = True
    if not mask.any():
        return None
    dist2 = (cx - xs[:, None]) ** 2 + (cy - ys[None, :]) ** 2
    return _Window(i0, i1, j0, j1, mask, dist2)


def _cell_centres(grid: BevGrid, ii: np.ndarray, jj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """BEV centres (x of rows ii, y of columns jj) of head cells."""
    c = grid.cell_size
    return grid.x_range[0] + (ii + 0.5) * c, grid.y_range[0] + (jj + 0.5) * c


def _check_boxes(boxes: Boxes) -> None:
    """ValueError on labels outside CLASS_NAMES, non-finite values or negative sizes."""
    if len(boxes) == 0:
        return
    bad = (boxes.label < 0) | (boxes.label >= len(CLASS_NAMES))
    if bad.any():
        raise ValueError(f"box labels must be class ids 0..{len(CLASS_NAMES) - 1} ({', '.join(CLASS_NAMES)}), "
                         f"got {sorted(set(boxes.label[bad].tolist()))}")
    values = np.concatenate([boxes.center, boxes.size, boxes.yaw[:, None]], axis=1)
    if not np.isfinite(values).all():
        raise ValueError("boxes must have finite centres, sizes and yaws")
    if (boxes.size < 0).any():
        raise ValueError(f"box sizes must be >= 0, got minimum {boxes.size.min()}")
