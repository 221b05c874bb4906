"""Graph-level rules: structure, opset, static shapes at the boundary, attention, sparse tensors."""

from __future__ import annotations

from constraints.checks import fmt
from constraints.graph import GraphIndex
from constraints.node_rules import module_path
from constraints.report import Finding, Severity
from constraints.targets import Target

# ops allowed between the two MatMuls of an attention block (scaling, masking, casts, reshapes)
_ATTENTION_GLUE = frozenset({"Mul", "Div", "Add", "Sub", "Where", "Cast", "Dropout", "Identity", "Reshape",
                             "Transpose", "Softmax", "Unsqueeze", "Squeeze", "Expand", "Max", "Min", "Clip"})
_ATTENTION_OPS = frozenset({"Attention", "MultiHeadAttention", "GroupQueryAttention", "FlexAttention",
                            "LinearAttention", "PackedAttention", "PackedMultiHeadAttention",
                            "DecoderMaskedMultiHeadAttention", "SparseAttention"})
_SEARCH_DEPTH = 6


def _finding(index: GraphIndex, i: int | None, rule: str, severity: Severity, message: str, **kw: object) -> Finding:
    if i is None:
        return Finding(rule=rule, severity=severity, message=message, **kw)  # type: ignore[arg-type]
    node = index.nodes[i]
    return Finding(rule=rule, severity=severity, message=message, node=index.names[i], op_type=node.op_type,
                   node_index=i, module=module_path(node), **kw)  # type: ignore[arg-type]


def structure_findings(index: GraphIndex, target: Target) -> list[Finding]:
    """MOD003 cycles, MOD004 undefined inputs, MOD006 opset range, MOD010 empty graph."""
    out: list[Finding] = []
    if not index.nodes:
        out.append(_finding(index, None, "MOD010", "error", "the graph has no nodes",
                            hint="export the model again; an empty graph computes nothing"))
    if index.cyclic:
        members = sorted(index.cyclic)
        names = ", ".join(index.names[i] for i in members[:8]) + (" ..." if len(members) > 8 else "")
        out.append(_finding(index, members[0], "MOD003", "error",
                            f"the graph has a cycle through {len(members)} node(s): {names}",
                            hint="ONNX graphs must be acyclic; carry recurrent state as explicit inputs/outputs"))
    for i, tensor in index.undefined:
        out.append(_finding(index, i, "MOD004", "error", f"input '{tensor}' is not produced by any node, "
                            "initializer or graph input", hint="a dangling input: fix the exporter or the edit"))
    opset = index.opset
    sources = target.opset_sources
    if opset == 0:
        out.append(_finding(index, None, "MOD006", "error", "the model imports no default-domain (ai.onnx) opset",
                            limit=f"opset in [{target.opset_min}, {target.opset_max}]", actual="none",
                            sources=sources))
    elif not target.opset_min <= opset <= target.opset_max:
        out.append(_opset_finding(index, target, opset))
    return out


def changed_after(index: GraphIndex, opset: int, ceiling: int) -> list[str]:
    """Default-domain op types of the graph whose definition at `opset` is newer than `ceiling`'s.

    An op is unchanged when its schema at `opset` is the one it already had at `ceiling` (the same
    `since_version`): a parser written for `ceiling` imports such a node by the same rules. Ops with no
    schema at `ceiling` (added later) count as changed; unknown op types are MOD005/OPS002's business.
    """
    import onnx

    changed: set[str] = set()
    for node in index.nodes:
        if node.domain not in ("", "ai.onnx"):
            continue
        try:
            now = onnx.defs.get_schema(node.op_type, opset).since_version
        except onnx.defs.SchemaError:
            continue
        try:
            then = onnx.defs.get_schema(node.op_type, ceiling).since_version
        except onnx.defs.SchemaError:
            then = -1
        if now != then:
            changed.add(node.op_type)
    return sorted(changed)


def _opset_finding(index: GraphIndex, target: Target, opset: int) -> Finding:
    """MOD006 for an opset outside the target's range.

    Below the range, and on a DLA target anywhere outside it: an error. Above the range on a GPU target:
    TensorRT's parser checks only the lower bound and imports each node by the op type, with the rules
    of the newest opset it knows. So it is a warning when no op of the graph changed its definition
    after the target's ceiling, and an error that names the ops that did (their newer attributes, types
    or semantics are not what the parser implements). An opset newer than onnx itself knows cannot be
    compared and stays an error.
    """
    import onnx

    newest = onnx.defs.onnx_opset_version()
    lo, hi = target.opset_min, target.opset_max
    text = f"opset {opset} is outside [{lo}, {hi}] that TensorRT {target.trt_versions} parses"
    kw = dict(limit=f"opset in [{lo}, {hi}]", actual=str(opset), sources=target.opset_sources,
              hint=f"export with opset_version={min(max(opset, lo), hi)}")
    severity: Severity = "error"
    if opset > newest:
        text += f"; it is newer than any ONNX release known here ({newest})"
    elif opset > hi and not target.is_dla:
        changed = changed_after(index, opset, hi)
        if changed:
            names = ", ".join(changed[:8]) + (" ..." if len(changed) > 8 else "")
            text += f"; defined differently after opset {hi}: {names}"
        else:
            severity = "warning"
            text += f"; every op here has the definition it had at opset {hi}, which the parser imports"
    return _finding(index, None, "MOD006", severity, text, **kw)  # type: ignore[arg-type]


def boundary_shape_findings(index: GraphIndex, target: Target) -> list[Finding]:
    """SHP001 for graph inputs and outputs with symbolic or unknown dims (DLA: error; GPU: info)."""
    out: list[Finding] = []
    severity: Severity = "error" if target.is_dla else "info"
    for kind, names in (("input", index.inputs), ("output", index.outputs)):
        for name in names:
            info = index.tensor(name)
            if info.shape is None:
                text, shape = f"graph {kind} '{name}' has no shape", "unknown"
            elif not all(isinstance(d, int) and d >= 0 for d in info.shape):
                shape = fmt(["?" if d is None else d for d in info.shape])
                text = f"graph {kind} '{name}' has dynamic shape {shape}"
            else:
                continue
            hint = ("DLA needs static shapes (min = opt = max): export without dynamic_shapes/dynamic_axes"
                    if target.is_dla else "dynamic dims need an optimization profile at build time")
            out.append(_finding(index, None, "SHP001", severity, text, hint=hint, limit="static shape",
                                actual=shape, sources=target.limit_sources("static_shapes")))
    return out


def attention_findings(index: GraphIndex, target: Target, fallback: bool) -> list[Finding]:
    """POL001 for MatMul -> Softmax -> MatMul between run-time tensors (fused ops: node rules)."""
    if not target.is_dla:
        return []
    severity: Severity = "warning" if fallback else "error"
    out: list[Finding] = []
    for s, node in enumerate(index.nodes):
        if node.op_type != "Softmax" or not node.input:
            continue
        first = _search(index, s, upstream=True)
        second = _search(index, s, upstream=False)
        if first is None or second is None:
            continue
        chain = f"{index.names[first]} -> {index.names[s]} -> {index.names[second]}"
        suffix = " (falls back to GPU)" if fallback else ""
        out.append(_finding(index, s, "POL001", severity,
                            f"attention pattern MatMul -> Softmax -> MatMul between activations: {chain}{suffix}",
                            hint="no attention on the DLA part: keep the block on GPU or replace it with convolutions",
                            limit="no activation x activation MatMul", actual=chain,
                            sources=tuple(t for t in ("I-2318", "SW") if t in target.sources)))
    return out


def _activation_matmul(index: GraphIndex, i: int) -> bool:
    node = index.nodes[i]
    return node.op_type == "MatMul" and len(index.data_inputs(i)) >= 2


def _search(index: GraphIndex, start: int, upstream: bool) -> int | None:
    """Nearest activation x activation MatMul within a few glue ops of the Softmax."""
    frontier, seen = [start], {start}
    for _ in range(_SEARCH_DEPTH):
        nxt: list[int] = []
        for i in frontier:
            node = index.nodes[i]
            if upstream:
                neighbours = [index.producer[t] for t in node.input if t in index.producer]
            else:
                neighbours = [c for t in node.output for c in index.consumers.get(t, [])]
            for n in neighbours:
                if n in seen:
                    continue
                seen.add(n)
                if _activation_matmul(index, n):
                    return n
                if index.nodes[n].op_type in _ATTENTION_GLUE:
                    nxt.append(n)
        frontier = nxt
        if not frontier:
            break
    return None


def sparse_findings(index: GraphIndex, model: object, target: Target, fallback: bool) -> list[Finding]:
    """POL004: sparse initializers and Constant nodes holding sparse values."""
    graph = model.graph  # type: ignore[attr-defined]
    names = [s.values.name or s.indices.name for s in graph.sparse_initializer]
    for i, node in enumerate(index.nodes):
        if node.op_type == "Constant" and any(a.name == "sparse_value" for a in node.attribute):
            names.append(index.names[i])
    if not names:
        return []
    if target.is_dla:
        severity: Severity = "warning" if fallback else "error"
        text = "no sparse tensors on the DLA part (mission policy)"
    else:
        severity, text = "warning", "the TensorRT parser documents no sparse tensor support (Constant sparse_value)"
    listed = ", ".join(names[:8]) + (" ..." if len(names) > 8 else "")
    return [_finding(index, None, "POL004", severity, f"{len(names)} sparse tensor(s): {listed}; {text}",
                     hint="store weights densely (onnx.numpy_helper.from_array)", actual=listed,
                     sources=target.parser_sources)]


def fused_attention(index: GraphIndex) -> list[int]:
    """Indices of fused attention nodes (ai.onnx Attention at opset >= 23, contrib attention ops)."""
    return [i for i, n in enumerate(index.nodes) if n.op_type in _ATTENTION_OPS and n.domain in ("", "ai.onnx")]
