"""Node facts: the values that table limits check (kernel, strides, pads, axis, ...).

`node_facts(index, i)` reads a node's attributes, the shapes of its tensors and the values of
small constants, and returns a dict keyed by the names in FACT_NAMES: for each op exactly the
names `facts_for(op_type)` gives, which the table loader checks every limit against. A fact is
None when it cannot be known (unknown shape, non-constant input); checks then report "unchecked".
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from constraints.graph import known_dims

if TYPE_CHECKING:
    from onnx import NodeProto

    from constraints.graph import GraphIndex

CONV_OPS = ("Conv", "ConvTranspose")
POOL_OPS = ("MaxPool", "AveragePool", "LpPool")
AXIS_OPS = ("Concat", "Softmax", "LogSoftmax", "Split", "Hardmax")
ELEMENTWISE_OPS = ("Add", "Sub", "Mul", "Div", "Max", "Min", "Sum", "Pow", "Mean", "PRelu")
SHUFFLE_OPS = ("Reshape", "Transpose", "Flatten", "Squeeze", "Unsqueeze")
COMPARE_OPS = ("Equal", "Greater", "Less")
SCATTER_OPS = ("ScatterND", "ScatterElements", "Scatter")
RESIZE_OPS = ("Resize", "Upsample")

# fact name -> the kind of its value: "int", "ints" (a list of ints), "number", "bool", "str", "axis" (N/C/H/W)
FACT_KINDS: dict[str, str] = {
    "n_inputs": "int", "n_outputs": "int",
    "spatial_dims": "int", "kernel": "ints", "strides": "ints", "pads": "ints", "dilations": "ints",
    "group": "int", "out_channels": "int", "in_channels": "int", "output_padding": "ints",
    "axis": "axis", "steps": "ints", "slices_batch": "bool", "clip_max": "number", "size": "int",
    "activation_broadcast": "bool", "out_rank": "int", "keeps_batch": "bool", "output_cast": "bool",
    "after_compare": "bool", "reduction": "str", "mode": "str", "coordinate_transformation_mode": "str",
    "nearest_mode": "str", "has_sizes": "bool", "training_mode": "int",
}
FACT_NAMES = frozenset(FACT_KINDS)
COMMON_FACTS = ("n_inputs", "n_outputs")
# op types -> the facts `node_facts` defines for them (besides COMMON_FACTS, defined for every op)
_FAMILY_FACTS: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = (
    (CONV_OPS, ("spatial_dims", "kernel", "group", "strides", "dilations", "output_padding", "pads",
                "out_channels", "in_channels")),
    (POOL_OPS, ("spatial_dims", "kernel", "strides", "dilations", "pads")),
    (AXIS_OPS, ("axis",)),
    (("Slice",), ("steps", "slices_batch")),
    (("Clip",), ("clip_max",)),
    (("LRN",), ("size",)),
    (ELEMENTWISE_OPS, ("activation_broadcast",)),
    (SHUFFLE_OPS, ("out_rank", "keeps_batch")),
    (COMPARE_OPS, ("output_cast",)),
    (("Cast",), ("after_compare",)),
    (SCATTER_OPS, ("reduction",)),
    (RESIZE_OPS, ("mode", "coordinate_transformation_mode", "nearest_mode", "has_sizes")),
    (("BatchNormalization",), ("training_mode",)),
)
_OP_FACTS = {op: frozenset(COMMON_FACTS + names) for ops, names in _FAMILY_FACTS for op in ops}


def facts_for(op_type: str) -> frozenset[str]:
    """The fact names `node_facts` defines for a node of `op_type` (what a table limit may check)."""
    return _OP_FACTS.get(op_type, frozenset(COMMON_FACTS))


def attributes(node: NodeProto) -> dict[str, Any]:
    """Attribute name -> python value (bytes decoded); malformed attributes are skipped."""
    from onnx import helper

    out: dict[str, Any] = {}
    for attr in node.attribute:
        try:
            value = helper.get_attribute_value(attr)
        except Exception:
            continue
        if isinstance(value, bytes):
            value = value.decode("utf-8", "replace")
        out[attr.name] = value
    return out


def axis_letter(axis: Any, rank: int | None) -> str | None:
    """NCHW letter of `axis` counted from the end (W, H, C, then N for every leading axis)."""
    if rank is None or not isinstance(axis, int) or rank <= 0:
        return None
    pos = axis + rank if axis < 0 else axis
    if not 0 <= pos < rank:
        return None
    from_end = rank - pos
    return {1: "W", 2: "H", 3: "C"}.get(from_end, "N")


def node_facts(index: GraphIndex, i: int) -> dict[str, Any]:
    """All facts of node `i` that its op family defines."""
    node = index.nodes[i]
    attrs = attributes(node)
    facts: dict[str, Any] = {
        "n_inputs": sum(1 for t in node.input if t),
        "n_outputs": sum(1 for t in node.output if t),
    }
    op = node.op_type
    if op in CONV_OPS:
        facts.update(_conv_facts(index, node, attrs))
    elif op in POOL_OPS:
        facts.update(_pool_facts(index, node, attrs))
    elif op in AXIS_OPS:
        default = 0 if op == "Split" else (1 if index.opset < 13 and op != "Concat" else -1)
        facts["axis"] = axis_letter(attrs.get("axis", default), _rank_of(index, node))
    elif op == "Slice":
        facts.update(_slice_facts(index, node, attrs))
    elif op == "Clip":
        facts["clip_max"] = _clip_max(index, node, attrs)
    elif op == "LRN":
        facts["size"] = attrs.get("size")
    elif op in ELEMENTWISE_OPS:
        shapes = [index.tensor(t).shape for t in index.data_inputs(i)]
        facts["activation_broadcast"] = None if None in shapes else len(set(shapes)) > 1
    elif op in SHUFFLE_OPS:
        facts.update(_shuffle_facts(index, node, attrs))
    elif op in COMPARE_OPS:
        users = index.consumers.get(node.output[0], []) if node.output else []
        facts["output_cast"] = bool(users) and all(index.nodes[u].op_type == "Cast" for u in users)
    elif op == "Cast":
        src = index.producer.get(node.input[0]) if node.input else None
        facts["after_compare"] = src is not None and index.nodes[src].op_type in COMPARE_OPS
    elif op in SCATTER_OPS:
        facts["reduction"] = attrs.get("reduction", "none")
    elif op in RESIZE_OPS:
        facts.update(_resize_facts(index, node, attrs))
    elif op == "BatchNormalization":
        facts["training_mode"] = attrs.get("training_mode", 0)
    return facts


def _rank_of(index: GraphIndex, node: NodeProto) -> int | None:
    for name in list(node.input[:1]) + list(node.output[:1]):
        rank = index.tensor(name).rank if name else None
        if rank is not None:
            return rank
    return None


def _ints(value: Any) -> list[int] | None:
    if isinstance(value, (list, tuple)) and all(isinstance(v, int) for v in value):
        return list(value)
    return None


def _conv_facts(index: GraphIndex, node: NodeProto, attrs: dict[str, Any]) -> dict[str, Any]:
    transpose = node.op_type == "ConvTranspose"
    x = index.tensor(node.input[0]).shape if node.input else None
    w = index.tensor(node.input[1]).shape if len(node.input) > 1 else None
    kernel = _ints(attrs.get("kernel_shape"))
    w_kernel = known_dims(w[2:]) if w is not None and len(w) > 2 else None
    if kernel is None and w_kernel is not None:
        kernel = list(w_kernel)
    if kernel is not None:
        sd: int | None = len(kernel)
    elif w is not None:
        sd = len(w) - 2
    elif x is not None:
        sd = len(x) - 2
    else:
        sd = None
    group = attrs.get("group", 1)
    facts: dict[str, Any] = {"spatial_dims": sd, "kernel": kernel, "group": group}
    n = sd or 0
    facts["strides"] = _ints(attrs.get("strides")) or [1] * n
    facts["dilations"] = _ints(attrs.get("dilations")) or [1] * n
    facts["output_padding"] = _ints(attrs.get("output_padding")) or [0] * n
    facts["pads"] = _explicit_pads(node, attrs, x, kernel, facts["strides"], facts["dilations"], n)
    if w is not None and len(w) >= 2 and isinstance(w[0], int) and isinstance(w[1], int):
        g = group if isinstance(group, int) else 1
        facts["out_channels"] = w[1] * g if transpose else w[0]
        facts["in_channels"] = w[0] if transpose else w[1] * g
    else:
        facts["out_channels"] = facts["in_channels"] = None
    if x is not None and len(x) > 1 and isinstance(x[1], int):
        facts["in_channels"] = x[1]
    return facts


def _explicit_pads(node: NodeProto, attrs: dict[str, Any], x: Any, kernel: list[int] | None,
                   strides: list[int], dilations: list[int], n: int) -> list[int] | None:
    """Begin/end pads per spatial axis; SAME_* auto_pad computed from the input shape."""
    auto_pad = attrs.get("auto_pad", "NOTSET")
    if auto_pad in ("NOTSET", ""):
        pads = _ints(attrs.get("pads"))
        if pads is None and node.op_type == "ConvTranspose" and attrs.get("output_shape"):
            return None
        return pads or [0] * (2 * n)
    if auto_pad == "VALID":
        return [0] * (2 * n)
    if kernel is None or x is None or len(x) != n + 2 or not all(isinstance(d, int) for d in x[2:]):
        return None
    begin, end = [], []
    for axis in range(n):
        size, k, s, d = x[axis + 2], kernel[axis], strides[axis], dilations[axis]
        extent = (k - 1) * d + 1
        if node.op_type == "ConvTranspose":
            total = max(extent - s, 0)
        else:
            total = max((math.ceil(size / s) - 1) * s + extent - size, 0)
        small = total // 2
        big = total - small
        begin.append(big if auto_pad == "SAME_LOWER" else small)
        end.append(small if auto_pad == "SAME_LOWER" else big)
    return begin + end


def _pool_facts(index: GraphIndex, node: NodeProto, attrs: dict[str, Any]) -> dict[str, Any]:
    x = index.tensor(node.input[0]).shape if node.input else None
    kernel = _ints(attrs.get("kernel_shape"))
    sd = len(kernel) if kernel is not None else (len(x) - 2 if x is not None else None)
    n = sd or 0
    strides = _ints(attrs.get("strides")) or [1] * n
    dilations = _ints(attrs.get("dilations")) or [1] * n
    return {
        "spatial_dims": sd, "kernel": kernel, "strides": strides, "dilations": dilations,
        "pads": _explicit_pads(node, attrs, x, kernel, strides, dilations, n),
    }


def _slice_facts(index: GraphIndex, node: NodeProto, attrs: dict[str, Any]) -> dict[str, Any]:
    x = index.tensor(node.input[0]).shape if node.input else None
    if index.opset < 10:
        starts, ends, axes, steps = attrs.get("starts"), attrs.get("ends"), attrs.get("axes"), None
        steps = [1] * len(starts) if isinstance(starts, list) else None
    else:
        vals = [_input_value(index, node, k) for k in (1, 2, 3, 4)]
        starts, ends, axes, steps = vals
        if steps is _ABSENT:
            steps = [1] * len(starts) if isinstance(starts, list) else None
        if axes is _ABSENT:
            axes = list(range(len(starts))) if isinstance(starts, list) else None
    facts: dict[str, Any] = {"steps": steps if isinstance(steps, list) else None, "slices_batch": None}
    if isinstance(axes, list) and isinstance(starts, list) and isinstance(ends, list) and x is not None:
        rank = len(x)
        batch = False
        for axis, start, end in zip(axes, starts, ends, strict=False):
            if (axis + rank if axis < 0 else axis) == 0:
                whole = start == 0 and isinstance(x[0], int) and end >= x[0]
                batch = batch or not whole
        facts["slices_batch"] = batch
    return facts


_ABSENT = object()


def _input_value(index: GraphIndex, node: NodeProto, k: int) -> Any:
    """Value of optional input k as a python list/scalar; _ABSENT if not given, None if unknown."""
    if len(node.input) <= k or not node.input[k]:
        return _ABSENT
    value = index.value(node.input[k])
    return None if value is None else value.tolist()


def _clip_max(index: GraphIndex, node: NodeProto, attrs: dict[str, Any]) -> float | None:
    if index.opset < 11:
        return float(attrs.get("max", math.inf))
    value = _input_value(index, node, 2)
    if value is _ABSENT:
        return math.inf
    if isinstance(value, list) and len(value) == 1:
        value = value[0]
    if value is None or isinstance(value, list):
        return None
    return float(value)


def _shuffle_facts(index: GraphIndex, node: NodeProto, attrs: dict[str, Any]) -> dict[str, Any]:
    x = index.tensor(node.input[0]).shape if node.input else None
    y = index.tensor(node.output[0]).shape if node.output else None
    facts: dict[str, Any] = {"out_rank": None if y is None else len(y), "keeps_batch": None}
    if node.op_type == "Transpose":
        perm = _ints(attrs.get("perm"))
        if perm is None and x is not None:
            perm = list(reversed(range(len(x))))
        facts["keeps_batch"] = None if not perm else perm[0] == 0
    elif x and y and isinstance(x[0], int) and isinstance(y[0], int):
        facts["keeps_batch"] = x[0] == y[0]
    return facts


def _resize_facts(index: GraphIndex, node: NodeProto, attrs: dict[str, Any]) -> dict[str, Any]:
    if node.op_type == "Upsample" or index.opset < 11:
        ctm, nearest = "asymmetric", "floor"
    else:
        ctm = attrs.get("coordinate_transformation_mode", "half_pixel")
        nearest = attrs.get("nearest_mode", "round_prefer_floor")
    has_sizes = node.op_type == "Resize" and index.opset >= 11 and len(node.input) > 3 and bool(node.input[3])
    return {"mode": attrs.get("mode", "nearest"), "coordinate_transformation_mode": ctm,
            "nearest_mode": nearest, "has_sizes": has_sizes}


def resize_scales(index: GraphIndex, i: int) -> list[float] | None:
    """Full-rank scales of a Resize/Upsample node, or None when they are not known constants."""
    node = index.nodes[i]
    x = index.tensor(node.input[0]).shape if node.input else None
    if node.op_type == "Upsample" and index.opset < 9:
        value: Any = attributes(node).get("scales")
    else:
        k = 1 if (node.op_type == "Upsample" or index.opset < 11) else 2
        if len(node.input) <= k or not node.input[k]:
            return None
        raw = index.value(node.input[k])
        value = None if raw is None else raw.tolist()
    if not isinstance(value, list) or not value:
        return None
    axes = _ints(attributes(node).get("axes"))
    if axes is not None and x is not None and len(axes) == len(value):
        full = [1.0] * len(x)
        for axis, s in zip(axes, value, strict=True):
            full[axis + len(x) if axis < 0 else axis] = float(s)
        return full
    return [float(v) for v in value]
