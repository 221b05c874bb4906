"""The conv motion's gate maps on the host: dense.onnx's ``motion_gates`` input, in numpy (torch-free).

The shift warp (tp_plugin.models.shift_warp) moves h_prev by gated one-hot shifts. Its gates depend only
on the ego map (the six normalised motion values m and each cell's coordinates c = (x / 50 m, y / 50 m))
and on the two 1x1 displacement convs; inside dense.onnx they took 61-63 small onnxruntime nodes over full
memory-grid maps (12-25% of its kernel time, docs/benchmarks.md). Exported models compute them here instead
and feed them as a graph input; the graph keeps only the data path on h_prev (shift, gate repeat, Mul, sum).

Why this is cheap and exact. The displacement of one axis is a linear map, without bias, of the features
[m_i, m_i m_j (i <= j), m_i c_k], so for one frame it is affine in the cell coordinates:

    d(x, y) = a + b c_x + c c_y,   a = sum_i w_i m_i + sum_(i<=j) w_ij m_i m_j,   b = sum_i w_ix m_i,  ...

which is evaluated once per cell (float64, then float32) instead of 39 feature maps. The gates then
follow the eager definitions of shift_warp (`clamp_map`, `tent_gates`, `box_gates`, `remove_offset`)
stage by stage. The same numbers as the torch module up to float32 rounding (tested against it, both
its eager and its exported form).

`HostGates` is what the model writes into the export manifest (``runtime.motion_gates``) and what the
runtime reads back: the stage plan, the gate constants and the two displacement weight vectors.
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveInt, model_validator

GATES_INPUT = "motion_gates"
"""The name of dense.onnx's gate-map input (in place of ``ego_map``)."""
COORD_CHANNELS = 2  # c_x, c_y after the motion channels of the ego map


class HostGates(BaseModel):
    """Everything the host needs to compute a shift warp's gate maps for one relative transform.

    `stages`: (step, radius) of each stage of one axis (the same plan for x and y: coarse stages of
    step 4, then the fine stage of step 1). `pairs`: the (i, j) of the product features, motion x
    motion then motion x coordinate (j >= motion_channels: coordinate j - motion_channels).
    `displacement_x`, `displacement_y`: the weights of the two 1x1 displacement convs over
    [motion, products], in cells.
    """

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    motion_channels: PositiveInt
    pairs: list[Annotated[list[int], Field(min_length=2, max_length=2)]]
    stages: list[Annotated[list[int], Field(min_length=2, max_length=2)]] = Field(min_length=1)
    box_ramp: float = Field(gt=0.0)
    coarse_low: float
    coarse_high: float
    displacement_x: list[float]
    displacement_y: list[float]

    @model_validator(mode="after")
    def _consistent(self) -> HostGates:
        m, n = self.motion_channels, self.motion_channels + len(self.pairs)
        for axis, w in (("x", self.displacement_x), ("y", self.displacement_y)):
            if len(w) != n:
                raise ValueError(f"displacement_{axis} has {len(w)} weights, the features are {n} "
                                 f"({m} motion values and {len(self.pairs)} products)")
            if not all(np.isfinite(w)):
                raise ValueError(f"displacement_{axis} must be finite")
        for i, j in self.pairs:
            if not (0 <= i < m and i <= j < m + COORD_CHANNELS):
                raise ValueError(f"pair ({i}, {j}) is not a motion x motion or motion x coordinate product")
        if any(s < 1 or r < 0 for s, r in self.stages) or self.stages[-1][0] != 1:
            raise ValueError(f"stages {self.stages}: (step >= 1, radius >= 0) pairs, the last with step 1")
        if not self.coarse_low < 0.0 < self.coarse_high:
            raise ValueError(f"coarse_low ({self.coarse_low}) < 0 < coarse_high ({self.coarse_high}) is required")
        return self

    @property
    def reach(self) -> int:
        """Cells one axis can move a feature: the clamp of the displacement."""
        return sum(step * radius for step, radius in self.stages)

    @property
    def taps(self) -> list[int]:
        """Gate channels per stage, x stages then y stages (the order of the gate input)."""
        return [2 * r + 1 for _, r in self.stages] * 2

    @property
    def channels(self) -> int:
        """Channels of the gate input: every tap of every stage of both axes."""
        return sum(self.taps)

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


def affine_displacement(spec: HostGates, weights: list[float], motion: np.ndarray) -> tuple[float, float, float]:
    """(a, b_x, b_y) of d = a + b_x c_x + b_y c_y for one axis and one frame's motion values (float64)."""
    m = spec.motion_channels
    w = np.asarray(weights, dtype=np.float64)
    mv = np.asarray(motion, dtype=np.float64)
    a = float(w[:m] @ mv)
    b = [0.0] * COORD_CHANNELS
    for p, (i, j) in enumerate(spec.pairs):
        if j < m:
            a += float(w[m + p] * mv[i] * mv[j])
        else:
            b[j - m] += float(w[m + p] * mv[i])
    return a, b[0], b[1]


def _stage_gates(spec: HostGates, d: np.ndarray, out: np.ndarray | None = None) -> list[np.ndarray]:
    """The gates (K, H, W) of every stage of one axis from its displacement map d (H, W), in cells.

    Computed in float64 tap by tap on (H, W) maps; with `out` (the axis' channels, H, W) float32 they are written
    into it, each value the float64 gate rounded once (as an astype of the float64 gates), and the views are
    returned. Tap by tap, in place, writing the float32 result once: about a third of the time of the same
    arithmetic on (K, H, W) temporaries, casting at the end."""
    rest = np.clip(d, -spec.reach, spec.reach)
    stages = []
    first = 0
    tmp = np.empty_like(rest)
    for step, radius in spec.stages:
        taps = 2 * radius + 1
        gates = np.empty((taps, *d.shape)) if out is None else out[first:first + taps]
        r = np.clip(rest, -radius * step, radius * step)
        if step == 1:
            for t in range(taps):
                np.subtract(r, float((t - radius) * step), out=tmp)
                np.abs(tmp, out=tmp)
                np.subtract(1.0, tmp, out=tmp)
                np.maximum(tmp, 0.0, out=gates[t], casting="same_kind")
        else:
            a = 1.0 / (2 * spec.box_ramp)
            low, high = spec.coarse_low * step / 4, spec.coarse_high * step / 4
            moved = np.zeros_like(rest)
            for t in range(taps):
                offset = float((t - radius) * step)
                lower = np.clip((r - (offset + low) + spec.box_ramp) * a, 0.0, 1.0)
                upper = np.clip((r - (offset + high) + spec.box_ramp) * a, 0.0, 1.0)
                np.subtract(lower, upper, out=lower)
                gates[t] = lower
                moved += lower * offset  # the taps in order, as a sum over the stage's (K, H, W) gates
            rest = rest - moved
        stages.append(gates)
        first += taps
    return stages


def gate_maps(spec: HostGates, motion: np.ndarray, coord_x: np.ndarray, coord_y: np.ndarray) -> np.ndarray:
    """The gate input (1, channels, H, W) float32 for one frame.

    `motion`: the six normalised motion values of the ego map (its first channels at any cell);
    `coord_x` (H,), `coord_y` (W,): its coordinate channels along the rows and the columns.
    """
    cx = np.asarray(coord_x, dtype=np.float64)[:, None]
    cy = np.asarray(coord_y, dtype=np.float64)[None, :]
    per_axis = sum(2 * r + 1 for _, r in spec.stages)
    out = np.empty((1, 2 * per_axis, len(cx), cy.shape[1]), dtype=np.float32)
    for axis, weights in enumerate((spec.displacement_x, spec.displacement_y)):
        a, bx, by = affine_displacement(spec, weights, motion)
        _stage_gates(spec, a + bx * cx + by * cy, out[0, axis * per_axis:(axis + 1) * per_axis])
    return out
