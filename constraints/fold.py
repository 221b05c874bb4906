"""Build-time constant folding: judge the graph TensorRT builds, not the one the exporter wrote.

TensorRT computes at build time every tensor that does not depend on run-time data: the shape and
size of a tensor whose shape is static, and the output of any deterministic node whose inputs are
all such constants. A torch `x.view(n, -1)` exports as `Shape -> Gather -> Unsqueeze -> Concat ->
Reshape`; onnx's shape inference cannot see through that chain (its data propagation stops at ops
like Div), so without folding every layer after the Reshape has an unknown shape. `fold_constants`
does what the builder does, then hands the rules the index of the resulting graph:

- one sweep visits the nodes in topological order. A node folds when it is a default-domain op,
  deterministic (not random, not control flow), not a Q/DQ (TensorRT turns a DequantizeLinear of a
  weight into INT8 weights, not into a float constant; constraints/quant.py reads them) and not an op
  the target's parser cannot import (`keep`: that stays an OPS002 error), and either a Shape/Size
  of a tensor whose shape is static, or a node whose inputs are all constant values;
- a node that folds gets its value, and the nodes after it their types again from onnx's per-node
  shape inference (`onnx.shape_inference.infer_node_outputs`, with the constant inputs as data), so
  a Reshape whose shape just folded has a static output and the next Shape folds in the same sweep;
- sweeps repeat until one changes nothing (at most MAX_PASSES; on an acyclic graph the second sweep
  only confirms the first).

**Evaluator.** Each node runs alone in onnx's reference evaluator (`onnx.reference.ReferenceEvaluator`
on a one-node ModelProto that carries the model's own `opset_import` and `ir_version`: a bare
NodeProto would run at the newest opset, where Unsqueeze-11's `axes` attribute or Clip-6's `min`/`max`
attributes are invalid). It is ONNX's executable specification of every default-domain op at every
opset version, so the values follow the spec (integer Div, Slice clamping, Squeeze axes as an
attribute or an input, at the version the model imports) without a second implementation here; it comes with onnx
(onnxruntime would cost a 0.2-0.9 s import and a session per node, and does its own folding); and
one node at a time lets every node be bounded before it runs. A single node costs well under a
millisecond. Shape and Size are computed here from the static shape: their input is a run-time
tensor that is never materialised.

**Memory bound.** Only tensors of at most SMALL_CONSTANT elements are ever decoded or computed. The
output size is known before a node runs (its static type, or the per-node inference with the inputs
as data); a node with a larger input or output is left in the graph as it is (still a build-time
constant: the rules place it as folded), and so are the constant nodes after it, while the Shape of
its output still folds. Large weights are never read.

**Names.** The judged graph is the original minus the folded nodes (and the Constant nodes that fed
only them); the folded values that remaining nodes read become initializers. The remaining nodes are
the original NodeProtos (names, metadata), and `GraphIndex.origin` maps each to its original index,
so every finding names and numbers the node of the exported graph. A folded node whose output is a
graph output stays (placed as folded).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from constraints.graph import (
    DEFAULT_DOMAINS,
    NON_FOLDABLE,
    SMALL_CONSTANT,
    GraphIndex,
    TensorInfo,
    known_dims,
    merge_info,
    type_info,
)

if TYPE_CHECKING:
    import numpy as np
    from onnx import ModelProto, NodeProto, OperatorSetIdProto, TensorProto, TypeProto

__all__ = ["MAX_PASSES", "NEVER_FOLDED", "FoldResult", "fold_constants"]

MAX_PASSES = 8
# never evaluated: non-deterministic and control-flow ops, and Q/DQ (INT8 weights and scales for TensorRT)
NEVER_FOLDED = NON_FOLDABLE | {"QuantizeLinear", "DequantizeLinear"}
Outcome = Literal["folded", "large", "failed"]


@dataclass(frozen=True)
class FoldResult:
    """The judged graph and what folding did.

    `index` is the GraphIndex of `model` (the judged graph; `model` is the input model itself when
    nothing folded). `folded`, `large` and `failed` are original node indices: nodes folded away, build-
    time constant nodes left because a tensor exceeds SMALL_CONSTANT elements, and build-time constant
    nodes left because they could not be evaluated (an evaluator error, an unknown output size, a value
    that disagrees with the inferred type, or a constant input that is one of these). `passes` counts
    the sweeps, the last one being the one that changed nothing (unless MAX_PASSES stopped them).
    """

    index: GraphIndex
    model: ModelProto
    folded: tuple[int, ...]
    large: tuple[int, ...]
    failed: tuple[int, ...]
    passes: int


def fold_constants(index: GraphIndex, model: ModelProto, keep: Callable[[NodeProto], bool] | None = None,
                   max_passes: int = MAX_PASSES) -> FoldResult:
    """Fold the build-time constant nodes of `model` (indexed by `index`); `model` is never mutated.

    `keep(node)` true leaves a node unevaluated (lint passes the ops the target's parser cannot import).
    """
    folder = _Folder(index, keep, model.ir_version)
    passes = 0
    while passes < max(1, max_passes):
        passes += 1
        if not folder.sweep():
            break
    return folder.result(model, passes)


class _Folder:
    """The state of one folding run: known types, constant values and each node's outcome."""

    def __init__(self, index: GraphIndex, keep: Callable[[NodeProto], bool] | None, ir_version: int) -> None:
        from onnx import helper

        self.index, self.keep, self.ir_version = index, keep, ir_version
        self.types: dict[str, TensorInfo] = dict(index.info)
        self.values: dict[str, np.ndarray] = {}
        self.protos: dict[str, TensorProto] = {}
        self.constant: set[str] = set(index.initializers)  # build-time constants, with or without a value
        self.opaque: dict[str, Outcome] = {}  # constants without a value: too large, or not evaluated
        self.outcome: dict[int, Outcome] = {}
        self.constant_nodes: set[int] = set()
        for i, node in enumerate(index.nodes):
            if node.op_type == "Constant" and node.domain in DEFAULT_DOMAINS:
                self.constant_nodes.add(i)
                self.constant.update(t for t in node.output if t)
        self.opsets = {domain or "": version for domain, version in index.opsets.items()}
        self.opset_ids: list[OperatorSetIdProto] = [helper.make_opsetid(d, v) for d, v in self.opsets.items()]

    # -- values -------------------------------------------------------------------------------------------

    def value(self, name: str) -> np.ndarray | None:
        """The value of a small constant; None (and `opaque` says why) when it has none."""
        if name in self.values:
            return self.values[name]
        if name in self.opaque:
            return None
        value = self.index.value(name)  # initializers and Constant outputs, decoded only when small
        if value is None:
            self.opaque[name] = "large"  # over the bound, external or undecodable: never materialised
            return None
        self.values[name] = value
        return value

    def proto(self, name: str) -> TensorProto | None:
        """`name`'s value as a TensorProto (shape inference reads shape inputs from it), or None."""
        if name in self.protos:
            return self.protos[name]
        value = self.value(name) if name in self.constant else None
        if value is None:
            return None
        from onnx import numpy_helper

        held = self.index.initializers.get(name) or self.index.constant_protos.get(name)
        try:
            proto = held if held is not None else numpy_helper.from_array(value, name)
        except Exception:
            return None
        self.protos[name] = proto
        return proto

    # -- one sweep ----------------------------------------------------------------------------------------

    def sweep(self) -> bool:
        """Visit every node once in topological order; True when something changed."""
        changed = False
        dirty: set[str] = set()  # tensors whose value or type this sweep found
        for i in self.index.order:
            if i in self.outcome or i in self.constant_nodes:
                continue
            node = self.index.nodes[i]
            outputs = [t for t in node.output if t]
            outcome = self.fold(i) if self.candidate(node) else None
            if outcome is not None:
                self.outcome[i] = outcome
                self.constant.update(outputs)
                changed = True
                if outcome == "folded":
                    dirty.update(outputs)
                    continue
                for t in outputs:
                    self.opaque[t] = outcome
            if dirty.intersection(node.input) and self.refresh(i):
                dirty.update(outputs)
                changed = True
        return changed

    def candidate(self, node: NodeProto) -> bool:
        """A deterministic default-domain op that TensorRT folds when its inputs are constant."""
        if node.domain not in DEFAULT_DOMAINS or node.op_type in NEVER_FOLDED:
            return False
        if any(a.HasField("g") or len(a.graphs) for a in node.attribute):
            return False
        return not (self.keep is not None and self.keep(node))

    def fold(self, i: int) -> Outcome | None:
        """Evaluate node `i` when its inputs allow it; None when they are not (yet) constant."""
        node = self.index.nodes[i]
        inputs = [t for t in node.input if t]
        if not inputs:
            return None  # only Constant makes a value from nothing; the others are random or invalid
        if node.op_type in ("Shape", "Size"):
            info = self.types.get(inputs[0])
            dims = known_dims(info.shape) if info is not None and info.static else None
            return None if dims is None else self.accept(i, [_shape_value(node, dims)], None)
        if not all(t in self.constant for t in inputs):
            return None
        feeds: dict[str, Any] = {}
        for t in inputs:
            value = self.value(t)
            if value is None:
                return self.opaque.get(t, "failed")
            feeds[t] = value
        expected = self.expected(i)
        if expected is None:
            return "failed"
        if any(_count(info) > SMALL_CONSTANT for info in expected.values()):
            return "large"
        results = _evaluate(node, feeds, self.opset_ids, self.ir_version)
        return "failed" if results is None else self.accept(i, results, expected)

    def expected(self, i: int) -> dict[str, TensorInfo] | None:
        """The static types of node `i`'s outputs (known, or inferred with its inputs as data), or None."""
        outputs = [t for t in self.index.nodes[i].output if t]
        known = {t: self.types.get(t) for t in outputs}
        if all(info is not None and info.static and info.elem_type for info in known.values()):
            return {t: info for t, info in known.items() if info is not None}
        inferred = self.infer(i)
        if inferred is None:
            return None
        merged: dict[str, TensorInfo] = {}
        for t in outputs:
            old, new = known[t], inferred.get(t)
            info = new if old is None else (old if new is None else merge_info(old, new))
            if info is None or not info.static or not info.elem_type:
                return None
            merged[t] = info
        return merged

    def refresh(self, i: int) -> bool:
        """Re-infer the non-static output types of node `i` from its (now better known) inputs."""
        outputs = [t for t in self.index.nodes[i].output if t]
        if all((info := self.types.get(t)) is not None and info.static for t in outputs):
            return False
        inferred = self.infer(i)
        if not inferred:
            return False
        improved = False
        for t in outputs:
            new = inferred.get(t)
            if new is None:
                continue
            old = self.types.get(t)
            better = new if old is None else merge_info(old, new)
            if better != old:
                self.types[t] = better
                improved = True
        return improved

    def infer(self, i: int) -> dict[str, TensorInfo] | None:
        """onnx's shape inference of node `i` alone, the small constant inputs given as data."""
        import onnx

        node = self.index.nodes[i]
        domain = "" if node.domain in DEFAULT_DOMAINS else node.domain
        try:
            schema = onnx.defs.get_schema(node.op_type, self.opsets.get(domain, 0), domain)
        except Exception:
            return None
        inputs = [t for t in node.input if t]
        types: dict[str, TypeProto] = {}
        for t in inputs:
            info = self.types.get(t)
            if info is None or not info.elem_type:
                return None
            types[t] = _type_proto(info)
        data = {t: p for t in inputs if (p := self.proto(t)) is not None}
        try:
            out = onnx.shape_inference.infer_node_outputs(schema, _in_default_domain(node), types, data,
                                                          opset_imports=self.opset_ids)
        except Exception:
            return None
        return {name: info for name, tp in out.items() if (info := type_info(tp)) is not None}

    def accept(self, i: int, results: list[Any], expected: Mapping[str, TensorInfo] | None) -> Outcome:
        """Record node `i`'s evaluated outputs, after checking them against their expected types."""
        import numpy as np
        from onnx import helper

        node = self.index.nodes[i]
        named = list(node.output)
        if len(results) < sum(1 for t in named if t):
            return "failed"
        staged: dict[str, tuple[np.ndarray, int]] = {}
        for name, result in zip(named, results, strict=False):
            if not name:
                continue
            array = np.asarray(result)
            if array.size > SMALL_CONSTANT:
                return "large"
            try:
                elem = int(helper.np_dtype_to_tensor_dtype(array.dtype))
            except Exception:
                return "failed"
            want = expected.get(name) if expected is not None else self.types.get(name)
            if want is not None and want.static and want.shape is not None and (
                    tuple(want.shape) != array.shape or (want.elem_type and want.elem_type != elem)):
                return "failed"  # the evaluator and the inferred type disagree: leave the node as it is
            staged[name] = (array, elem)
        for name, (array, elem) in staged.items():
            self.values[name] = array
            self.types[name] = TensorInfo(elem, tuple(int(d) for d in array.shape))
        return "folded"

    # -- the judged graph ---------------------------------------------------------------------------------

    def result(self, model: ModelProto, passes: int) -> FoldResult:
        index = self.index
        graph_outputs = set(index.outputs)
        implicit = _subgraph_reads(index.nodes)  # outer tensors that If/Loop/Scan bodies read
        folded = {i for i, o in self.outcome.items() if o == "folded"}
        removed = {i for i in folded if not graph_outputs.intersection(index.nodes[i].output)}
        for i in sorted(self.constant_nodes):  # a Constant that fed only folded nodes goes with them
            node = index.nodes[i]
            outputs = [t for t in node.output if t]
            sparse = any(a.name == "sparse_value" for a in node.attribute)  # POL004 reads these nodes
            if not sparse and not (graph_outputs | implicit).intersection(outputs) and all(
                    c in removed for t in outputs for c in index.consumers.get(t, [])):
                removed.add(i)
        large = tuple(sorted(i for i, o in self.outcome.items() if o == "large"))
        failed = tuple(sorted(i for i, o in self.outcome.items() if o == "failed"))
        if not removed:
            judged_index = index if not folded else GraphIndex.build(model, types=self.types)
            return FoldResult(judged_index, model, (), large, failed, passes)
        judged = self.judged_model(model, removed, implicit)
        kept = [i for i in range(len(index.nodes)) if i not in removed]
        judged_index = GraphIndex.build(judged, types=self.types, origin=kept)
        return FoldResult(judged_index, judged, tuple(sorted(removed)), large, failed, passes)

    def judged_model(self, model: ModelProto, removed: set[int], implicit: set[str]) -> ModelProto:
        """A copy of `model` without the `removed` nodes; the values the others read (as inputs, or in
        the bodies of If/Loop/Scan: `implicit`) become initializers."""
        from onnx import ModelProto, helper, numpy_helper

        index = self.index
        judged = ModelProto()
        judged.CopyFrom(model)
        del judged.graph.node[:]
        judged.graph.node.extend(node for i, node in enumerate(index.nodes) if i not in removed)
        have = set(index.initializers)
        added = []
        read = [t for i, node in enumerate(index.nodes) if i not in removed for t in node.input] + sorted(implicit)
        for t in read:
            if t and t not in have and index.producer.get(t) in removed:
                have.add(t)
                added.append(numpy_helper.from_array(self.values[t], t))
        judged.graph.initializer.extend(added)
        if judged.ir_version < 4:  # initializers must also be graph inputs before IR version 4
            judged.graph.input.extend(helper.make_tensor_value_info(t.name, t.data_type, list(t.dims)) for t in added)
        return judged


def _subgraph_reads(nodes: list[NodeProto], depth: int = 0) -> set[str]:
    """Every tensor name the subgraphs of these nodes read (an outer-scope name among them)."""
    reads: set[str] = set()
    if depth > 64:
        return reads
    for node in nodes:
        for attr in node.attribute:
            for body in ([attr.g] if attr.HasField("g") else []) + list(attr.graphs):
                reads.update(t for n in body.node for t in n.input if t)
                reads |= _subgraph_reads(list(body.node), depth + 1)
    return reads


def _shape_value(node: NodeProto, shape: tuple[int, ...]) -> np.ndarray:
    """Shape (with opset 15's start/end, clamped like the spec) or Size of a tensor of static `shape`."""
    import math

    import numpy as np

    if node.op_type == "Size":
        return np.array(math.prod(shape), dtype=np.int64)
    rank = len(shape)
    attrs = {a.name: int(a.i) for a in node.attribute if a.name in ("start", "end")}
    start, end = attrs.get("start", 0), attrs.get("end", rank)
    start, end = (min(max(k + rank if k < 0 else k, 0), rank) for k in (start, end))
    return np.array(shape[start:end], dtype=np.int64)


def _count(info: TensorInfo) -> int:
    """Elements of a tensor of static type; over the bound when the shape is not static."""
    import math

    dims = known_dims(info.shape) if info.static else None
    return SMALL_CONSTANT + 1 if dims is None else math.prod(dims)


def _type_proto(info: TensorInfo) -> TypeProto:
    from onnx import helper

    return helper.make_tensor_type_proto(info.elem_type, None if info.shape is None else list(info.shape))


def _in_default_domain(node: NodeProto) -> NodeProto:
    """`node` itself, or a copy with domain '' when it spells the default domain 'ai.onnx'."""
    if not node.domain:
        return node
    from onnx import NodeProto

    copy = NodeProto()
    copy.CopyFrom(node)
    copy.domain = ""
    return copy


def _evaluate(node: NodeProto, feeds: dict[str, Any], opset_ids: list[OperatorSetIdProto],
              ir_version: int) -> list[Any] | None:
    """Run one node in onnx's reference evaluator, inside a one-node model at the model's opsets and IR
    version (so each op runs at the version the model imports); None when it cannot."""
    import numpy as np
    from onnx import ValueInfoProto, helper
    from onnx.reference import ReferenceEvaluator

    try:
        graph = helper.make_graph([_in_default_domain(node)], "fold", [ValueInfoProto(name=t) for t in feeds],
                                  [ValueInfoProto(name=t) for t in node.output if t])
        model = helper.make_model(graph, opset_imports=opset_ids)
        model.ir_version = ir_version
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            return list(ReferenceEvaluator(model).run(None, feeds))
    except Exception:  # an op the evaluator lacks, or invalid attributes: the node stays as it is
        return None
