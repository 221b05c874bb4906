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
    cls_logits: Any,
    box: Any,
    grid: BevGrid,
    score_threshold: float | Sequence[float] = 0.3,
    max_candidates: int | None = None,
    min_size: float = 0.01,
    local_max_kernel: int | None = None,
) -> list[Boxes]:
    """Scored Boxes in the ego frame for every batch item.

    The maps are numpy arrays (onnxruntime's outputs) or torch tensors (any device; gradients are not
    followed). grid is the head-output grid (its nx, ny must equal the maps' H, W). max_candidates keeps
    only the highest-scoring cells per item (after the other filters; ties: the first cell in row-major
    order); min_size raises degenerate extents (a ReLU can output 0) so every box has a positive size, as
    the metrics require. local_max_kernel k keeps only cells whose best class probability is the maximum
    of that class's map in the k x k window around them (see the module docstring); None keeps every cell.

    In numpy, not torch: a frame's maps are small and its kept cells few, where each torch call's fixed
    cost outweighed its work (1.2 ms a lite-120m frame in 25 calls; docs/benchmarks.md).
    """
    logits = _as_array(cls_logits)
    params = _as_array(box)
    _check_shapes(logits, params, grid)
    thresholds = np.asarray(score_thresholds(score_threshold, logits.shape[1] - 1), dtype=np.float32)
    check_local_max_kernel(local_max_kernel)
    logits = logits.astype(np.float32, copy=False)
    # The softmax over the class axis, as torch.softmax computes it: exp(l - max) / sum.
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    total = e.sum(axis=1)  # (B, H, W)
    foreground = e[:, 1:]
    # The best class per cell, the first one on a tie (as torch.max), by a loop over the few classes with
    # whole-map operations: a tenth of np.argmax over the class axis on a lite-120m map.
    best = foreground.max(axis=1)
    label = np.zeros(best.shape, dtype=np.intp)
    for k in range(foreground.shape[1] - 1, 0, -1):
        label = np.where(foreground[:, k] == best, k, label)
    # max_k(e_k) / s equals max_k(e_k / s) exactly (a correctly rounded division is monotone).
    score = best / total
    keep = score >= thresholds[label]
    if local_max_kernel is not None and local_max_kernel > 1:
        keep &= _class_local_max(foreground / total[:, None], label, local_max_kernel)
    results = []
    for b in range(logits.shape[0]):
        ii, jj = np.nonzero(keep[b])
        s = score[b, ii, jj]
        if max_candidates is not None and len(s) > max_candidates:
            top = np.sort(np.argsort(-s, kind="stable")[:max_candidates])
            ii, jj, s = ii[top], jj[top], s[top]
        cells = params[b][:, ii, jj].astype(np.float64)  # (8, K)
        results.append(_boxes_from_cells(ii, jj, cells, label[b, ii, jj], s, grid, min_size))
    return results


def decode_head(output: Any, grid: BevGrid, score_threshold: float | Sequence[float] = 0.3,
                max_candidates: int | None = None, local_max_kernel: int | None = None) -> list[Boxes]:
    """decode_head_maps for a HeadOutput-like object with ``cls_logits`` and ``box`` attributes."""
    return decode_head_maps(output.cls_logits, output.box, grid, score_threshold, max_candidates,
                            local_max_kernel=local_max_kernel)


def _as_array(maps: Any) -> np.ndarray:
    """A numpy view of a map: torch tensors leave the graph and the device (no torch import here)."""
    if hasattr(maps, "detach"):
        maps = maps.detach().cpu().numpy()
    return np.asarray(maps)


def _class_local_max(probs: np.ndarray, label: np.ndarray, kernel: int) -> np.ndarray:
    """(B, H, W) bool: the cell's probability of its label is the max of that class's k x k window
    (the window clipped at the borders)."""
    r = kernel // 2
    padded = np.pad(probs, ((0, 0), (0, 0), (r, r), (r, r)), constant_values=-np.inf)
    pooled = np.lib.stride_tricks.sliding_window_view(padded, (kernel, kernel), axis=(2, 3)).max(axis=(-2, -1))
    index = label[:, None]
    return (np.take_along_axis(probs, index, axis=1) >= np.take_along_axis(pooled, index, axis=1))[:, 0]


def _boxes_from_cells(ii: np.ndarray, jj: np.ndarray, cells: np.ndarray, label: np.ndarray,
                      score: np.ndarray, grid: BevGrid, min_size: float) -> Boxes:
    c = grid.cell_size
    center = np.empty((len(ii), 3), dtype=np.float64)
    center[:, 0] = grid.x_range[0] + (ii + 0.5) * c + cells[0]
    center[:, 1] = grid.y_range[0] + (jj + 0.5) * c + cells[1]
    center[:, 2] = cells[2]
    return Boxes(
        center=center,
        size=np.maximum(cells[3:6].T, min_size),
        yaw=np.arctan2(cells[6], cells[7]),
        label=label.astype(np.int64),
        score=score.astype(np.float64),
    )


def _check_shapes(logits: np.ndarray, params: np.ndarray, grid: BevGrid) -> None:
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
