"""The stage plan of the shift warp and its DLA CBUF arithmetic (torch-free: configs size the warp with it)."""

from __future__ import annotations

import math

FINE_RADIUS = 3  # fine taps -3..3: the residual after the coarse stages is in [-1.73, 2.27], plus a margin
COARSE_STEP = 4
COARSE_MAX_RADIUS = 2  # coarse kernels of at most 2 * 2 * 4 + 1 = 17 cells
BOX_RAMP = 0.05  # half-width (cells) of the linear ramp between two coarse choices (slope 10: FP-robust)
# a coarse offset o is chosen for d - o in [-1.73, 2.27): the fine taps -3..3 then cover the residual with
# bilinear blending, and the boundaries sit away from integer and half-integer shifts (exact there)
COARSE_LOW, COARSE_HIGH = -1.73, 2.27


def plan_axis(max_shift_cells: int) -> tuple[tuple[int, int], ...]:
    """(step, radius) of the stages of one axis: coarse stages (step 4), then the fine stage (step 1)."""
    if max_shift_cells < 1:
        raise ValueError(f"max_shift_cells must be >= 1, got {max_shift_cells}")
    fine = min(max_shift_cells, FINE_RADIUS)
    need = -(-(max_shift_cells - fine) // COARSE_STEP)  # total coarse radius, rounded up
    coarse = []
    while need > 0:
        coarse.append(min(need, COARSE_MAX_RADIUS))
        need -= coarse[-1]
    return (*((COARSE_STEP, r) for r in coarse), (1, fine))


def axis_reach(plan: tuple[tuple[int, int], ...]) -> int:
    """Cells the stages of one axis can move a feature."""
    return sum(step * radius for step, radius in plan)


def cbuf_banks(in_channels: int, width: int, kernel_rows: int, elem_bytes: int = 2) -> int:
    """DLA CBUF banks of a conv (8.4-era formula; FP16 by default): weight banks of one kernel + data banks."""
    weight = math.ceil(math.ceil(in_channels * kernel_rows * elem_bytes / 128) * 128 / 32768)
    entries = math.ceil(math.ceil(in_channels * elem_bytes / 32) * width / 4)
    return weight + math.ceil(entries * kernel_rows / 256)


def dla_chunk_channels(channels: int, width: int, max_shift_cells: int) -> int | None:
    """The `chunk_channels` that keeps the tallest shift conv within 16 CBUF banks (None: no split needed)."""
    rows = max(2 * r * s + 1 for s, r in plan_axis(max_shift_cells))
    for chunk in sorted((d for d in range(1, channels + 1) if channels % d == 0), reverse=True):
        if cbuf_banks(chunk, width, rows) <= 16:
            return None if chunk == channels else chunk
    raise ValueError(f"no channel chunk fits a {rows}-row shift conv at width {width} into 16 CBUF banks")
