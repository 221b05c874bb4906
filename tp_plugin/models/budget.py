"""The tensor budget of a pillar detector config: every activation of one sample must fit one tensor.

TensorRT refuses a tensor of 2^31 or more elements (its volume is an int32; NVIDIA/TensorRT#3815),
so no deployable graph holds one, and torch needs the same memory on the host to export it. The
configs check their largest activations (batch 1, float32) against `MAX_TENSOR_ELEMENTS` at
validation, so a 100000 x 100000-cell grid or an `n_points` of 10^12 is refused by `tp build` with
the memory it would need, instead of an allocator traceback in `tp export`:

- `n_points`: the points (1, N_t, D), their decorated features (1, F, N_t) and the encoded
  per-point features (1, C, N_t) (the encoder's scatter index has that shape too, in int64);
- the pillar grid: the BEV canvas (1, C, L, W) (checked by the encoder's own config), every
  backbone block's output (1, C_i, L / s_i, W / s_i) and the backbone output (1, sum C_up, L / s, W / s).

At `zod-120m` the largest is the backbone output, 1 x 384 x 300 x 200 (88 MiB), 93 times below the limit.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

MAX_TENSOR_ELEMENTS = 2**31 - 1
"""The most elements one activation may have: TensorRT's int32 tensor volume (8 GiB of float32)."""
LIMIT_TEXT = "2^31 - 1 values per tensor (TensorRT's tensor volume limit; 8 GiB of float32)"
FLOAT32_BYTES = 4


def human_bytes(n: float) -> str:
    """1536 -> '1.5 KiB'; binary units up to PiB."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"


def volume(shape: Sequence[int]) -> int:
    out = 1
    for d in shape:
        out *= int(d)
    return out


def over_budget(tensors: Iterable[tuple[str, Sequence[int]]]) -> tuple[str, tuple[int, ...]] | None:
    """The largest (name, shape) above `MAX_TENSOR_ELEMENTS`, or None when all fit."""
    worst = max(((name, tuple(shape)) for name, shape in tensors), key=lambda t: volume(t[1]), default=None)
    return worst if worst is not None and volume(worst[1]) > MAX_TENSOR_ELEMENTS else None


def describe(name: str, shape: Sequence[int]) -> str:
    """'its BEV canvas of 1 x 64 x 100000 x 100000 float32 values (2.3 TiB)'."""
    dims = " x ".join(str(d) for d in shape)
    return f"its {name} of {dims} float32 values ({human_bytes(volume(shape) * FLOAT32_BYTES)})"


def grid_text(grid: Any) -> str:
    """'the pillar grid of 600 x 400 cells (x_range (0.0, 120.0), y_range (-40.0, 40.0), 0.2 m cells)'."""
    return (f"the pillar grid of {grid.nx} x {grid.ny} cells (x_range {tuple(grid.x_range)}, "
            f"y_range {tuple(grid.y_range)}, {grid.cell_size} m cells)")


def canvas_problem(grid: Any, channels: int) -> str | None:
    """Why the encoder's BEV canvas does not fit one tensor (None if it does)."""
    found = over_budget([("BEV canvas", (1, channels, grid.nx, grid.ny))])
    if found is None:
        return None
    return (f"{grid_text(grid)} is too large: {describe(*found)} exceeds the limit of {LIMIT_TEXT}; "
            "use larger cells or a smaller range")


def detector_problems(cfg: Any) -> list[str]:
    """Why a PillarDetectorConfig's activations do not fit one tensor each: the grid first, then n_points."""
    from .sampling import decorated_feature_count

    enc, bb, n = cfg.encoder, cfg.backbone, cfg.n_points
    grid = enc.grid
    problems = []
    maps, stride = [], 1
    for i, (s, filters) in enumerate(zip(bb.layer_strides, bb.num_filters, strict=True)):
        stride *= s
        maps.append((f"backbone block {i} output", (1, filters, grid.nx // stride, grid.ny // stride)))
    s = bb.stride
    maps.append(("backbone output", (1, bb.out_channels, grid.nx // s, grid.ny // s)))
    found = over_budget([("BEV canvas", (1, enc.out_channels, grid.nx, grid.ny)), *maps])
    if found is not None:
        problems.append(f"{grid_text(grid)} is too large for the backbone: {describe(*found)} exceeds the limit "
                        f"of {LIMIT_TEXT}; use larger cells, a smaller range or narrower backbone filters")
    points = [("input points", (1, n, enc.point_dims)),
              ("decorated point features", (1, decorated_feature_count(enc.point_dims, enc.center_z), n)),
              ("encoded point features", (1, enc.out_channels, n))]
    found = over_budget(points)
    if found is not None:
        problems.append(f"n_points ({n:,}) is too large: {describe(*found)} exceeds the limit of {LIMIT_TEXT}")
    return problems
