"""Decode the detection head's maps into Boxes, one per batch item (before NMS).

Head layout (docs/export.md, dense.onnx outputs): ``cls_logits`` (B, 1 + C, H, W) raw logits with channel 0
background and channel k + 1 = CLASS_NAMES[k]; ``box`` (B, 8, H, W) with channels dx, dy, z, l, w,
h, sin(yaw), cos(yaw). H indexes x and W indexes y on the head grid: cell (i, j) has its centre at
``x_min + (i + 0.5) * c, y_min + (j + 0.5) * c`` with c the head cell size (the pillar grid
downsampled by the backbone stride, e.g. ``BevGrid().downsampled(2)``).

Each cell yields at most one box: the foreground class with the highest softmax probability,
kept when that probability reaches the class's score threshold. With ``local_max_kernel`` k, a cell
is kept only where that probability is also the maximum of its class's probability map over the
k x k cells around it (ties kept): a per-cell head puts one blob of high scores on each object, so
this drops most of the blob's duplicates before NMS (the trade-off: the pipeline module).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from tp_plugin.data.types import CLASS_NAMES, BevGrid, Boxes

BOX_CHANNELS = 8


def score_thresholds(threshold: float | Sequence[float], num_classes: int = len(CLASS_NAMES)) -> tuple[float, ...]:
    """A per-class threshold tuple from one value or one value per class, validated to [0, 1]."""
    values = tuple(map(float, threshold)) if isinstance(threshold, Iterable) else (float(threshold),) * num_classes
    if len(values) != num_classes:
        raise ValueError(f"need 1 or {num_classes} score thresholds ({', '.join(CLASS_NAMES)}), got {len(values)}")
    if any(not 0.0 <= v <= 1.0 for v in values):
        raise ValueError(f"score thresholds must be in [0, 1], got {values}")
    return values


def check_local_max_kernel(kernel: int | None) -> int | None:
    """The local-maximum window (odd, >= 1; 1 keeps every cell) or None (no filter)."""
    if kernel is not None and (isinstance(kernel, bool) or kernel < 1 or kernel % 2 == 0):
        raise ValueError(f"local_max_kernel must be an odd integer >= 1 or None, got {kernel!r}")
    return kernel


def decode_head_maps(
    cls_logits: torch.Tensor | np.ndarray,
    box: torch.Tensor | np.ndarray,
    grid: BevGrid,
    score_threshold: float | Sequence[float] = 0.3,
    max_candidates: int | None = None,
    min_size: float = 0.01,
    local_max_kernel: int | None = None,
) -> list[Boxes]:
    """Scored Boxes in the ego frame for every batch item.

    grid is the head-output grid (its nx, ny must equal the maps' H, W). max_candidates keeps only
    the highest-scoring cells per item (after the other filters); min_size raises degenerate extents
    (a ReLU can output 0) so every box has a positive size, as the metrics require.
    local_max_kernel k keeps only cells whose best class probability is the maximum of that class's
    map in the k x k window around them (see the module docstring); None keeps every cell.
    """
    logits = torch.as_tensor(cls_logits)
    params = torch.as_tensor(box)
    _check_shapes(logits, params, grid)
    thresholds = score_thresholds(score_threshold, logits.shape[1] - 1)
    check_local_max_kernel(local_max_kernel)
    with torch.no_grad():
        probs = torch.softmax(logits.float(), dim=1)[:, 1:]
        score, label = probs.max(dim=1)  # (B, H, W)
        thr = torch.tensor(thresholds, dtype=score.dtype, device=score.device)[label]
        keep = score >= thr
        if local_max_kernel is not None and local_max_kernel > 1:
            keep &= _class_local_max(probs, label, local_max_kernel)
        results = []
        for b in range(logits.shape[0]):
            ii, jj = torch.nonzero(keep[b], as_tuple=True)
            s = score[b, ii, jj]
            if max_candidates is not None and len(s) > max_candidates:
                top = torch.topk(s, max_candidates).indices
                ii, jj, s = ii[top], jj[top], s[top]
            cells = params[b][:, ii, jj].double()  # (8, K)
            results.append(_boxes_from_cells(ii, jj, cells, label[b, ii, jj], s, grid, min_size))
    return results


def decode_head(output: Any, grid: BevGrid, score_threshold: float | Sequence[float] = 0.3,
                max_candidates: int | None = None, local_max_kernel: int | None = None) -> list[Boxes]:
    """decode_head_maps for a HeadOutput-like object with ``cls_logits`` and ``box`` attributes."""
    return decode_head_maps(output.cls_logits, output.box, grid, score_threshold, max_candidates,
                            local_max_kernel=local_max_kernel)


def _class_local_max(probs: torch.Tensor, label: torch.Tensor, kernel: int) -> torch.Tensor:
    """(B, H, W) bool: the cell's probability of its label is the max of that class's k x k window."""
    pooled = F.max_pool2d(probs, kernel, stride=1, padding=kernel // 2)  # pads with -inf
    index = label.unsqueeze(1)
    return (probs.gather(1, index) >= pooled.gather(1, index)).squeeze(1)


def _boxes_from_cells(ii: torch.Tensor, jj: torch.Tensor, cells: torch.Tensor, label: torch.Tensor,
                      score: torch.Tensor, grid: BevGrid, min_size: float) -> Boxes:
    c = grid.cell_size
    cell_x = grid.x_range[0] + (ii.double() + 0.5) * c
    cell_y = grid.y_range[0] + (jj.double() + 0.5) * c
    center = torch.stack([cell_x + cells[0], cell_y + cells[1], cells[2]], dim=1)
    size = cells[3:6].T.clamp_min(min_size)
    yaw = torch.atan2(cells[6], cells[7])
    return Boxes(
        center=center.cpu().numpy(),
        size=size.cpu().numpy(),
        yaw=yaw.cpu().numpy(),
        label=label.cpu().numpy().astype(np.int64),
        score=score.double().cpu().numpy(),
    )


def _check_shapes(logits: torch.Tensor, params: torch.Tensor, grid: BevGrid) -> None:
    if logits.ndim != 4 or params.ndim != 4:
        raise ValueError(f"head maps must be 4-D (B, C, H, W); got cls_logits {tuple(logits.shape)}, "
                         f"box {tuple(params.shape)}")
    if logits.shape[1] != 1 + len(CLASS_NAMES):
        raise ValueError(f"cls_logits needs {1 + len(CLASS_NAMES)} channels (background + "
                         f"{', '.join(CLASS_NAMES)}), got {logits.shape[1]}")
    if params.shape[1] != BOX_CHANNELS:
        raise ValueError(f"box maps need {BOX_CHANNELS} channels (dx, dy, z, l, w, h, sin, cos), "
                         f"got {params.shape[1]}")
    if logits.shape[0] != params.shape[0] or logits.shape[2:] != params.shape[2:]:
        raise ValueError(f"cls_logits {tuple(logits.shape)} and box {tuple(params.shape)} disagree in B, H, W")
    if tuple(logits.shape[2:]) != (grid.nx, grid.ny):
        raise ValueError(f"head maps are {tuple(logits.shape[2:])} (H=x, W=y) but the grid has "
                         f"{grid.nx} x {grid.ny} cells of {grid.cell_size} m; pass the head grid "
                         "(e.g. grid.downsampled(2))")
