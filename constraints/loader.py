"""Load a model safely: never read external data, never open a path outside the model's folder.

`load_model` turns a path (or an in-memory ModelProto) into a `LoadedModel` or raises
ModelInputError with a one-line reason (missing, directory, empty, not ONNX, over 2 GiB).
`set_input_shapes` fixes the dynamic dims of named graph inputs (trtexec's `--shapes`, parsed by
`parse_input_shape`) before anything else reads the model; a name, rank or value that does not fit
the model is a ModelInputError. `validate` runs onnx's checker and strict shape inference and turns
their failures into findings (MOD001, MOD002) instead of exceptions; it returns the shape-inferred model.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from constraints.errors import ModelInputError
from constraints.report import Finding

if TYPE_CHECKING:
    from onnx import GraphProto, ModelProto, TensorProto

PROTOBUF_LIMIT = 2**31 - 1  # bytes; a single protobuf message cannot be larger
EXTERNAL = 1  # onnx.TensorProto.EXTERNAL


@dataclass
class ExternalRef:
    tensor: str
    location: str
    offset: int
    length: int | None


@dataclass
class LoadedModel:
    """A parsed model without its external weights, plus what loading found.

    `owned` is false while `model` is the caller's own ModelProto, which nothing here may mutate.
    """

    model: ModelProto
    name: str
    folder: str | None
    findings: list[Finding] = field(default_factory=list)
    external: list[ExternalRef] = field(default_factory=list)
    external_bytes: int = 0
    owned: bool = True


def load_model(source: str | os.PathLike[str] | ModelProto) -> LoadedModel:
    """Parse `source`; raise ModelInputError when it is not a usable ONNX model."""
    from onnx import ModelProto

    if isinstance(source, ModelProto):
        model, name, folder = source, source.graph.name or "<memory>", None
    elif isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        model, name, folder = _read_file(path), path, os.path.dirname(os.path.abspath(path))
    else:
        raise ModelInputError(f"expected a path or an onnx.ModelProto, got {type(source).__name__}")
    if not model.HasField("graph"):
        raise ModelInputError(f"{name}: not an ONNX model (no graph in the protobuf)")
    loaded = LoadedModel(model=model, name=name, folder=folder, owned=not isinstance(source, ModelProto))
    _inspect_external_data(loaded)
    _inline_functions(loaded)
    return loaded


def _read_file(path: str) -> ModelProto:
    from google.protobuf.message import DecodeError
    from onnx import ModelProto

    if not os.path.exists(path):
        raise ModelInputError(f"{path}: no such file")
    if os.path.isdir(path):
        raise ModelInputError(f"{path}: is a directory, not an ONNX file")
    size = os.path.getsize(path)
    if size == 0:
        raise ModelInputError(f"{path}: empty file")
    if size > PROTOBUF_LIMIT:
        raise ModelInputError(
            f"{path}: {size / 2**30:.1f} GiB in one file exceeds the 2 GiB protobuf limit; "
            "save the weights as external data"
        )
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise ModelInputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    model = ModelProto()
    try:
        model.ParseFromString(data)
    except (DecodeError, ValueError, RuntimeError, RecursionError) as exc:
        reason = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise ModelInputError(f"{path}: not an ONNX model (protobuf parse failed: {reason})") from None
    return model


def _all_tensors(graph: GraphProto, depth: int = 0) -> list[TensorProto]:
    """Initializers and tensor attributes of `graph` and of its subgraphs (bounded depth)."""
    tensors = list(graph.initializer) + [s.values for s in graph.sparse_initializer]
    if depth > 64:
        return tensors
    for node in graph.node:
        for attr in node.attribute:
            if attr.HasField("t"):
                tensors.append(attr.t)
            tensors.extend(attr.tensors)
            if attr.HasField("g"):
                tensors.extend(_all_tensors(attr.g, depth + 1))
            for sub in attr.graphs:
                tensors.extend(_all_tensors(sub, depth + 1))
    return tensors


def _inspect_external_data(loaded: LoadedModel) -> None:
    """Collect external-data references; flag unsafe or missing files without opening any."""
    refs: list[ExternalRef] = []
    for tensor in _all_tensors(loaded.model.graph):
        if tensor.data_location != EXTERNAL:
            continue
        entries = {e.key: e.value for e in tensor.external_data}
        refs.append(ExternalRef(tensor.name, entries.get("location", ""),
                                _to_int(entries.get("offset"), 0) or 0, _to_int(entries.get("length"), None)))
    loaded.external = refs
    checked: dict[str, int | None] = {}
    total = 0
    for ref in refs:
        problem = _unsafe_location(ref.location, loaded.folder)
        if problem:
            loaded.findings.append(Finding(
                "MOD007", "error", f"external data of '{ref.tensor}' {problem}: '{ref.location}' (not opened)",
                hint="keep external data files next to the model (relative paths, no '..')",
                limit="location inside the model's folder", actual=ref.location))
            continue
        if loaded.folder is None:
            total += ref.length or 0
            continue
        full = os.path.join(loaded.folder, ref.location)
        if full not in checked:
            checked[full] = os.path.getsize(full) if os.path.isfile(full) else None
        size = checked[full]
        if size is None:
            loaded.findings.append(Finding(
                "MOD008", "error", f"external data file '{ref.location}' of '{ref.tensor}' is missing",
                hint="ship the .data file with the model", limit="file exists", actual="missing"))
            continue
        need = ref.offset + (ref.length if ref.length is not None else 0)
        if ref.length is not None and need > size:
            loaded.findings.append(Finding(
                "MOD008", "error",
                f"external data of '{ref.tensor}' needs bytes up to {need} of '{ref.location}' ({size} bytes)",
                hint="re-save the model and its data file together", limit=f"file >= {need} bytes",
                actual=f"{size} bytes"))
        total += ref.length if ref.length is not None else max(size - ref.offset, 0)
    loaded.external_bytes = total
    if total > PROTOBUF_LIMIT:
        loaded.findings.append(Finding(
            "MOD009", "info", f"the model keeps {total / 2**30:.2f} GiB of weights in external data "
            "(not loaded: the linter reads the graph only)", limit="<= 2 GiB read", actual=f"{total} bytes"))


def _unsafe_location(location: str, folder: str | None) -> str:
    """Why an external-data location is unsafe ('' when it is fine)."""
    if not location:
        return "has no location"
    if "\x00" in location:
        return "has a NUL byte in its location"
    if os.path.isabs(location) or re.match(r"^[A-Za-z]:", location) or location.startswith(("\\", "/")):
        return "uses an absolute path"
    norm = os.path.normpath(location.replace("\\", "/"))
    if norm == ".." or norm.startswith("../") or norm.startswith(".."):
        return "points outside the model's folder"
    if folder is not None:
        real_folder = os.path.realpath(folder)
        real = os.path.realpath(os.path.join(folder, norm))
        if os.path.commonpath([real_folder, real]) != real_folder:
            return "resolves (through a link) outside the model's folder"
    return ""


def _to_int(text: Any, default: int | None) -> int | None:
    try:
        return int(text)
    except (TypeError, ValueError):
        return default


def _inline_functions(loaded: LoadedModel) -> None:
    """Inline model-local functions so their nodes are linted; report when that fails."""
    if not loaded.model.functions:
        return
    try:
        from onnx import inliner

        loaded.model = inliner.inline_local_functions(loaded.model)
        loaded.owned = True
    except Exception as exc:
        loaded.findings.append(Finding(
            "MOD011", "error", f"model-local functions could not be inlined: {_one_line(exc)}",
            hint="export with function inlining (the default of torch.onnx.export optimize=True)"))


def parse_input_shape(spec: str) -> dict[str, tuple[int, ...]]:
    """trtexec's shape syntax: `NAME:1x3x640x640`, several joined by commas; a NAME holding ':' may be
    quoted ('input:0':1x3x224x224). Raises ValueError naming what is malformed."""
    shapes: dict[str, tuple[int, ...]] = {}
    for part in spec.split(","):
        name, sep, dims = part.strip().rpartition(":")
        if len(name) >= 2 and name[0] == name[-1] and name[0] in "'\"":
            name = name[1:-1]
        values = dims.strip().split("x")
        if not sep or not name or not all(v.isascii() and v.isdigit() and int(v) > 0 for v in values):
            raise ValueError(f"malformed input shape {part.strip()!r}: expected NAME:DIMS with positive dims, "
                             "like images:1x3x640x640")
        shape = tuple(int(v) for v in values)
        if shapes.get(name, shape) != shape:
            raise ValueError(f"input shape of {name!r} given twice: {_dims(shapes[name])} and {_dims(shape)}")
        shapes[name] = shape
    return shapes


def set_input_shapes(loaded: LoadedModel, shapes: Mapping[str, Sequence[int]]) -> dict[str, tuple[int, ...]]:
    """Fix every dim of the named graph inputs; returns the shapes set, by input name.

    Runs before the checker and shape inference, so they and everything after see the static
    shapes. Any dim but a static size may be set: no value, a named or anonymous ('?', `_anonymous`)
    dim_param, a negative dim_value (Paddle2ONNX's -1; those of outputs and value_info become unknown).
    A name that is not a graph input (with the close match), a rank that differs, a value that differs
    from a static dim (dim_value >= 0), one named dim given two values, or a shape that is not a
    sequence of positive ints raises ModelInputError with every problem in one line. The caller's
    ModelProto is never mutated (it is copied first).
    """
    from registry.errors import suggest

    wanted = _checked_shapes(shapes)
    graph = loaded.model.graph
    weights = {t.name for t in graph.initializer}
    inputs = {vi.name: vi for vi in graph.input if vi.name not in weights}
    problems: list[str] = []
    symbols: dict[str, tuple[int, str]] = {}  # dim_param -> (value, where it was set)
    for name, shape in wanted.items():
        vi = inputs.get(name)
        if vi is None:
            listing = ", ".join(repr(n) for n in list(inputs)[:8]) + (" ..." if len(inputs) > 8 else "")
            close = suggest(name, inputs)
            problems.append(f"input shape {name}:{_dims(shape)}: {name!r} is not a graph input of {loaded.name}"
                            + (close or f" (its inputs: {listing or 'none'})"))
            continue
        if vi.type.WhichOneof("value") != "tensor_type":
            problems.append(f"input shape {name}:{_dims(shape)}: graph input {name!r} is not a tensor")
            continue
        if not vi.type.tensor_type.HasField("shape"):
            continue  # unknown rank: any shape fits
        dims = vi.type.tensor_type.shape.dim
        current = "[" + ", ".join(_dim_text(d) for d in dims) + "]"
        if len(dims) != len(shape):
            problems.append(f"input shape {name}:{_dims(shape)} has rank {len(shape)}; graph input {name!r} "
                            f"has rank {len(dims)} {current}")
            continue
        for axis, (dim, value) in enumerate(zip(dims, shape, strict=True)):
            kind = dim.WhichOneof("value")
            if kind == "dim_value" and dim.dim_value >= 0 and dim.dim_value != value:
                problems.append(f"input shape {name}:{_dims(shape)}: dim {axis} of graph input {name!r} {current} "
                                f"is static {dim.dim_value}, not {value}")
            elif kind == "dim_param" and not _anonymous(dim.dim_param):
                seen = symbols.setdefault(dim.dim_param, (value, f"{name!r} dim {axis}"))
                if seen[0] != value:
                    problems.append(f"input shape {name}:{_dims(shape)}: dim {axis} of graph input {name!r} is "
                                    f"{dim.dim_param!r}, which {seen[1]} sets to {seen[0]}, not {value}")
    if problems:
        raise ModelInputError("; ".join(problems))
    if not loaded.owned:
        from onnx import ModelProto

        copy = ModelProto()
        copy.CopyFrom(loaded.model)
        loaded.model, loaded.owned = copy, True
    for vi in loaded.model.graph.input:
        if vi.name in wanted and vi.name not in weights:
            tensor_shape = vi.type.tensor_type.shape
            del tensor_shape.dim[:]
            for value in wanted[vi.name]:
                tensor_shape.dim.add().dim_value = value
    _unmark_negative_dims(loaded.model.graph)
    return wanted


def _unmark_negative_dims(graph: GraphProto) -> None:
    """Negative dim_values (Paddle2ONNX's dynamic dims) of outputs and value_info become unknown dims, so
    shape inference derives them from the input shapes just set instead of keeping a declared -1."""
    for vi in list(graph.output) + list(graph.value_info):
        if vi.type.WhichOneof("value") == "tensor_type":
            for dim in vi.type.tensor_type.shape.dim:
                if dim.WhichOneof("value") == "dim_value" and dim.dim_value < 0:
                    dim.ClearField("dim_value")


def _checked_shapes(shapes: Any) -> dict[str, tuple[int, ...]]:
    """`shapes` as {name: tuple of positive ints}; ModelInputError when it is anything else."""
    if not isinstance(shapes, Mapping):
        raise ModelInputError(f"input_shapes must map input names to shapes, like {{'images': (1, 3, 640, 640)}}; "
                              f"got {type(shapes).__name__}")
    out: dict[str, tuple[int, ...]] = {}
    for name, shape in shapes.items():
        ok = isinstance(shape, Sequence) and not isinstance(shape, (str, bytes)) and len(shape) > 0 and all(
            isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape)
        if not isinstance(name, str) or not name or not ok:
            raise ModelInputError(f"input shape {name!r}: {shape!r} is not a name and a non-empty sequence of "
                                  "positive ints, like 'images': (1, 3, 640, 640)")
        out[name] = tuple(int(d) for d in shape)
    return out


def _anonymous(dim_param: str) -> bool:
    """A dim_param naming no symbol ('?', which Paddle2ONNX writes for every unknown dim, or '-1'); only a
    name with a letter or '_' ('N', 'batch', 'unk__3') ties the dims that carry it to one value."""
    return not any(c.isalpha() or c == "_" for c in dim_param)


def _dims(shape: Sequence[int]) -> str:
    return "x".join(str(d) for d in shape)


def _dim_text(dim: Any) -> str:
    kind = dim.WhichOneof("value")
    return str(dim.dim_value) if kind == "dim_value" else (dim.dim_param or "?") if kind else "?"


_NODE_PATTERNS = (
    re.compile(r"Name:\s*(?P<node>[^\s]*)\s+OpType:\s*(?P<op>[\w.]+)"),
    re.compile(r"op_type:\s*(?P<op>[\w.]+),\s*node name:\s*(?P<node>[^)]*)\)"),
    re.compile(r"node[:\s]+name:\s*(?P<node>[^\s]+)\s+OpType:\s*(?P<op>[\w.]+)"),
)


def _one_line(exc: BaseException, limit: int = 300) -> str:
    text = " ".join(str(exc).split())
    return (text[:limit] + "...") if len(text) > limit else text or type(exc).__name__


def _locate(text: str) -> tuple[str, str]:
    for pattern in _NODE_PATTERNS:
        match = pattern.search(text)
        if match:
            return match.group("node"), match.group("op")
    return "", ""


def validate(loaded: LoadedModel) -> tuple[ModelProto | None, list[Finding]]:
    """onnx.checker + strict shape inference as findings; returns the best inferred model."""
    import onnx

    findings: list[Finding] = []
    model = _checkable_copy(loaded)
    try:
        onnx.checker.check_model(model, full_check=False)
    except Exception as exc:  # the checker raises ValidationError, or C++ errors on odd protos
        text = _one_line(exc)
        node, op = _locate(text)
        findings.append(Finding("MOD001", "error", f"onnx.checker: {text}", node=node, op_type=op,
                                hint="fix the exporter output so that onnx.checker.check_model passes"))
    inferred = None
    try:
        inferred = onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True, data_prop=True)
    except Exception as exc:
        text = _one_line(exc)
        node, op = _locate(text)
        findings.append(Finding("MOD002", "error", f"shape inference: {text}", node=node, op_type=op,
                                hint="shapes or types of this node do not match its inputs"))
        try:
            inferred = onnx.shape_inference.infer_shapes(model, check_type=False, strict_mode=False, data_prop=True)
        except Exception:
            inferred = None
    return inferred, findings


def _checkable_copy(loaded: LoadedModel) -> ModelProto:
    """The model, with externally stored initializers turned into typed graph inputs.

    The checker would otherwise look for data files relative to the current directory. A
    declared input of the same type and shape keeps the checker and shape inference exact.
    """
    from onnx import ModelProto, helper

    external = [t for t in loaded.model.graph.initializer if t.data_location == EXTERNAL]
    if not external:
        return loaded.model
    copy = ModelProto()
    copy.CopyFrom(loaded.model)
    names = {t.name for t in external}
    keep = [t for t in copy.graph.initializer if t.name not in names]
    del copy.graph.initializer[:]
    copy.graph.initializer.extend(keep)
    declared = {vi.name for vi in copy.graph.input}
    for tensor in external:
        if tensor.name not in declared:
            copy.graph.input.append(helper.make_tensor_value_info(tensor.name, tensor.data_type, list(tensor.dims)))
    return copy
