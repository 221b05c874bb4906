"""The `conv` ego-motion compensation: a learned warp built only from DLA-friendly ops.

Why not the paper's literal "concat [h, T broadcast], one conv". On the 0.4 m memory grid a
ZOD-like motion (30 m/s at 10 Hz, 0.03 rad of yaw per scan) moves features by up to ~11 cells; a 3x3
conv moves nothing by more than 1. A linear conv applies one kernel whatever T is (T only adds a
bias). And a rotation moves far cells more than near ones, so the layer must know where each cell is.

What this module does (all Conv 1x1 / depthwise, Relu, Mul, Add, Concat; kernels <= 17):

1. Features of the motion: the ego map (tp_plugin.models.motion.make_ego_map: the six transform
   values, normalised and broadcast, and each cell's x, y; computed outside the graph, so no Expand
   or Tile), the motion values, their pairwise products and their products with the coordinates
   (fixed selection convs + Mul): 6 + 21 + 12 channels, all zero when there is no motion.
2. Learned displacement: one 1x1 conv per axis (no bias) maps them to d_x, d_y, the offset (in
   cells) each output cell reads from; no motion therefore never warps. A rigid 2-D warp, written
   as an x-shear then a y-pass, has exactly this form to second order in the motion
   (`set_analytic`), so the layer *can* represent the true warp at every position and every T.
3. Gated shifts, x first then y: coarse stages pick a multiple of 4 cells (box gates, residual in
   [-1.73, 2.27) so integer and half-integer shifts never sit on a boundary) and a fine stage
   blends offsets -3..3 around the rest (tent gates = linear interpolation).
   Gates come from d through fixed 1x1 convs and ReLUs (|a| = relu(a) + relu(-a)). Each stage is
   ``sum_k gate_k . shift_k(h)``: one-hot depthwise conv candidates, gates repeated over channels by
   a fixed 1x1 conv (so Mul has equal shapes, no broadcast), a fixed grouped 1x1 conv sums the taps.

The module has two halves: ``gate_maps(ego_map)`` (steps 1-2 and the gate arithmetic of 3) and
``shifts(h, gates)`` (`GatedShifts`: the shifts, repeats, Mul and sums on h). An exported model computes
the first on the host (tp_plugin.models.host_gates, from `host_gates()`) and feeds the gate maps to
dense.onnx, which holds only the second.

The displacement starts at (almost) zero, i.e. no warp, and is learned (in the model, with the
auxiliary occupancy task of tp_plugin.models.occupancy), or starts from the exact geometry with
`set_analytic(cell_size)` (what the timepillars presets do). In eager PyTorch the shifts and gates
run as slices and broadcasts (3-5x faster on CPU, the same numbers); under torch.onnx.export, or
inside `export_form()`, they run as the conv graph above. Zero features stay zero, so a reset
through this module is exact.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from .host_gates import HostGates
from .shift_plan import (  # noqa: F401  (re-exported)
    BOX_RAMP,
    COARSE_HIGH,
    COARSE_LOW,
    COARSE_MAX_RADIUS,
    COARSE_STEP,
    FINE_RADIUS,
    axis_reach,
    cbuf_banks,
    dla_chunk_channels,
    plan_axis,
)


def _conv(x: torch.Tensor, weight: list[list[float]], bias: list[float] | None = None) -> torch.Tensor:
    """A fixed 1x1 conv (weight out x in) on x: the export form of the gate arithmetic."""
    w = x.new_tensor(weight)[:, :, None, None]
    return F.conv2d(x, w, None if bias is None else x.new_tensor(bias))


_EXPORT_FORM = False


@contextlib.contextmanager
def export_form() -> Iterator[None]:
    """Run the conv (exported, DLA) form in eager PyTorch too, e.g. to count its MACs or compare forms."""
    global _EXPORT_FORM
    old, _EXPORT_FORM = _EXPORT_FORM, True
    try:
        yield
    finally:
        _EXPORT_FORM = old


def _exporting() -> bool:
    return _EXPORT_FORM or torch.onnx.is_in_onnx_export()


def _column(x: torch.Tensor, values: list[float]) -> torch.Tensor:
    return x.new_tensor(values)[None, :, None, None]


def clamp_map(d: torch.Tensor, limit: float) -> torch.Tensor:
    """clamp(d, -limit, limit); exported as relu(d + limit) - relu(d - limit) - limit (1x1 convs, ReLU)."""
    if not _exporting():
        return d.clamp(-limit, limit)
    return _conv(torch.relu(_conv(d, [[1.0], [1.0]], [limit, -limit])), [[1.0, -1.0]], [-limit])


def tent_gates(d: torch.Tensor, offsets: list[float]) -> torch.Tensor:
    """Linear-interpolation weights relu(1 - |d - o_k|); they sum to 1 for d within the offsets.

    Exported with |a| = relu(a) + relu(-a): a 1 -> 2K conv, ReLU, a 2K -> K conv, ReLU.
    """
    if not _exporting():
        return torch.relu(1.0 - (d - _column(d, offsets)).abs())
    k = len(offsets)
    both = torch.relu(_conv(d, [[1.0]] * k + [[-1.0]] * k, [-o for o in offsets] + list(offsets)))
    return torch.relu(_conv(both, [[-1.0 if j in (i, i + k) else 0.0 for j in range(2 * k)] for i in range(k)],
                            [1.0] * k))


def box_gates(d: torch.Tensor, offsets: list[float], low: float, high: float, ramp: float = BOX_RAMP) -> torch.Tensor:
    """1 where low <= d - o_k < high, else 0 (boxes that tile the line), with 2 * ramp wide linear edges.

    Each edge is a step clamp((u + ramp) / (2 ramp), 0, 1) = relu(v) - relu(v - 1); gate = lower - upper.
    """
    a = 1.0 / (2 * ramp)
    if not _exporting():
        lower = ((d - _column(d, [o + low for o in offsets]) + ramp) * a).clamp(0.0, 1.0)
        upper = ((d - _column(d, [o + high for o in offsets]) + ramp) * a).clamp(0.0, 1.0)
        return lower - upper
    k = len(offsets)
    edges = [o + low for o in offsets] + [o + high for o in offsets]
    bias = [a * (ramp - e) for e in edges]
    steps = torch.relu(_conv(d, [[a]] * (4 * k), bias + [b - 1.0 for b in bias]))  # v_lo, v_hi, v_lo-1, v_hi-1
    rows = []
    for i in range(k):
        row = [0.0] * (4 * k)
        row[i], row[2 * k + i] = 1.0, -1.0  # lower step
        row[k + i], row[3 * k + i] = -1.0, 1.0  # minus upper step
        rows.append(row)
    return _conv(steps, rows)


def remove_offset(rest: torch.Tensor, gates: torch.Tensor, offsets: list[float]) -> torch.Tensor:
    """rest - sum_k o_k gates_k: the part of the displacement left for the next stages (one 1x1 conv)."""
    if not _exporting():
        return rest - (gates * _column(gates, offsets)).sum(1, keepdim=True)
    return _conv(torch.cat([rest, gates], dim=1), [[1.0] + [-o for o in offsets]])


class ShiftStage(nn.Module):
    """One gated 1-D shift: h (B, C, H, W), gates (B, K, H, W) -> sum_k gates_k * h shifted by o_k."""

    shift_kernel: torch.Tensor  # buffers, registered in __init__
    repeat_kernel: torch.Tensor
    sum_kernel: torch.Tensor

    def __init__(self, channels: int, axis: str, step: int, radius: int, chunk_channels: int | None = None) -> None:
        super().__init__()
        if axis not in ("x", "y"):
            raise ValueError(f"axis must be 'x' (H) or 'y' (W), got {axis!r}")
        chunk = channels if chunk_channels is None else min(chunk_channels, channels)
        if chunk < 1 or channels % chunk:
            raise ValueError(f"chunk_channels ({chunk_channels}) must divide channels ({channels})")
        self.channels, self.axis, self.step, self.radius, self.chunk = channels, axis, step, radius, chunk
        self.taps = 2 * radius + 1
        self.offsets = [float((k - radius) * step) for k in range(self.taps)]
        length = 2 * radius * step + 1
        # output channel c * K + k reads input channel c at offset (k - radius) * step
        shift = torch.zeros(chunk * self.taps, length)
        repeat = torch.zeros(chunk * self.taps, self.taps, 1, 1)
        for c in range(chunk):
            for k in range(self.taps):
                shift[c * self.taps + k, k * step] = 1.0
                repeat[c * self.taps + k, k] = 1.0
        shape = (chunk * self.taps, 1, length, 1) if axis == "x" else (chunk * self.taps, 1, 1, length)
        self.register_buffer("shift_kernel", shift.reshape(shape), persistent=False)
        self.register_buffer("repeat_kernel", repeat, persistent=False)
        self.register_buffer("sum_kernel", torch.ones(chunk, self.taps, 1, 1), persistent=False)

    def forward(self, h: torch.Tensor, gates: torch.Tensor) -> torch.Tensor:
        if _exporting():
            return self._forward_conv(h, gates)
        return self._forward_sliced(h, gates)

    def _forward_conv(self, h: torch.Tensor, gates: torch.Tensor) -> torch.Tensor:
        """The exported form: one-hot depthwise conv, gate repeat conv, Mul, grouped sum conv."""
        pad = self.radius * self.step
        padding = (pad, 0) if self.axis == "x" else (0, pad)
        per_channel = F.conv2d(gates, self.repeat_kernel)
        parts = torch.split(h, self.chunk, dim=1) if self.chunk < self.channels else (h,)
        outs = []
        for part in parts:
            shifted = F.conv2d(part, self.shift_kernel, padding=padding, groups=self.chunk)
            outs.append(F.conv2d(shifted * per_channel, self.sum_kernel, groups=self.chunk))
        return outs[0] if len(outs) == 1 else torch.cat(outs, dim=1)

    def _forward_sliced(self, h: torch.Tensor, gates: torch.Tensor) -> torch.Tensor:
        """The same numbers from zero padding, slices and broadcast (eager: 3-5x faster on CPU)."""
        pad = self.radius * self.step
        size = h.shape[2] if self.axis == "x" else h.shape[3]
        padded = F.pad(h, (0, 0, pad, pad) if self.axis == "x" else (pad, pad, 0, 0))

        def term(k: int) -> torch.Tensor:
            s = k * self.step
            part = padded[:, :, s : s + size] if self.axis == "x" else padded[:, :, :, s : s + size]
            return part * gates[:, k : k + 1]

        out = term(0)
        for k in range(1, self.taps):
            out = out + term(k)
        return out


class GatedShifts(nn.Module):
    """The warp's data path: h (B, C, H, W) and the gates of every stage (x stages, then y) -> h moved.

    `gates` (B, sum(taps), H, W) holds each stage's K gate maps in stage order: what `ShiftWarp.gate_maps`
    computes in torch and `tp_plugin.models.host_gates.gate_maps` on the host, where an exported model
    gets them (dense.onnx's ``motion_gates`` input).
    """

    def __init__(self, channels: int, plan: tuple[tuple[int, int], ...], chunk_channels: int | None = None) -> None:
        super().__init__()
        self.stages = nn.ModuleDict({
            axis: nn.ModuleList([ShiftStage(channels, axis, s, r, chunk_channels) for s, r in plan])
            for axis in ("x", "y")
        })
        self.taps = [2 * r + 1 for _, r in plan] * 2

    def ordered(self) -> list[ShiftStage]:
        """The stages in the order of the gate maps: x, then y."""
        return [cast(ShiftStage, s) for axis in ("x", "y") for s in cast(Sequence[ShiftStage], self.stages[axis])]

    def forward(self, h: torch.Tensor, gates: torch.Tensor) -> torch.Tensor:
        if gates.shape != (h.shape[0], sum(self.taps), *h.shape[2:]):
            raise ValueError(f"motion gates must have shape {(h.shape[0], sum(self.taps), *h.shape[2:])} (taps "
                             f"{self.taps} of the x then y stages), got {tuple(gates.shape)}")
        for stage, g in zip(self.ordered(), torch.split(gates, self.taps, dim=1), strict=True):
            h = stage(h, g)
        return h


def feature_pairs(motion_channels: int, ego_channels: int) -> list[tuple[int, int]]:
    """(i, j) of the products: motion x motion (i <= j), then motion x coordinate."""
    m = motion_channels
    return [(i, j) for i in range(m) for j in range(i, m)] + [(i, k) for i in range(m) for k in range(m, ego_channels)]


class ShiftWarp(nn.Module):
    """h (B, C, H, W) in the previous frame + ego_map (B, E, H, W) -> h in the current frame.

    The first `motion_channels` ego-map channels describe the motion (zero for no motion), the rest
    are cell coordinates. The displacement is linear, without bias, in [motion, motion x motion,
    motion x coordinates], so no motion means no warp whatever the weights. Two halves:
    ``gate_maps(ego_map)`` (the displacement and the gate arithmetic; computed on the host for an
    exported model, `host_gates`) and ``shifts(h, gates)`` (`GatedShifts`, the data path on h).
    """

    select_kernel: torch.Tensor  # a buffer, registered in __init__

    def __init__(self, channels: int, ego_channels: int, motion_channels: int, max_shift_cells: int = 11,
                 chunk_channels: int | None = None) -> None:
        super().__init__()
        if channels < 1 or not 0 < motion_channels <= ego_channels:
            raise ValueError("channels must be >= 1 and 0 < motion_channels <= ego_channels")
        self.channels, self.ego_channels, self.max_shift_cells = channels, ego_channels, max_shift_cells
        self.motion_channels = motion_channels
        self.plan = plan_axis(max_shift_cells)
        self.pairs = feature_pairs(motion_channels, ego_channels)
        sel = torch.zeros(3, max(len(self.pairs), motion_channels), ego_channels, 1, 1)
        for p, (i, j) in enumerate(self.pairs):
            sel[0, p, i] = 1.0
            sel[1, p, j] = 1.0
        for i in range(motion_channels):
            sel[2, i, i] = 1.0
        self.register_buffer("select_kernel", sel, persistent=False)
        self.num_features = motion_channels + len(self.pairs)
        displacement = {axis: nn.Conv2d(self.num_features, 1, 1, bias=False) for axis in ("x", "y")}
        self.displacement = nn.ModuleDict(displacement)
        for conv in displacement.values():  # ~no warp at start; not exactly 0 so ReLU kinks pass gradient
            nn.init.normal_(conv.weight, std=1e-3)
        self.shifts = GatedShifts(channels, self.plan, chunk_channels)

    @property
    def reach_cells(self) -> int:
        return axis_reach(self.plan)

    @property
    def gate_channels(self) -> int:
        """Channels of the gate maps (every tap of every stage of both axes)."""
        return sum(self.shifts.taps)

    def features(self, ego_map: torch.Tensor) -> torch.Tensor:
        """[motion, motion_i * motion_j (i <= j), motion_i * coordinate_k]: (B, num_features, H, W)."""
        n, m = len(self.pairs), self.motion_channels
        if _exporting():  # fixed selection convs + Mul
            sel = self.select_kernel
            prods = F.conv2d(ego_map, sel[0, :n]) * F.conv2d(ego_map, sel[1, :n])
            motion = F.conv2d(ego_map, sel[2, :m])
        else:
            i, j = zip(*self.pairs, strict=True)
            prods = ego_map[:, list(i)] * ego_map[:, list(j)]
            motion = ego_map[:, :m]
        return torch.cat([motion, prods], dim=1)

    def displacements(self, ego_map: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The learned read offsets d_x, d_y (B, 1, H, W) in cells: output cell q reads q + d."""
        f = self.features(ego_map)
        return self.displacement["x"](f), self.displacement["y"](f)

    def check_ego_map(self, ego_map: torch.Tensor, h: torch.Tensor) -> None:
        if h.dim() != 4 or h.shape[1] != self.channels:
            raise ValueError(f"state must have shape (B, {self.channels}, H, W), got {tuple(h.shape)}")
        if ego_map.shape != (h.shape[0], self.ego_channels, *h.shape[2:]):
            raise ValueError(f"ego_map must have shape {(h.shape[0], self.ego_channels, *h.shape[2:])}, "
                             f"got {tuple(ego_map.shape)}")

    def forward(self, h: torch.Tensor, ego_map: torch.Tensor) -> torch.Tensor:
        self.check_ego_map(ego_map, h)
        for stage, gates in zip(self.shifts.ordered(), self.stage_gates(ego_map), strict=True):
            h = stage(h, gates)  # what self.shifts(h, self.gate_maps(ego_map)) computes, without a Concat + Split
        return h

    def stage_gates(self, ego_map: torch.Tensor) -> list[torch.Tensor]:
        """The gates (B, K, H, W) of every stage, x stages then y."""
        gates = []
        for axis, d in zip(("x", "y"), self.displacements(ego_map), strict=True):
            gates += self.axis_gates(d, axis)
        return gates

    def gate_maps(self, ego_map: torch.Tensor) -> torch.Tensor:
        """The gates (B, gate_channels, H, W) of every stage, x stages then y: `GatedShifts`' second input."""
        return torch.cat(self.stage_gates(ego_map), dim=1)

    def axis_gates(self, d: torch.Tensor, axis: str) -> list[torch.Tensor]:
        """The gates of one axis' stages from its offsets d: coarse box gates, then the fine tent gates."""
        rest = clamp_map(d, float(self.reach_cells))
        gates = []
        stages = cast(Sequence[ShiftStage], self.shifts.stages[axis])
        for stage in stages:
            reach = float(stage.radius * stage.step)
            if stage.step == 1:
                gates.append(tent_gates(clamp_map(rest, reach), stage.offsets))
            else:
                gates.append(box_gates(clamp_map(rest, reach), stage.offsets, COARSE_LOW * stage.step / 4,
                                       COARSE_HIGH * stage.step / 4))
                rest = remove_offset(rest, gates[-1], stage.offsets)
        return gates

    def host_gates(self) -> HostGates:
        """What the host needs to compute `gate_maps` without torch (the export manifest's record)."""
        weights = {axis: [float(v) for v in cast(nn.Conv2d, self.displacement[axis]).weight.detach().flatten()]
                   for axis in ("x", "y")}
        return HostGates(motion_channels=self.motion_channels, pairs=[list(p) for p in self.pairs],
                         stages=[list(p) for p in self.plan], box_ramp=BOX_RAMP, coarse_low=COARSE_LOW,
                         coarse_high=COARSE_HIGH, displacement_x=weights["x"], displacement_y=weights["y"])

    @torch.no_grad()
    def set_analytic(self, cell_size: float, translation_scale: float, yaw_scale: float,
                     coord_scale: float) -> None:
        """Set the displacement convs to the exact rigid warp (to second order in the motion).

        For the ego-map layout of tp_plugin.models.motion (r11, r12, r21, r22, tx, ty, x, y, each
        normalised with the given scales). Derivation: sampling h_prev at R^T (q - t) equals an
        x-pass reading x + (1/r22 - 1) x + (r21/r22) y - tx/r22 followed by a y-pass reading
        y + r12 (x - tx) + (r22 - 1) y - r22 ty (an x-shear, then a y-warp).
        """
        if (self.ego_channels, self.motion_channels) != (8, 6):
            raise ValueError("set_analytic needs the 8-channel ego map of tp_plugin.models.motion")
        s, c = math.sin(yaw_scale), 1.0 - math.cos(yaw_scale)
        ts, cs = translation_scale, coord_scale
        index = {pair: self.motion_channels + p for p, pair in enumerate(self.pairs)}
        # feature -> coefficient (metres), from the derivation above; e: r11 r12 r21 r22 tx ty x y
        terms: dict[str, dict[int | tuple[int, int], float]] = {
            "x": {(3, 6): -c * cs, (2, 7): s * cs, 4: -ts, (3, 4): c * ts},
            "y": {(1, 6): s * cs, (1, 4): -s * ts, (3, 7): c * cs, 5: -ts, (3, 5): -c * ts},
        }
        for axis, coeffs in terms.items():
            conv = self.displacement[axis]
            assert isinstance(conv, nn.Conv2d)  # built so in __init__
            weight = conv.weight
            weight.zero_()
            for key, value in coeffs.items():
                weight[0, key if isinstance(key, int) else index[key], 0, 0] = value / cell_size
