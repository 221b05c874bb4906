"""Load a model safely: never read external data, never open a path outside the model's folder.

`load_model` turns a path (or an in-memory ModelProto) into a `LoadedModel` or raises
ModelInputError with a one-line reason (missing, directory, empty, not ONNX, over 2 GiB).
`validate` runs onnx's checker and strict shape inference and turns their failures into
findings (MOD001, MOD002) instead of exceptions; it returns the shape-inferred model.
"""

from __future__ import annotations

import os
import re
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
    """A parsed model without its external weights, plus what loading found."""

    model: ModelProto
    name: str
    folder: str | None
    findings: list[Finding] = field(default_factory=list)
    external: list[ExternalRef] = field(default_factory=list)
    external_bytes: int = 0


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
    loaded = LoadedModel(model=model, name=name, folder=folder)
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
    except Exception as exc:
        loaded.findings.append(Finding(
            "MOD011", "error", f"model-local functions could not be inlined: {_one_line(exc)}",
            hint="export with function inlining (the default of torch.onnx.export optimize=True)"))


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
