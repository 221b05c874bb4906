"""torch.onnx export of a detector's two graphs: ``encoder.onnx`` and ``dense.onnx``.

- ``encoder.onnx`` (GPU/CPU): points (1, N_t, D) float32 + mask (1, N_t) bool -> bev (1, C, L, W).
  It holds the pillarization and the scatter-max (ScatterElements, reduction="max", opset >= 18).
- ``dense.onnx`` (the DLA part): bev [+ h_prev + motion_gates or ego_map] -> cls_logits, box [+ h_new].
  A motion compensation with host gates (TimePillars' `conv` motion, `HostGatedDense`) takes its gate
  maps (``motion_gates``, computed on the host by tp_plugin.models.host_gates from the manifest's
  ``runtime.motion_gates``), so the graph holds only the shifts of h_prev; any other recurrent model
  takes the ego transform already broadcast to a map (``ego_map``). Either way the graph needs no
  Expand or Tile.

Both graphs have static shapes (batch 1), a pinned opset and their weights embedded in the file
(the dynamo exporter runs with ``external_data=False``; a stray ``.data`` file is an error).
Input and output names are fixed (see `ENCODER_INPUTS`, `DENSE_OUTPUTS`, ...) and documented in
docs/export.md.
"""

from __future__ import annotations

import contextlib
import io
import logging
import re
import signal
import threading
import warnings
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeGuard, cast

import torch
from torch import nn

if TYPE_CHECKING:
    from tp_plugin.models.protocol import DetectorModule, StatefulDetectorModule

OPSET = 18
"""Pinned ONNX opset: the lowest with ScatterElements(reduction="max") for the encoder's scatter-max."""

ENCODER_FILE = "encoder.onnx"
DENSE_FILE = "dense.onnx"
ENCODER_INPUTS = ("points", "mask")
ENCODER_OUTPUTS = ("bev",)
DENSE_INPUTS = ("bev",)
STATE_INPUT = "h_prev"
EGO_INPUT = "ego_map"
DENSE_OUTPUTS = ("cls_logits", "box")
RECURRENT_OUTPUTS = ("h_new",)


class ExportFailure(RuntimeError):
    """torch.onnx could not export a graph, or the result breaks the export contract."""


@dataclass(frozen=True)
class TensorSpec:
    """Name, static shape and dtype of one graph input or output."""

    name: str
    shape: tuple[int, ...]
    dtype: str  # "float32" or "bool"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["shape"] = list(self.shape)
        return d


@dataclass(frozen=True)
class GraphSpec:
    """The I/O contract of one exported graph."""

    file: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"inputs": [t.to_dict() for t in self.inputs], "outputs": [t.to_dict() for t in self.outputs]}


def is_recurrent(model: DetectorModule) -> TypeGuard[StatefulDetectorModule]:
    """Whether the detector's dense part carries a hidden state (h_prev in, h_new out): state_kind != "none"."""
    from tp_plugin.models.protocol import is_recurrent as has_state

    return has_state(model)


def _dtype_name(t: torch.Tensor) -> str:
    return str(t.dtype).removeprefix("torch.")


def example_inputs(model: DetectorModule, seed: int = 0) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
    """Random (encoder inputs, dense inputs) with the graphs' static shapes (batch 1), from `seed`.

    Points fill the pillar grid's range with a random validity mask; the BEV is non-negative like
    the encoder's (ReLU, scatter-max) output; h_prev and the ego map (or its gate maps) come from the
    model's own helpers.
    """
    gen = torch.Generator().manual_seed(seed)
    grid, n, d = model.grid, model.n_points, model.point_dims
    lo = torch.tensor([grid.x_range[0], grid.y_range[0], grid.z_range[0]])
    hi = torch.tensor([grid.x_range[1], grid.y_range[1], grid.z_range[1]])
    points = torch.rand(1, n, d, generator=gen)
    points[..., :3] = lo + (hi - lo) * points[..., :3]
    if d > 4:
        points[..., 4:] *= 0.2  # time lag of a few 10 Hz scans
    mask = torch.rand(1, n, generator=gen) < 0.9
    channels = cast(int, model.encoder.out_channels)  # an int >= 1: the detector contract (missing_members)
    bev = torch.rand(1, channels, grid.nx, grid.ny, generator=gen)
    dense: tuple[torch.Tensor, ...] = (bev,)
    if is_recurrent(model):
        dense = (bev, *recurrent_example_inputs(model, gen))
    return (points, mask), dense


def recurrent_inputs(model: DetectorModule) -> tuple[str, str]:
    """The names of a recurrent dense graph's state and motion inputs: h_prev, then motion_gates or ego_map."""
    from tp_plugin.models.host_gates import GATES_INPUT
    from tp_plugin.models.protocol import host_gates

    return STATE_INPUT, GATES_INPUT if host_gates(model) is not None else EGO_INPUT


def dense_input_names(model: DetectorModule) -> tuple[str, ...]:
    """dense.onnx's input names, in order."""
    return DENSE_INPUTS + (recurrent_inputs(model) if is_recurrent(model) else ())


def dense_output_names(model: DetectorModule) -> tuple[str, ...]:
    """dense.onnx's output names, in order."""
    return DENSE_OUTPUTS + (RECURRENT_OUTPUTS if is_recurrent(model) else ())


def recurrent_example_inputs(model: StatefulDetectorModule, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """A random hidden state and the ego map (or its gate maps) of a random ZOD-like relative transform."""
    from tp_plugin.data.transforms import pose_from_xy_yaw
    from tp_plugin.models.motion import EGO_CHANNELS
    from tp_plugin.models.protocol import HostGatedDense, host_gates
    from tp_plugin.runtime.egomotion import ego_map

    h_prev = torch.randn(*model.zero_state(1).shape, generator=gen) * 0.5
    vals = torch.rand(3, generator=gen).double()
    rel = pose_from_xy_yaw(float(3.0 * vals[0]), float(vals[1] - 0.5), float(0.06 * (vals[2] - 0.5)))
    shape = (1, len(EGO_CHANNELS), *h_prev.shape[2:])  # the ego map lives on the state's (memory) grid
    ego = torch.from_numpy(ego_map(model.memory_grid, rel, shape))
    if host_gates(model) is not None:
        dense = cast(HostGatedDense, model.dense)
        with torch.no_grad():
            return h_prev, dense.gate_maps(ego)
    return h_prev, ego


class DenseGraph(nn.Module):
    """Flat-tensor wrapper of `model.dense` for export: (bev[, h_prev, motion_gates or ego_map]) -> maps.

    `gated`: the dense part takes its motion's gate maps (`HostGatedDense.forward_gated`).
    """

    def __init__(self, dense: nn.Module, recurrent: bool, gated: bool = False) -> None:
        super().__init__()
        self.dense = dense
        self.recurrent = recurrent
        self.gated = gated

    @classmethod
    def of(cls, model: DetectorModule) -> DenseGraph:
        """The export wrapper of `model`'s dense part, gated where the model has host gates."""
        from tp_plugin.models.protocol import host_gates

        return cls(model.dense, is_recurrent(model), host_gates(model) is not None)

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if self.recurrent:
            if self.gated:
                from tp_plugin.models.protocol import HostGatedDense

                head, h_new = cast(HostGatedDense, self.dense).forward_gated(*inputs)
            else:
                head, h_new = self.dense(*inputs)
            return head.cls_logits, head.box, h_new
        head = self.dense(*inputs)
        return head.cls_logits, head.box


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Silence the exporter's progress lines, registration logs and deprecation warnings."""
    loggers = [logging.getLogger(n) for n in ("torch", "torch.onnx", "torch.onnx._internal.exporter._registration",
                                             "onnxscript", "onnx_ir", "torch.export", "torch._export")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def plain(text: str) -> str:
    """`text` without terminal escape codes (torch.onnx colours its messages)."""
    return _ANSI.sub("", text)


def _first_line(exc: BaseException) -> str:
    text = plain(str(exc)).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def _caused_by_interrupt(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt is in the exception's chain (torch.onnx wraps what it catches)."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, KeyboardInterrupt):
            return True
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return False


@contextlib.contextmanager
def _noting_interrupts() -> Iterator[list[int]]:
    """Record every SIGINT (Ctrl-C) while the block runs, then raise KeyboardInterrupt as usual.

    torch.onnx catches exceptions inside its capture strategies and re-raises them as its own
    errors, so an interrupt can come out as an "export failed"; the record tells them apart.
    Only Python's default handler in the main thread is wrapped; otherwise the block runs unchanged.
    """
    seen: list[int] = []
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is not threading.main_thread() or previous is not signal.default_int_handler:
        yield seen
        return

    def handler(signum: int, frame: Any) -> None:
        seen.append(signum)
        signal.default_int_handler(signum, frame)  # raises KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    try:
        yield seen
    finally:
        signal.signal(signal.SIGINT, previous)


def export_graph(module: nn.Module, args: tuple[torch.Tensor, ...], path: Path, input_names: tuple[str, ...],
                 output_names: tuple[str, ...], opset: int = OPSET) -> GraphSpec:
    """Export one module to `path` (static shapes, weights embedded) and check the result.

    ExportFailure (one line, no terminal codes) if the module fails on its example inputs or torch.onnx
    cannot export it; KeyboardInterrupt if the user interrupted, even when torch.onnx wrapped it.
    """
    module = module.eval()
    try:
        with torch.no_grad():
            outputs = module(*args)
    except Exception as exc:  # a plugin's module that does not run on the contract's inputs
        raise ExportFailure(f"{path.name}: the model fails on example inputs of the export's shapes: "
                            f"{_first_line(exc)}") from exc
    outputs = outputs if isinstance(outputs, tuple) else (outputs,)
    with _noting_interrupts() as interrupts:
        try:
            with _quiet_exporter():
                torch.onnx.export(module, args, str(path), dynamo=True, opset_version=opset, external_data=False,
                                  input_names=list(input_names), output_names=list(output_names), verbose=False)
        except Exception as exc:  # the exporter raises many types; name the graph and keep the reason
            if interrupts or _caused_by_interrupt(exc):
                raise KeyboardInterrupt from None
            raise ExportFailure(f"{path.name}: torch.onnx export failed: {_first_line(exc)}") from exc
    spec = GraphSpec(
        path.name,
        tuple(TensorSpec(n, tuple(a.shape), _dtype_name(a)) for n, a in zip(input_names, args, strict=True)),
        tuple(TensorSpec(n, tuple(o.shape), _dtype_name(o)) for n, o in zip(output_names, outputs, strict=True)),
    )
    check_graph_file(path, spec, opset)
    return spec


def check_graph_file(path: Path, spec: GraphSpec, opset: int) -> None:
    """ExportFailure unless the file is one self-contained ONNX model with exactly `spec`'s static I/O."""
    import onnx

    strays = [p.name for p in path.parent.glob(f"{path.name}*") if p != path]
    if strays:
        raise ExportFailure(f"{path.name}: the exporter left external data files {strays}")
    model = onnx.load(str(path), load_external_data=False)
    for init in model.graph.initializer:
        if init.data_location == onnx.TensorProto.EXTERNAL:
            raise ExportFailure(f"{path.name}: initializer {init.name!r} is stored outside the file")
    onnx.checker.check_model(model)
    versions = {imp.domain: imp.version for imp in model.opset_import}
    if versions.get("", versions.get("ai.onnx")) != opset:
        raise ExportFailure(f"{path.name}: opset {versions} is not the pinned {opset}")
    for kind, values, expected in (("input", model.graph.input, spec.inputs),
                                   ("output", model.graph.output, spec.outputs)):
        got = [(v.name, tuple(d.dim_value if d.HasField("dim_value") else -1
                              for d in v.type.tensor_type.shape.dim)) for v in values]
        want = [(t.name, t.shape) for t in expected]
        if got != want:
            raise ExportFailure(f"{path.name}: graph {kind}s {got} differ from the contract {want}")


def export_graphs(model: DetectorModule, folder: str | Path, opset: int = OPSET, seed: int = 0) -> dict[str, GraphSpec]:
    """Write encoder.onnx and dense.onnx of `model` into `folder`; returns their I/O specs by file name."""
    from tp_plugin.models.protocol import missing_members

    missing = missing_members(model)
    if missing:
        raise ExportFailure(f"{type(model).__name__} cannot be exported: it lacks {', '.join(missing)} of the "
                            "detector contract (see tp_plugin.models.protocol.Detector)")
    folder = Path(folder)
    was_training = model.training
    model.eval()
    try:
        enc_args, dense_args = example_inputs(model, seed)
        encoder = export_graph(model.encoder, enc_args, folder / ENCODER_FILE, ENCODER_INPUTS, ENCODER_OUTPUTS,
                               opset)
        dense = export_graph(DenseGraph.of(model), dense_args, folder / DENSE_FILE, dense_input_names(model),
                             dense_output_names(model), opset)
    finally:
        model.train(was_training)
    return {ENCODER_FILE: encoder, DENSE_FILE: dense}
