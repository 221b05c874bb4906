"""The detector contract: what every model in MODELS offers to training, evaluation, export and the runtime.

Three callers drive a detector, so the seam is typed once here instead of being guessed with flags
and ``hasattr``:

- ``prepare(frames, training, rng, num_scans) -> FrameBatch | SequenceBatch``: host-side numpy
  preprocessing (range filter, N_t matching, multi-scan aggregation) into batched tensors;
- ``forward_train(inputs, state=None, grad_steps=None) -> TrainOutput``: the head maps of the
  scans that carry gradients (the keyframe last), the auxiliary logits and targets where the
  model has an auxiliary task, and the final state. A recurrent model runs the first
  ``S - grad_steps`` scans under ``no_grad`` (the warm-up of the paper's training cycle);
- ``step(points, mask, transform6, state) -> (HeadOutput, new state)``: one scan of a stream;
- ``zero_state(batch)``: the state a reset feeds to an exported dense graph (None: stateless);
- the grids (``grid``: pillars, ``head_grid``: head maps) and the ``encoder`` / ``dense`` halves
  (``nn.Module`` s) that export splits into ``encoder.onnx`` and ``dense.onnx``; export sizes the BEV
  between them from ``encoder.out_channels`` and the pillar grid.

``state_kind`` says what a model carries between scans: ``"none"`` (PointPillars, MF PointPillars),
``"hidden"`` (a feature map: TimePillars with conv or interpolation motion; such models also satisfy
`RecurrentDetector`), or ``"window"`` (TimePillars with motion-compensated input: past clouds).

`check_detector_entry` (on a builder's return annotation, for plugins too) and `check_detector` (on
every built object) are the MODELS registry's checks, installed by tp_plugin.models before any
model registers, so a plugin that lacks a member is refused with the member named, never later
with an AttributeError.
"""

from __future__ import annotations

import inspect
import typing
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from tp_plugin.data.types import BevGrid, Frame

from .head import HeadOutput
from .host_gates import HostGates

if TYPE_CHECKING:
    from registry import Entry

StateKind = Literal["none", "hidden", "window"]
STATE_KINDS: tuple[str, ...] = typing.get_args(StateKind)


class FrameBatch(NamedTuple):
    """Inputs of a single-pass detector: points (B, N_t, D) float32 and their validity mask (B, N_t) bool."""

    points: torch.Tensor
    mask: torch.Tensor


class SequenceBatch(NamedTuple):
    """Inputs of a recurrent detector, oldest scan first: S tensors (B, N_t, 4), S masks (B, N_t) and
    transforms (B, S, 6) with entry t = T(scan t-1 -> scan t) (entry 0 is used only when a state is given)."""

    points: tuple[torch.Tensor, ...]
    masks: tuple[torch.Tensor, ...]
    transforms: torch.Tensor


ModelInputs = FrameBatch | SequenceBatch


class TrainOutput(NamedTuple):
    """What `forward_train` returns.

    heads: the head maps of the scans run with gradients, oldest first (the keyframe is last);
    aux_logits / aux_targets: the auxiliary task's pairs (empty for models without one);
    state: the state after the last scan (None for stateless models).
    """

    heads: tuple[HeadOutput, ...]
    aux_logits: tuple[torch.Tensor, ...] = ()
    aux_targets: tuple[torch.Tensor, ...] = ()
    state: Any = None


@runtime_checkable
class Detector(Protocol):
    """The members every registered model has (see the module docstring)."""

    encoder: nn.Module
    dense: nn.Module
    n_points: int
    num_scans: int
    point_dims: int

    @property
    def state_kind(self) -> StateKind: ...

    @property
    def grid(self) -> BevGrid: ...

    @property
    def head_grid(self) -> BevGrid: ...

    def prepare(self, frames: Sequence[Frame], training: bool = False, rng: np.random.Generator | None = None,
                num_scans: int | None = None) -> ModelInputs: ...

    def forward_train(self, inputs: ModelInputs, state: Any = None, grad_steps: int | None = None) -> TrainOutput: ...

    def step(self, points: torch.Tensor, mask: torch.Tensor, transform6: torch.Tensor | np.ndarray | None = None,
             state: Any = None) -> tuple[HeadOutput, Any]: ...

    def zero_state(self, batch: int) -> torch.Tensor | None: ...

    def aux_loss(self, output: TrainOutput) -> torch.Tensor: ...


@runtime_checkable
class RecurrentDetector(Detector, Protocol):
    """A detector with a hidden feature map (``state_kind == "hidden"``): the memory grid and the ego map."""

    @property
    def memory_grid(self) -> BevGrid: ...

    def make_ego_map(self, transform6: torch.Tensor | np.ndarray | None, batch: int) -> torch.Tensor: ...


@runtime_checkable
class HostGatedDense(Protocol):
    """A recurrent dense part whose motion compensation can take gate maps computed on the host.

    ``host_gates()`` is the record the host computes them from (tp_plugin.models.host_gates), or None
    where the motion needs the ego map itself; ``forward_gated(bev, h_prev, gates)`` is what dense.onnx
    then computes, and ``gate_maps(ego_map)`` its torch reference. TimePillarsDense is one; a plugin's
    dense part that is not keeps the ``ego_map`` input.
    """

    def host_gates(self) -> HostGates | None: ...

    def gate_maps(self, ego_map: torch.Tensor) -> torch.Tensor: ...

    def forward_gated(self, bev: torch.Tensor, h_prev: torch.Tensor, gates: torch.Tensor) -> Any: ...


def host_gates(model: Any) -> HostGates | None:
    """The host-gate record of a recurrent model's dense part (`HostGatedDense`), or None (it takes the ego map)."""
    dense = getattr(model, "dense", None)
    return dense.host_gates() if isinstance(dense, HostGatedDense) else None


class DetectorModule(Detector, Protocol):
    """A `Detector` that is a torch module, as the built-in models are: the type export and training take.

    For type checkers only (typing has no intersection of a class and a protocol, so the `nn.Module`
    members export uses are repeated here); the run-time checks are `check_detector` and `missing_members`.
    """

    training: bool

    def eval(self) -> Any: ...

    def train(self, mode: bool = True) -> Any: ...


class StatefulDetectorModule(DetectorModule, Protocol):
    """A `DetectorModule` with state between scans (``state_kind`` "hidden" or "window", see `is_recurrent`):
    export feeds its dense graph an all-zero state and an ego map on the memory grid."""

    @property
    def memory_grid(self) -> BevGrid: ...

    def make_ego_map(self, transform6: torch.Tensor | np.ndarray | None, batch: int) -> torch.Tensor: ...

    def zero_state(self, batch: int) -> torch.Tensor: ...


DETECTOR_MEMBERS: tuple[str, ...] = ("encoder", "dense", "n_points", "num_scans", "point_dims", "state_kind", "grid",
                                     "head_grid", "prepare", "forward_train", "step", "zero_state", "aux_loss")
CALLABLE_MEMBERS = frozenset({"prepare", "forward_train", "step", "zero_state", "aux_loss"})
RECURRENT_MEMBERS: tuple[str, ...] = ("memory_grid", "make_ego_map")
INSTANCE_MEMBERS = frozenset({"encoder", "dense", "n_points", "num_scans", "point_dims"})
"""Members usually set in __init__, so a class (not an instance) cannot be checked for them."""


class DetectorContractError(TypeError):
    """A model that lacks a member of the detector contract; the message names the members."""


def missing_members(obj: Any, *, is_class: bool = False) -> list[str]:
    """The contract members `obj` (an instance, or a class with `is_class`) lacks, in contract order."""
    missing = []
    for name in DETECTOR_MEMBERS:
        if is_class and name in INSTANCE_MEMBERS:
            continue
        if is_class:
            ok = any(name in vars(k) for k in inspect.getmro(obj))
            ok = ok and (name not in CALLABLE_MEMBERS or callable(inspect.getattr_static(obj, name)))
        else:
            try:
                value = getattr(obj, name)
            except AttributeError:
                value = _MISSING
            ok = value is not _MISSING and (name not in CALLABLE_MEMBERS or callable(value))
        if not ok:
            missing.append(name)
    if not is_class:
        missing += _missing_halves(obj, missing)
    if not missing and not is_class:
        kind = obj.state_kind
        if kind not in STATE_KINDS:
            missing.append(f"state_kind (got {kind!r}, expected one of {', '.join(STATE_KINDS)})")
        elif kind == "hidden":
            missing += [n for n in RECURRENT_MEMBERS if not hasattr(obj, n)]
    return missing


_MISSING = object()


def _missing_halves(obj: Any, missing: list[str]) -> list[str]:
    """What export needs of the two halves: modules, and the encoder's output width (an int >= 1)."""
    out = []
    for half in ("encoder", "dense"):
        if half not in missing and not isinstance(getattr(obj, half), nn.Module):
            out.append(f"{half} (an nn.Module, got {type(getattr(obj, half)).__name__})")
    if "encoder" not in missing:
        width = getattr(obj.encoder, "out_channels", None)
        if not isinstance(width, int) or isinstance(width, bool) or width < 1:
            out.append("encoder.out_channels" + ("" if width is None else f" (an int >= 1, got {width!r})"))
    return out


def check_detector(obj: Any, name: str = "") -> None:
    """DetectorContractError unless `obj` implements the detector contract; names every missing member."""
    missing = missing_members(obj)
    if missing:
        what = f"model {name!r}" if name else type(obj).__name__
        raise DetectorContractError(
            f"{what} ({type(obj).__name__}) does not implement the tp-plugin detector contract: missing "
            f"{', '.join(missing)} (see tp_plugin.models.protocol.Detector)")


def check_detector_class(cls: Any, name: str = "") -> None:
    """The registration-time check: a builder's return class must have the contract's methods and properties."""
    if not isinstance(cls, type):
        return
    missing = missing_members(cls, is_class=True)
    if missing:
        raise DetectorContractError(
            f"model {name!r}: its builder returns {cls.__name__}, which does not implement the tp-plugin detector "
            f"contract: missing {', '.join(missing)} (see tp_plugin.models.protocol.Detector)")


def check_detector_entry(entry: Entry) -> None:
    """The registration-time check on the class a model builder says it returns (if it says)."""
    try:
        returned = typing.get_type_hints(entry.builder).get("return")
    except Exception:  # unresolvable annotations: the built object is checked instead
        return
    if isinstance(returned, type):
        check_detector_class(returned, entry.name)


def is_recurrent(model: Any) -> bool:
    """Whether the model carries state between scans (a hidden map or a window of clouds)."""
    return model.state_kind != "none"
