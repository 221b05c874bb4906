"""The optional local-maximum filter of decode against a loop over windows, and its trade-off."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tp_plugin.data.types import BevGrid
from tp_plugin.postprocess.decode import decode_head_maps
from tp_plugin.postprocess.pipeline import PostprocessConfig, postprocess

GRID = BevGrid(x_range=(0.0, 24.0), y_range=(-8.0, 8.0), cell_size=1.0)  # 24 x 16 cells


def expected_cells(logits: np.ndarray, threshold: float, kernel: int) -> set[tuple[int, int, int]]:
    """(b, i, j) of the cells whose best class peaks in its k x k window (borders clipped, ties kept).

    The probabilities are the decoder's float32 softmax, so that ties are ties in the same numbers.
    """
    probs = torch.softmax(torch.from_numpy(logits.astype(np.float32)), dim=1)[:, 1:].numpy()
    out = set()
    r = kernel // 2
    for b in range(probs.shape[0]):
        for i in range(probs.shape[2]):
            for j in range(probs.shape[3]):
                c = int(np.argmax(probs[b, :, i, j]))
                p = probs[b, c, i, j]
                window = probs[b, c, max(0, i - r):i + r + 1, max(0, j - r):j + r + 1]
                if p >= threshold and p >= window.max():
                    out.add((b, i, j))
    return out


def decoded_cells(boxes_per_item: list, grid: BevGrid) -> set[tuple[int, int, int]]:
    """Cells of decoded boxes whose box channels are zero (the box sits at the cell centre)."""
    cells = set()
    for b, boxes in enumerate(boxes_per_item):
        ii = np.floor((boxes.center[:, 0] - grid.x_range[0]) / grid.cell_size).astype(int)
        jj = np.floor((boxes.center[:, 1] - grid.y_range[0]) / grid.cell_size).astype(int)
        cells |= {(b, i, j) for i, j in zip(ii.tolist(), jj.tolist(), strict=True)}
    return cells


def maps(logits: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    box = torch.zeros(logits.shape[0], 8, *logits.shape[2:])
    box[:, 3:6] = 1.0
    box[:, 7] = 1.0
    return torch.from_numpy(logits.astype(np.float32)), box


@pytest.mark.parametrize(("kernel", "quantum"), [(3, 0.0), (3, 0.5), (5, 0.0), (5, 1.0)])
def test_filter_matches_a_loop_over_windows(kernel: int, quantum: float) -> None:
    rng = np.random.default_rng(kernel + int(4 * quantum))
    logits = rng.normal(0.0, 1.5, (2, 4, GRID.nx, GRID.ny))
    if quantum:
        logits = np.round(logits / quantum) * quantum  # plateaus: equal neighbours, all kept
        logits += 1e-3 * np.arange(4)[None, :, None, None]  # but no tie between classes in a cell
    cls, box = maps(logits)
    out = decode_head_maps(cls, box, GRID, 0.1, local_max_kernel=kernel)
    got, expected = decoded_cells(out, GRID), expected_cells(logits, 0.1, kernel)
    assert got == expected
    assert 0 < len(got) < 0.6 * 2 * GRID.nx * GRID.ny
    everything = decode_head_maps(cls, box, GRID, 0.1)
    assert sum(len(b) for b in out) == len(got) < sum(len(b) for b in everything)


def test_kernel_one_and_none_keep_every_cell() -> None:
    cls, box = maps(np.random.default_rng(0).normal(0.0, 1.0, (1, 4, GRID.nx, GRID.ny)))
    full = decode_head_maps(cls, box, GRID, 0.0)[0]
    assert len(full) == GRID.nx * GRID.ny
    for kernel in (None, 1):
        assert len(decode_head_maps(cls, box, GRID, 0.0, local_max_kernel=kernel)[0]) == len(full)


def test_per_class_peaks_and_the_documented_loss() -> None:
    logits = np.zeros((1, 4, GRID.nx, GRID.ny))
    logits[0, 0] = 6.0  # background everywhere
    logits[0, 1, 5, 5], logits[0, 3, 5, 6] = 9.0, 8.0  # a vehicle and a pedestrian side by side
    logits[0, 3, 12, 4], logits[0, 3, 12, 5] = 9.0, 8.5  # two pedestrians in neighbouring cells
    logits[0, 3, 20, 4], logits[0, 3, 20, 6] = 9.0, 8.5  # two pedestrians two cells apart
    cls, box = maps(logits)
    (out,) = decode_head_maps(cls, box, GRID, 0.5, local_max_kernel=3)
    cells = decoded_cells([out], GRID)
    assert {(0, 5, 5), (0, 5, 6)} <= cells  # other classes never hide a peak
    assert (0, 12, 4) in cells and (0, 12, 5) not in cells  # closer than a cell: the lesser is lost
    assert {(0, 20, 4), (0, 20, 6)} <= cells
    assert len(out) == 5
    assert len(decode_head_maps(cls, box, GRID, 0.5)[0]) == 6


def test_config_default_validation_and_pipeline() -> None:
    assert PostprocessConfig().local_max_kernel is None  # off: the exact NMS over every cell
    assert PostprocessConfig(local_max_kernel=3).local_max_kernel == 3
    for bad in (0, 2, 4, -3):
        with pytest.raises(ValueError, match="local_max_kernel"):
            PostprocessConfig(local_max_kernel=bad)
        with pytest.raises(ValueError, match="local_max_kernel"):
            decode_head_maps(torch.zeros(1, 4, GRID.nx, GRID.ny), torch.zeros(1, 8, GRID.nx, GRID.ny), GRID,
                             local_max_kernel=bad)
    rng = np.random.default_rng(5)
    cls, box = maps(rng.normal(0.0, 1.5, (1, 4, GRID.nx, GRID.ny)))
    cfg = PostprocessConfig(score_threshold=0.2, local_max_kernel=3, top_k=None)
    (filtered,) = postprocess(cls, box, GRID, cfg)
    (peaks,) = decode_head_maps(cls, box, GRID, 0.2, local_max_kernel=3)
    assert 0 < len(filtered) <= len(peaks)
    assert PostprocessConfig.model_validate(cfg.model_dump()) == cfg
