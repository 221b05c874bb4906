"""`timepillars`: the recurrent detector (the paper's section 3): pillars -> backbone -> ConvGRU memory
with an ego-motion-compensated state -> anchor-free head.

The split for export:
- ``model.encoder``: points (B, N_t, 4) + mask (B, N_t) -> BEV pseudo-image (B, C, L, W) (GPU/CPU);
- ``model.dense`` (TimePillarsDense): ``(bev, h_prev, ego_map) -> DenseOutput(head, hidden)``: the
  backbone, the motion compensation of h_prev, the ConvGRU and the head; DLA ops only with the
  `conv` motion. ``ego_map = make_ego_map(transform6, model.memory_grid)`` is computed outside.

State and reset. The state is the hidden map h (B, hidden, H_m, W_m) on `model.memory_grid` (the
head grid after the backbone; the pillar grid before it). ``None`` means reset and is computed as an
all-zero h_prev through the same graph, so an exported runtime resets by feeding zeros (the
transform is irrelevant then: every motion variant maps zeros to zeros).

`preprocessing` motion carries no feature state: it re-runs the network over a window of the last
`num_scans` clouds, all moved into the current frame (x, y by the 2-D transforms; z unchanged),
from a zero state every frame (the paper's "ideal" reference, num_scans passes per frame). Its
streaming state is a `PointWindow` of the past clouds already expressed in the latest frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import nn

from tp_plugin.data.transforms import reduce_to_2d, relative_transform, transform_points
from tp_plugin.data.types import BevGrid, Frame
from tp_plugin.registries import BACKBONES, ENCODERS, HEADS, MEMORY, MODELS, MOTION

from ..backbone import PointPillarsBackbone
from ..encoder import PillarFeatureEncoder
from ..head import AnchorFreeHead, HeadOutput
from ..host_gates import HostGates
from ..inputs import scan_points
from ..memory import ConvGRU
from ..motion import (
    BilinearWarp,
    ConvMotion,
    ConvMotionConfig,
    NoWarp,
    check_transform6,
    identity_transform6,
    make_ego_map,
)
from ..occupancy import AuxOccupancyHead, aux_occupancy_loss, previous_occupancy_target
from ..pillars import SubsampleMode, collate, prepare_points
from ..protocol import SequenceBatch, StateKind, TrainOutput
from ..shift_warp import ShiftWarp
from .common import PillarGeometry, check_encoder_backbone
from .timepillars_config import PRESETS, TimePillarsConfig, memory_grid_for, variant_config

Placement = Literal["after_backbone", "before_backbone"]
__all__ = ["DenseOutput", "PointWindow", "SequenceBatch", "TimePillars", "TimePillarsConfig", "TimePillarsDense",
           "TrainOutput", "variant_config"]


class DenseOutput(NamedTuple):
    """What the dense graph returns: the head maps and the new hidden state."""

    head: HeadOutput
    hidden: torch.Tensor


class PreMemory(NamedTuple):
    """What the dense graph computes before the memory: its input x(t) and, with head_skip, the backbone output."""

    x: torch.Tensor
    skip: torch.Tensor | None


class PointWindow(NamedTuple):
    """The `preprocessing` state: the past clouds (oldest first), expressed in the latest frame."""

    points: tuple[torch.Tensor, ...]
    masks: tuple[torch.Tensor, ...]


def projection(in_channels: int, out_channels: int) -> nn.Module:
    """1x1 Conv + BN + ReLU to the memory's input width, or the identity when the widths agree."""
    if in_channels == out_channels:
        return nn.Identity()
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, bias=False),
                         nn.BatchNorm2d(out_channels, eps=1e-3, momentum=0.01), nn.ReLU(inplace=True))


class TimePillarsDense(nn.Module):
    """(bev, h_prev, ego_map) -> DenseOutput(head, hidden): features, compensate + GRU, decode."""

    def __init__(self, backbone: PointPillarsBackbone, head: AnchorFreeHead, memory: ConvGRU, motion: nn.Module,
                 placement: Placement = "after_backbone", bev_channels: int = 64, head_skip: bool = False) -> None:
        super().__init__()
        if placement not in ("after_backbone", "before_backbone"):
            raise ValueError(f"placement must be 'after_backbone' or 'before_backbone', got {placement!r}")
        if motion.channels != memory.hidden_channels:
            raise ValueError(f"motion.channels ({motion.channels}) must equal the memory's hidden channels "
                             f"({memory.hidden_channels})")
        after = placement == "after_backbone"
        if head_skip and not after:
            raise ValueError("head_skip needs the memory after the backbone (the head reads the backbone's output "
                             "beside the hidden state)")
        source = backbone.out_channels if after else bev_channels
        decoded = memory.hidden_channels if after else backbone.out_channels
        if head_skip:
            decoded += backbone.out_channels
        if not after and backbone.in_channels != memory.hidden_channels:
            raise ValueError(f"before_backbone: backbone.in_channels ({backbone.in_channels}) must equal the "
                             f"memory's hidden channels ({memory.hidden_channels})")
        if head.in_channels != decoded:
            raise ValueError(f"head.in_channels ({head.in_channels}) must be {decoded} for {placement}")
        self.placement = placement
        self.head_skip = head_skip
        self.backbone, self.head, self.memory, self.motion = backbone, head, memory, motion
        self.project = projection(source, memory.input_channels)

    def features(self, bev: torch.Tensor) -> PreMemory:
        """The memory's input x(t) (the projected backbone output, or the projected pseudo-image) and, with
        head_skip, the backbone output the head reads beside the hidden state."""
        if self.placement != "after_backbone":
            return PreMemory(self.project(bev), None)
        out = self.backbone(bev)
        return PreMemory(self.project(out), out if self.head_skip else None)

    def recur(self, x: torch.Tensor, h_prev: torch.Tensor | None, ego_map: torch.Tensor) -> tuple[torch.Tensor,
                                                                                                  torch.Tensor]:
        """(new hidden state, compensated previous state); h_prev None is an all-zero state."""
        if h_prev is None:
            h_prev = self.memory.zero_state(x)
        compensated = self.motion(h_prev, ego_map)
        return self.memory(x, compensated), compensated

    def decode(self, hidden: torch.Tensor, skip: torch.Tensor | None = None) -> HeadOutput:
        """Head maps from the hidden state (and, with head_skip, the backbone output `skip`: channels first)."""
        if self.placement != "after_backbone":
            return self.head(self.backbone(hidden))
        if self.head_skip:
            if skip is None:
                raise ValueError("head_skip: decode needs the backbone output beside the hidden state")
            return self.head(torch.cat([skip, hidden], dim=1))
        return self.head(hidden)

    def forward(self, bev: torch.Tensor, h_prev: torch.Tensor | None, ego_map: torch.Tensor) -> DenseOutput:
        pre = self.features(bev)
        hidden, _ = self.recur(pre.x, h_prev, ego_map)
        return DenseOutput(self.decode(hidden, pre.skip), hidden)

    # -- the exported form of the `conv` motion: its gate maps come from the host ------------------
    def host_gates(self) -> HostGates | None:
        """The record the host computes the motion's gate maps from (`conv` motion), else None (the
        dense graph then takes the ego map)."""
        return self.motion.host_gates() if isinstance(self.motion, ShiftWarp) else None

    def gate_maps(self, ego_map: torch.Tensor) -> torch.Tensor:
        """The `conv` motion's gate maps for an ego map: `forward_gated`'s third input."""
        if not isinstance(self.motion, ShiftWarp):
            raise ValueError(f"{type(self.motion).__name__} has no gate maps (only the `conv` motion has)")
        return self.motion.gate_maps(ego_map)

    def forward_gated(self, bev: torch.Tensor, h_prev: torch.Tensor, gates: torch.Tensor) -> DenseOutput:
        """`forward` with the motion's gate maps in place of the ego map: what dense.onnx computes.

        The same numbers as ``forward(bev, h_prev, ego_map)`` for ``gates = gate_maps(ego_map)``.
        """
        if not isinstance(self.motion, ShiftWarp):
            raise ValueError(f"{type(self.motion).__name__} takes the ego map, not gate maps")
        pre = self.features(bev)
        hidden = self.memory(pre.x, self.motion.shifts(h_prev, gates))
        return DenseOutput(self.decode(hidden, pre.skip), hidden)


class Recurrence(NamedTuple):
    """`_recur_all`'s result: hidden maps after every scan, (index, compensated state), backbone outputs."""

    hiddens: list[torch.Tensor]
    compensated: list[tuple[int, torch.Tensor]]
    skips: list[torch.Tensor]


class TimePillars(PillarGeometry, nn.Module):
    """Recurrent pillar detector. Streaming: `step`; whole sequences: `forward` / `forward_train`."""

    dense: TimePillarsDense

    def __init__(self, encoder: PillarFeatureEncoder, dense: TimePillarsDense, n_points: int = 200_000,
                 num_scans: int = 3, aux_head: AuxOccupancyHead | None = None,
                 subsample: SubsampleMode = "random") -> None:
        super().__init__()
        if encoder.point_dims != 4:
            raise ValueError(f"timepillars takes 4 point columns (x, y, z, intensity), "
                             f"the encoder expects {encoder.point_dims}")
        if dense.placement == "after_backbone":
            check_encoder_backbone(encoder, dense.backbone)
        if n_points < 1 or num_scans < 1:
            raise ValueError(f"n_points and num_scans must be >= 1, got {n_points} and {num_scans}")
        self.encoder, self.dense, self.aux_head = encoder, dense, aux_head
        self.n_points, self.num_scans = n_points, num_scans
        self.subsample: SubsampleMode = subsample
        self.point_dims = 4
        if isinstance(dense.motion, BilinearWarp):  # the interpolation warp works on the memory grid
            dense.motion.bind_grid(self.memory_grid)

    # -- geometry --------------------------------------------------------------------------------
    @property
    def memory_grid(self) -> BevGrid:
        """The grid of the hidden state and of the ego map."""
        return memory_grid_for(self.grid, self.dense.backbone.stride, self.dense.placement)

    @property
    def preprocessing(self) -> bool:
        """True for the `preprocessing` motion: the state is a window of clouds, not a feature map."""
        motion = self.dense.motion
        return isinstance(motion, NoWarp) and motion.needs_point_window

    @property
    def state_kind(self) -> StateKind:
        """"window" (past clouds) for the `preprocessing` motion, else "hidden" (the feature map)."""
        return "window" if self.preprocessing else "hidden"

    def make_ego_map(self, transform6: torch.Tensor | np.ndarray | None, batch: int) -> torch.Tensor:
        """The dense graph's ego-map input for (B, 6) transforms (None: identity)."""
        t = identity_transform6(batch) if transform6 is None else check_transform6(transform6, batch)
        return make_ego_map(t, self.memory_grid)

    def zero_state(self, batch: int) -> torch.Tensor:
        """The all-zero hidden state a reset feeds to an exported dense graph."""
        g = self.memory_grid
        return torch.zeros(batch, self.dense.memory.hidden_channels, g.nx, g.ny)

    # -- streaming ---------------------------------------------------------------------------------
    def step(self, points: torch.Tensor, mask: torch.Tensor, transform6: torch.Tensor | np.ndarray | None = None,
             state: torch.Tensor | PointWindow | None = None) -> tuple[HeadOutput, torch.Tensor | PointWindow]:
        """One scan: (head maps, new state). transform6 (B, 6) is T(previous scan -> this scan), ignored
        on a reset (state None)."""
        if self.preprocessing:
            return self._step_window(points, mask, transform6, state)
        if state is not None and not isinstance(state, torch.Tensor):
            raise ValueError(f"state must be None or the hidden map tensor, got {type(state).__name__}")
        ego = self.make_ego_map(None if state is None else transform6, points.shape[0])
        out = self.dense(self.encoder(points, mask), state, ego.to(points.device))
        return out.head, out.hidden

    def _step_window(self, points: torch.Tensor, mask: torch.Tensor, transform6: torch.Tensor | np.ndarray | None,
                     state: torch.Tensor | PointWindow | None) -> tuple[HeadOutput, PointWindow]:
        if state is not None and not isinstance(state, PointWindow):
            raise ValueError(f"preprocessing state must be None or a PointWindow, got {type(state).__name__}")
        past_p: list[torch.Tensor] = []
        past_m: list[torch.Tensor] = []
        if state is not None:
            t = check_transform6(transform6, points.shape[0]) if transform6 is not None else None
            past_p = [move_points(p, t) for p in state.points]
            past_m = list(state.masks)
        window_p = [*past_p, points][-self.num_scans :]
        window_m = [*past_m, mask][-self.num_scans :]
        b = points.shape[0]
        run = self._recur_all(window_p, window_m, [None] * len(window_p), None, b)
        keep = self.num_scans - 1
        new_state = PointWindow(tuple(window_p[-keep:]) if keep else (), tuple(window_m[-keep:]) if keep else ())
        return self.dense.decode(run.hiddens[-1], run.skips[-1] if run.skips else None), new_state

    # -- whole sequences -----------------------------------------------------------------------------
    def forward(self, points_seq: Sequence[torch.Tensor] | torch.Tensor,
                mask_seq: Sequence[torch.Tensor] | torch.Tensor,
                transforms: torch.Tensor | Sequence[torch.Tensor] | None = None) -> tuple[HeadOutput, ...]:
        """Head maps for every scan of a sequence (oldest first), starting from a reset.

        points_seq: S tensors (B, N_t, 4) (or one (S, B, N_t, 4)); transforms (B, S, 6) or S tensors
        (B, 6), entry t = T(scan t-1 -> scan t), entry 0 unused; None: no motion.
        """
        points, masks = list(points_seq), list(mask_seq)
        steps = self._transforms(transforms, len(points), points[0].shape[0] if points else 0)
        return tuple(self._sequence(points, masks, steps, None, len(points), with_aux=False).heads)

    forward_sequence = forward

    def forward_train(self, inputs: SequenceBatch, state: torch.Tensor | None = None,
                      grad_steps: int | None = None, with_aux: bool = True) -> TrainOutput:
        """The training forward of the paper's cycle (section 4.2) over one SequenceBatch (oldest first).

        state: the hidden map before the first scan (None: a reset); with a state, transforms[:, 0] is
        T(scan before the sequence -> scan 0). grad_steps m: only the last m scans run with gradients
        and return head maps; the first S - m run under no_grad (the warm-up), so memory does not grow
        with S. None: all S with gradients (full backprop through time). Aux logits and targets (conv
        motion) come for every gradient scan that has a previous scan in the sequence.
        """
        if not isinstance(inputs, SequenceBatch):
            raise ValueError(f"timepillars.forward_train takes a SequenceBatch (from prepare), got "
                             f"{type(inputs).__name__}")
        points, masks = list(inputs.points), list(inputs.masks)
        b = points[0].shape[0] if points else 0
        steps = self._transforms(inputs.transforms, len(points), b)
        m = len(points) if grad_steps is None else grad_steps
        if not m >= 1:
            raise ValueError(f"grad_steps must be >= 1 (or None for all scans), got {grad_steps}")
        if state is not None and self.preprocessing:
            raise ValueError("the preprocessing variant carries no feature state; pass state=None")
        return self._sequence(points, masks, steps, state, min(m, len(points)), with_aux)

    def aux_loss(self, output: TrainOutput) -> torch.Tensor:
        """The auxiliary loss of a `forward_train` output (0 when there is none)."""
        if not output.aux_logits:
            return torch.zeros((), device=output.heads[0].cls_logits.device)
        return aux_occupancy_loss(output.aux_logits, output.aux_targets)

    def _sequence(self, points: list[torch.Tensor], masks: list[torch.Tensor], steps: list[torch.Tensor | None],
                  state: torch.Tensor | None, grad_steps: int, with_aux: bool) -> TrainOutput:
        """Warm-up (no_grad) over the first S - grad_steps scans, then the gradient scans."""
        if not points or len(points) != len(masks):
            raise ValueError(f"need S >= 1 point tensors and as many masks, got {len(points)} and {len(masks)}")
        if state is not None and not isinstance(state, torch.Tensor):
            raise ValueError(f"state must be None or the hidden map tensor, got {type(state).__name__}")
        b = points[0].shape[0]
        if self.preprocessing and not self._one_frame(points, steps, b):
            return self._window_sequence(points, masks, steps, grad_steps)
        warm = len(points) - grad_steps
        if warm:
            with torch.no_grad():  # one scan at a time: the warm-up's peak memory is one pass, whatever k
                for t in range(warm):
                    state = self._recur_all(points[t:t + 1], masks[t:t + 1], steps[t:t + 1], state, b,
                                            with_skip=False).hiddens[-1]
        aux_head = self.aux_head if with_aux and torch.is_grad_enabled() else None  # inference: no aux work
        hiddens, compensated, skips = self._recur_all(points[warm:], masks[warm:], steps[warm:], state, b,
                                                      aux_head is not None)
        decoded = self.dense.decode(torch.cat(hiddens), torch.cat(skips) if skips else None)
        heads = tuple(HeadOutput(c, x) for c, x in zip(decoded.cls_logits.split(b), decoded.box.split(b),
                                                       strict=True))
        logits, targets = [], []
        for j, comp in compensated:  # empty without the aux head
            t, step = warm + j, steps[warm + j]
            if t == 0 or aux_head is None:  # t == 0: compensated from a given state, no previous scan to supervise
                continue
            logits.append(aux_head(comp))
            targets.append(previous_occupancy_target(points[t - 1], masks[t - 1],
                                                     identity_transform6(b) if step is None else step,
                                                     self.grid, self.memory_grid))
        return TrainOutput(heads, tuple(logits), tuple(targets), hiddens[-1])

    def _one_frame(self, points: list[torch.Tensor], steps: list[torch.Tensor | None], b: int) -> bool:
        """Whether a preprocessing sequence is one window already in the key frame (as `prepare` gives it)."""
        return len(points) <= self.num_scans and all(t is None or torch.equal(t, identity_transform6(b, t.device))
                                                     for t in steps[1:])

    def _window_sequence(self, points: list[torch.Tensor], masks: list[torch.Tensor],
                         steps: list[torch.Tensor | None], grad_steps: int) -> TrainOutput:
        """The preprocessing variant over a stream of scans each in its own frame: one window per scan."""
        heads, state = [], None
        warm = len(points) - grad_steps
        for t in range(len(points)):
            with torch.set_grad_enabled(torch.is_grad_enabled() and t >= warm):
                head, state = self._step_window(points[t], masks[t], steps[t], state)
            if t >= warm:
                heads.append(head)
        return TrainOutput(tuple(heads), (), (), None)

    def _recur_all(self, points: list[torch.Tensor], masks: list[torch.Tensor], steps: list[torch.Tensor | None],
                   state: torch.Tensor | None, b: int, with_compensated: bool = False, with_skip: bool = True
                   ) -> Recurrence:
        """Encoder and pre-memory features batched over the scans, then the recurrence from `state`.

        Returns the hidden map after every scan, if asked (index, compensated previous state) for every
        scan that had a previous state, and with head_skip the backbone output of every scan (for decode).
        """
        dense = self.dense
        bev = self.encoder(torch.cat(points), torch.cat(masks))
        pre = dense.features(bev)
        xs = pre.x.split(b)
        skips = list(pre.skip.split(b)) if pre.skip is not None and with_skip else []
        hidden, hiddens, compensated = state, [], []
        for t in range(len(points)):
            ego = self.make_ego_map(None if hidden is None else steps[t], b).to(bev.device)
            had_state = hidden is not None
            hidden, comp = dense.recur(xs[t], hidden, ego)
            hiddens.append(hidden)
            if with_compensated and had_state:
                compensated.append((t, comp))
        return Recurrence(hiddens, compensated, skips)

    def _transforms(self, transforms: torch.Tensor | Sequence[torch.Tensor] | None, steps: int,
                    batch: int) -> list[torch.Tensor | None]:
        if transforms is None:
            return [None] * steps
        if isinstance(transforms, (torch.Tensor, np.ndarray)):
            t = torch.as_tensor(transforms)
            if t.dim() != 3 or tuple(t.shape) != (batch, steps, 6):
                raise ValueError(f"transforms must have shape (B, S, 6) = ({batch}, {steps}, 6), got {tuple(t.shape)}")
            return [check_transform6(t[:, i], batch) for i in range(steps)]
        items = list(transforms)
        if len(items) != steps:
            raise ValueError(f"need one (B, 6) transform per scan ({steps}), got {len(items)}")
        return [None if i is None else check_transform6(i, batch) for i in items]

    # -- host-side preparation -------------------------------------------------------------------------
    def prepare(self, frames: Sequence[Frame], training: bool = False, rng: np.random.Generator | None = None,
                num_scans: int | None = None) -> SequenceBatch:
        """Frames -> SequenceBatch: the key scan and its newest past scans, oldest first.

        S = 1 + min(num_scans - 1, fewest past scans in the batch). conv/interpolation: each scan in
        its own ego frame and T(t-1 -> t) from the poses. preprocessing: every scan moved into the
        key frame first (full 3-D transform), and identity transforms.
        """
        if not frames:
            raise ValueError("prepare needs at least one frame")
        want = self.num_scans if num_scans is None else num_scans
        if want < 1:
            raise ValueError(f"num_scans must be >= 1, got {want}")
        s = 1 + min(want - 1, *(len(f.past) for f in frames))
        seqs = [[*reversed(f.past[: s - 1]), f.key] for f in frames]
        points, masks = [], []
        for t in range(s):
            clouds = []
            for f, scans in zip(frames, seqs, strict=True):
                cloud = scan_points(scans[t])
                if self.preprocessing and t < s - 1:
                    cloud = transform_points(cloud, relative_transform(f.key.pose, scans[t].pose))
                clouds.append(prepare_points(cloud, self.grid, self.n_points, 4, training, rng, self.subsample))
            p, m = collate(clouds)
            points.append(p)
            masks.append(m)
        transforms = np.tile(np.array([1, 0, 0, 1, 0, 0], np.float32), (len(frames), s, 1))
        if not self.preprocessing:
            for i, scans in enumerate(seqs):
                for t in range(1, s):
                    transforms[i, t] = reduce_to_2d(relative_transform(scans[t].pose, scans[t - 1].pose))
        return SequenceBatch(tuple(points), tuple(masks), torch.from_numpy(transforms))


def move_points(points: torch.Tensor, transform6: torch.Tensor | None) -> torch.Tensor:
    """(B, N, D) points moved by (B, 6) 2-D transforms (x, y rotated and translated; other columns kept)."""
    if transform6 is None:
        return points
    t = transform6.to(points.dtype)
    x, y = points[..., 0], points[..., 1]
    xn = t[:, 0:1] * x + t[:, 1:2] * y + t[:, 4:5]
    yn = t[:, 2:3] * x + t[:, 3:4] * y + t[:, 5:6]
    return torch.cat([xn.unsqueeze(-1), yn.unsqueeze(-1), points[..., 2:]], dim=-1)


# ---------------------------------------------------------------------------------------------
# registration (the config and presets: timepillars_config.py)
# ---------------------------------------------------------------------------------------------
@MODELS.register(
    "timepillars", config=TimePillarsConfig, presets=PRESETS,
    summary="TimePillars: pillars, backbone, ConvGRU memory with an ego-motion-compensated state, anchor-free head")
def build_timepillars(cfg: TimePillarsConfig) -> TimePillars:
    encoder = ENCODERS.build(cfg.encoder)
    backbone = BACKBONES.build(cfg.backbone)
    head = HEADS.build(cfg.head)
    memory = MEMORY.build(cfg.memory)
    motion = MOTION.build(cfg.motion)
    dense = TimePillarsDense(backbone, head, memory, motion, cfg.memory_placement, encoder.out_channels,
                             head_skip=cfg.head_skip)
    aux = None
    if isinstance(motion, ConvMotion) and isinstance(cfg.motion, ConvMotionConfig) and cfg.motion.aux_head:
        aux = AuxOccupancyHead(memory.hidden_channels, cfg.motion.aux_channels)
    return TimePillars(encoder, dense, n_points=cfg.n_points, num_scans=cfg.num_scans, aux_head=aux,
                       subsample=cfg.subsample)
