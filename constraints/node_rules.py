"""Per-node rules: place every node (DLA, GPU, folded, passthrough) and report why.

For each node the target's support entry decides: ops the parser cannot import (OPS002),
plugins from custom domains (OPS003), ops with no DLA layer (OPS001 or a POL rule for the
policy families), and for DLA-capable ops every limit of the table plus the device limits
(dtype, batch, dims, static shapes). All failing limits are reported, not only the first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, TypedDict

from constraints.checks import evaluate, fmt
from constraints.facts import COMPARE_OPS, node_facts
from constraints.graph import DEFAULT_DOMAINS, GraphIndex, known_dims
from constraints.report import Finding, Severity
from constraints.targets import OpSupport, Target

POLICY_RULES = {"attention": "POL001", "recurrent": "POL002", "scatter": "POL003", "sparse": "POL004"}
QDQ_OPS = frozenset({"QuantizeLinear", "DequantizeLinear"})
ONNX_DOMAINS = ("ai.onnx.ml", "ai.onnx.preview.training", "ai.onnx.preview", "ai.onnx.training")
DTYPE_NAMES = {1: "FLOAT", 2: "UINT8", 3: "INT8", 5: "INT16", 6: "INT32", 7: "INT64", 9: "BOOL",
               10: "FLOAT16", 11: "DOUBLE", 16: "BFLOAT16"}


@dataclass
class NodeVerdicts:
    """Placement per node ("dla", "gpu", "folded", "passthrough") and the node findings."""

    placement: list[str]
    findings: list[Finding] = field(default_factory=list)


def module_path(node: Any) -> str:
    """PyTorch module path recorded by the dynamo exporter ("layer1.0.conv1 (Conv2d)"), or ''."""
    for prop in node.metadata_props:
        if prop.key != "namespace":
            continue
        modules = []
        for segment in prop.value.split("/"):
            name, _, cls = segment.partition(":")
            cls = cls.strip()
            if cls.startswith("aten.") or not cls:
                continue
            modules.append((name.strip(), cls.rsplit(".", 1)[-1]))
        named = [m for m in modules if m[0]]
        if named:
            return f"{named[-1][0]} ({named[-1][1]})"
    return ""


class _Emitter:
    def __init__(self, index: GraphIndex, target: Target, fallback: bool) -> None:
        self.index, self.target, self.fallback = index, target, fallback
        self.findings: list[Finding] = []
        self.dtypes = frozenset(target.limit_value("dtypes", []) or [])
        self.max_batch, self.max_dim = target.limit_value("max_batch"), target.limit_value("max_dim")

    def add(self, i: int, rule: str, severity: Severity, message: str, *, hint: str = "", limit: str = "",
            actual: str = "", sources: tuple[str, ...] = ()) -> None:
        node = self.index.nodes[i]
        self.findings.append(Finding(
            rule=rule, severity=severity, message=message, node=self.index.names[i], op_type=node.op_type,
            hint=hint, limit=limit, actual=actual, sources=tuple(sources), node_index=i, module=module_path(node)))

    def device(self, i: int, rule: str, message: str, **kw: Any) -> None:
        """A reason the node cannot run on the DLA: an error, or a warning under GPU fallback."""
        if self.fallback:
            self.add(i, rule, "warning", message + " (falls back to GPU)", **kw)
        else:
            self.add(i, rule, "error", message, **kw)


def evaluate_nodes(index: GraphIndex, target: Target, fallback: bool) -> NodeVerdicts:
    """Place and check every node of the graph."""
    from onnx import defs

    emit = _Emitter(index, target, fallback and target.is_dla)
    placement = ["gpu"] * len(index.nodes)
    known_cache: dict[tuple[str, str], bool] = {}
    for i, node in enumerate(index.nodes):
        domain = "" if node.domain == "ai.onnx" else node.domain
        if domain not in DEFAULT_DOMAINS:
            _custom_domain(emit, i, domain, target)
            continue
        key = (node.op_type, domain)
        if key not in known_cache:
            known_cache[key] = defs.has(node.op_type, domain)
        if not known_cache[key]:
            emit.add(i, "MOD005", "error", f"'{node.op_type}' is not an ONNX operator",
                     hint="fix the op name, or give a custom op its own domain (a plugin)")
            continue
        entry = target.op(node.op_type)
        if index.folded[i]:
            if entry.status == "unsupported":
                emit.add(i, "OPS002", "error", f"{node.op_type}: {entry.reason}", hint=entry.hint,
                         sources=entry.sources)
            placement[i] = "folded"
            continue
        if target.is_dla and node.op_type in QDQ_OPS and entry.status in ("native", "unverified"):
            # an accepted Q/DQ collapses into the INT8 scales of its neighbours: no layer of its own, so it
            # neither counts as a compute node nor splits the partition; constraints/quant.py checks it
            placement[i] = "passthrough"
            continue
        try:
            placement[i] = _place(emit, i, entry, target)
        except Exception as exc:  # a malformed node must never crash the linter
            emit.add(i, "SHP002", "warning", f"limits could not be evaluated ({type(exc).__name__}: {exc})")
    return NodeVerdicts(placement, emit.findings)


def _custom_domain(emit: _Emitter, i: int, domain: str, target: Target) -> None:
    node = emit.index.nodes[i]
    if domain in ONNX_DOMAINS:
        emit.add(i, "OPS002", "error", f"{domain}.{node.op_type}: TensorRT imports only the default ONNX domain",
                 hint="remove training / ML-domain ops before export", sources=target.parser_sources)
        return
    family = next((f for f, word in (("attention", "Attention"), ("scatter", "Scatter"), ("sparse", "Sparse"),
                                      ("sparse", "SubM")) if word in node.op_type), "")
    qualified = f"{domain}.{node.op_type}"
    if not target.is_dla:
        emit.add(i, "OPS003", "warning", f"{qualified} is a custom op: it needs a TensorRT plugin named "
                 f"'{node.op_type}'", hint="register the plugin library with the engine build",
                 sources=target.parser_sources)
        return
    sources = ("I-HACK107", "H@8.4.1") if "I-HACK107" in target.sources else target.parser_sources
    rule = POLICY_RULES.get(family, "OPS003")
    emit.device(i, rule, f"{qualified} is a custom op (a TensorRT plugin); plugins cannot run on DLA",
                hint="replace it with standard ONNX ops, or keep it outside the DLA graph", sources=sources)


def _place(emit: _Emitter, i: int, entry: OpSupport, target: Target) -> str:
    node = emit.index.nodes[i]
    if entry.status == "unsupported":
        emit.add(i, "OPS002", "error", f"{node.op_type}: {entry.reason}", hint=entry.hint, sources=entry.sources)
        return "gpu"
    if entry.status == "folded":
        emit.device(i, "OPS001", f"{node.op_type} depends on a run-time tensor, so it cannot be folded at build "
                    f"time ({entry.reason or 'constant op'})", hint="make its input static (fixed shapes)",
                    sources=entry.sources)
        return "gpu"
    if entry.status == "passthrough":
        emit.add(i, "OPS005", "warning", f"{node.op_type} does no compute; {entry.reason}", hint=entry.hint,
                 sources=entry.sources)
        return "passthrough"
    if entry.status == "gpu":
        rule = POLICY_RULES.get(entry.family, "OPS001")
        policy = f" (mission policy: no {entry.family} ops on the DLA part)" if entry.family in POLICY_RULES else ""
        emit.device(i, rule, f"{node.op_type} has no DLA implementation: {entry.reason}{policy}",
                    hint=entry.hint, sources=entry.sources)
        # parser-scope limits of GPU ops (e.g. a Scatter reduction the importer drops) still apply
        _limits(emit, i, entry, target, parser_only=True)
        return "gpu"
    on_device = _limits(emit, i, entry, target, parser_only=False)
    if entry.status == "unverified":
        emit.add(i, "OPS004", "warning", f"{node.op_type}: {entry.reason}",
                 hint=entry.hint or "confirm with IBuilderConfig::canRunOnDLA / trtexec --useDLACore",
                 sources=entry.sources)
    if target.is_dla and on_device:
        on_device = _device_limits(emit, i, target)
    return ("dla" if on_device else "gpu") if target.is_dla else "gpu"


class _LimitDetails(TypedDict):
    """The keyword arguments of `_Emitter.add` that a failed limit fills."""

    hint: str
    limit: str
    actual: str
    sources: tuple[str, ...]


def _limits(emit: _Emitter, i: int, entry: OpSupport, target: Target, parser_only: bool) -> bool:
    """Evaluate the op's limits; False when a hard device limit fails (the node leaves the DLA)."""
    if not entry.limits:
        return True
    index, node = emit.index, emit.index.nodes[i]
    facts = node_facts(index, i)
    ok, unknown = True, []
    for limit in entry.limits:
        if parser_only and not limit.parser:
            continue
        outcome = evaluate(limit, index, i, facts)
        if outcome.status == "unknown":
            unknown.append(outcome.message or limit.check)
            continue
        if outcome.status == "pass":
            continue
        hint = limit.hint or entry.hint
        message = f"{node.op_type} {outcome.message}" + (f" ({limit.note})" if limit.note else "")
        kw: _LimitDetails = {"hint": hint, "limit": outcome.limit, "actual": outcome.actual, "sources": limit.sources}
        if limit.soft:
            emit.add(i, limit.rule, "warning", message, **kw)
        elif limit.parser or not target.is_dla:
            emit.add(i, limit.rule, "error", message + ("" if not target.is_dla else " (parser rejects it)"), **kw)
            ok = False
        else:
            emit.device(i, limit.rule, message, **kw)
            ok = False
    if unknown:
        emit.add(i, "SHP002", "warning", f"{node.op_type}: could not check {', '.join(sorted(set(unknown)))} "
                 "(shape or value unknown)", hint="export with static shapes and constant parameters",
                 sources=entry.sources)
    return ok


def _bool_ok(node: Any, name: str) -> bool:
    """BOOL is fine as a comparison's output and as a Cast's input (the compare -> cast pattern)."""
    is_out = name in node.output
    return (node.op_type in COMPARE_OPS and is_out) or (node.op_type == "Cast" and not is_out)


def _device_limits(emit: _Emitter, i: int, target: Target) -> bool:
    """Target-wide DLA limits on the run-time tensors of a node: dtype, batch, dims, static shape."""
    index, node = emit.index, emit.index.nodes[i]
    allowed, max_batch, max_dim = emit.dtypes, emit.max_batch, emit.max_dim
    failed: set[str] = set()

    def fail(rule: str, message: str, **kw: Any) -> None:
        if rule not in failed:  # one finding per rule and node: the first tensor that breaks it
            failed.add(rule)
            emit.device(i, rule, message, **kw)

    for name in index.data_inputs(i) + [t for t in node.output if t]:
        info = index.tensor(name)
        dtype = DTYPE_NAMES.get(info.elem_type, str(info.elem_type))
        if allowed and info.elem_type and dtype not in allowed and not (dtype == "BOOL" and _bool_ok(node, name)):
            names = ", ".join(sorted(allowed))
            fail("LIM112", f"{node.op_type} tensor '{name}' is {dtype}; DLA runs {names} only",
                 limit=f"dtype in {{{names}}}", actual=dtype, hint="keep integer/bool tensor math out of the DLA graph",
                 sources=target.limit_sources("dtypes"))
        shape = info.shape
        if shape is None:
            continue
        dims = known_dims(shape) if info.static else None
        if dims is None:
            fail("SHP001", f"{node.op_type} tensor '{name}' has dynamic shape {fmt(list(shape))}",
                 limit="static shape", actual=fmt(list(shape)), hint="fix every dimension at export time",
                 sources=target.limit_sources("static_shapes"))
            continue
        batch = math.prod(dims[:-3])
        if max_batch and batch > max_batch:
            fail("SHP003", f"{node.op_type} tensor '{name}' has DLA batch {batch}", limit=f"batch <= {max_batch}",
                 actual=str(batch), hint="lower the batch (product of the dims before C, H, W)",
                 sources=target.limit_sources("max_batch"))
        big = [d for d in dims[-3:] if max_dim and d > max_dim]
        if big:
            fail("SHP004", f"{node.op_type} tensor '{name}' has a dimension of {big[0]}",
                 limit=f"non-batch dims <= {max_dim}", actual=fmt(list(shape)), hint="split the map into tiles",
                 sources=target.limit_sources("max_dim"))
    return not failed
