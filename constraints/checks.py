"""Evaluators for the `check` kinds of table limits (see schema.CHECKS for their parameters).

Each evaluator gets the graph index, the node index, the node's facts and the limit, and
returns an Outcome: "pass", "fail" (with the limit as text, the actual value and a message) or
"unknown" (a shape or value needed for the check is not known).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from constraints.facts import resize_scales
from constraints.graph import GraphIndex, known_dims
from constraints.schema import CHECKS
from constraints.targets import Limit


@dataclass(frozen=True)
class Outcome:
    status: Literal["pass", "fail", "unknown"]
    limit: str = ""
    actual: str = ""
    message: str = ""


PASS = Outcome("pass")


def fmt(value: Any) -> str:
    """Short text for a fact value: [3, 3], 4, 0.5, inf, 'nearest'."""
    if isinstance(value, float):
        return "inf" if math.isinf(value) else f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(fmt(v) for v in value) + "]"
    return str(value)


def _unknown(what: str) -> Outcome:
    return Outcome("unknown", message=what)


def evaluate(limit: Limit, index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    """Run one limit; unexpected data (odd attribute types) gives "unknown", never an exception."""
    try:
        return _EVALUATORS[limit.check](limit.params, index, i, facts)
    except (TypeError, ValueError, IndexError, KeyError, ZeroDivisionError, OverflowError) as exc:
        return _unknown(f"{limit.check}: {type(exc).__name__}")


def _range(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    fact, lo, hi = p["fact"], p.get("min"), p.get("max")
    value = facts.get(fact)
    if value is None:
        return _unknown(fact)
    values = value if isinstance(value, list) else [value]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return _unknown(fact)
    bad = [v for v in values if (lo is not None and v < lo) or (hi is not None and v > hi)]
    if not bad:
        return PASS
    if lo is not None and hi is not None:
        limit = f"{fact} in [{fmt(lo)}, {fmt(hi)}]" if lo != hi else f"{fact} == {fmt(lo)}"
    else:
        limit = f"{fact} >= {fmt(lo)}" if lo is not None else f"{fact} <= {fmt(hi)}"
    return Outcome("fail", limit, fmt(value), f"{fact} {fmt(value)} violates {limit}")


def _equal(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    fact, want = p["fact"], p["value"]
    value = facts.get(fact)
    if value is None:
        return _unknown(fact)
    if value == want:
        return PASS
    limit = f"{fact} == {fmt(want)}"
    return Outcome("fail", limit, fmt(value), f"{fact} is {fmt(value)}, needs {fmt(want)}")


def _one_of(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    fact, allowed = p["fact"], p["values"]
    value = facts.get(fact)
    if value is None:
        return _unknown(fact)
    if value in allowed:
        return PASS
    limit = f"{fact} in {{{', '.join(fmt(v) for v in allowed)}}}"
    return Outcome("fail", limit, fmt(value), f"{fact} {fmt(value)} not in {{{', '.join(fmt(v) for v in allowed)}}}")


def _less_than(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    fact, other = p["fact"], p["other"]
    values, bounds = facts.get(fact), facts.get(other)
    if not isinstance(values, list) or not isinstance(bounds, list) or not bounds:
        return _unknown(f"{fact}/{other}")
    bad = [v for j, v in enumerate(values) if v >= bounds[j % len(bounds)]]
    if not bad:
        return PASS
    limit = f"{fact} < {other}"
    return Outcome("fail", limit, f"{fact} {fmt(values)}, {other} {fmt(bounds)}",
                   f"{fact} {fmt(values)} not smaller than {other} {fmt(bounds)}")


def _deconv_window(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    fact, hi, long = p["fact"], p["max"], p["long"]
    value = facts.get(fact)
    if not isinstance(value, list):
        return _unknown(fact)
    if all(1 <= v <= hi for v in value):
        return PASS
    if len(value) == 2 and ((value[0] in long and value[1] == 1) or (value[1] in long and value[0] == 1)):
        return PASS
    limit = f"{fact} in [1, {hi}], or 1xN / Nx1 with N in {fmt(long)}"
    return Outcome("fail", limit, fmt(value), f"{fact} {fmt(value)} violates {limit}")


def _not_square(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    fact, lo, hi = p["fact"], p["min"], p["max"]
    value = facts.get(fact)
    if not isinstance(value, list):
        return _unknown(fact)
    if len(value) == 2 and value[0] == value[1] and lo <= value[0] <= hi:
        limit = f"no square {fact} in [{lo}, {hi}]"
        return Outcome("fail", limit, fmt(value), f"square {fact} {fmt(value)} is disabled on DLA")
    return PASS


def _constant(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    node = index.nodes[i]
    bad = [(k, node.input[k]) for k in p["inputs"] if k < len(node.input) and node.input[k]
           and not index.is_constant(node.input[k])]
    if not bad:
        return PASS
    names = ", ".join(f"input {k} '{name}'" for k, name in bad)
    limit = f"inputs {fmt(p['inputs'])} are build-time constants"
    return Outcome("fail", limit, f"{names} computed at run time", f"{names} is not a build-time constant")


def _rank(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    want, node = p["value"], index.nodes[i]
    if "inputs" in p:  # only these inputs (the data input), not parameter inputs like scales
        picked = [node.input[k] for k in p["inputs"] if k < len(node.input) and node.input[k]]
        data = [t for t in picked if not index.is_constant(t)]
    else:
        data = index.data_inputs(i)
    names = data + [t for t in node.output if t]
    ranks = {name: index.tensor(name).rank for name in names}
    bad = {n: r for n, r in ranks.items() if r is not None and r != want}
    if bad:
        name, rank = next(iter(bad.items()))
        return Outcome("fail", f"rank == {want}", str(rank), f"tensor '{name}' has rank {rank}, needs {want}-D NCHW")
    if any(r is None for r in ranks.values()):
        return _unknown("rank")
    return PASS


def _axis(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    letter = facts.get(p["fact"])
    if letter is None:
        return _unknown("axis")
    if letter in p["allowed"]:
        return PASS
    limit = f"axis in {{{', '.join(p['allowed'])}}}"
    return Outcome("fail", limit, letter, f"works on axis {letter}, allowed: {', '.join(p['allowed'])}")


def _cbuf(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    if facts.get("spatial_dims") != 2:
        return PASS  # only defined for 2-D convolutions; the spatial-dims limit reports the rest
    node = index.nodes[i]
    x = index.tensor(node.input[0]).shape
    w = index.tensor(node.input[1]).shape if len(node.input) > 1 else None
    kernel, dil = facts.get("kernel"), facts.get("dilations")
    if x is None or w is None or len(x) != 4 or len(w) != 4 or not kernel or len(kernel) != 2 or not dil:
        return _unknown("cbuf")
    cin_data, cin_kernel, width = x[1], w[1], x[3]
    if not all(isinstance(v, int) for v in (cin_data, cin_kernel, width)):
        return _unknown("cbuf")
    b = p["bytes"]
    weight_bytes = cin_kernel * kernel[0] * kernel[1] * b
    wt_banks = math.ceil(math.ceil(weight_bytes / 128) * 128 / 32768)
    entries = math.ceil(math.ceil(cin_data * b / 32) * width / 4)
    data_banks = math.ceil(entries * ((kernel[0] - 1) * dil[0] + 1) / 256)
    total = wt_banks + data_banks
    if total <= p["banks"]:
        return PASS
    limit = f"weight banks + data banks <= {p['banks']}"
    return Outcome("fail", limit, f"{wt_banks} + {data_banks} = {total}",
                   f"needs {wt_banks} weight + {data_banks} data CBUF banks (C={cin_data}, W={width}, "
                   f"k={kernel[0]}x{kernel[1]}, {b}-byte elements), more than {p['banks']}")


def _softmax_length(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    node = index.nodes[i]
    shape = known_dims(index.tensor(node.input[0]).shape if node.input else None)
    letter = facts.get("axis")
    if shape is None or letter is None:
        return _unknown("softmax axis length")
    rank = len(shape)
    pos = {"W": rank - 1, "H": rank - 2, "C": rank - 3}.get(letter)
    if pos is None or pos < 1:
        return PASS  # the axis check reports this
    if index.opset < 13:  # softmax over the flattened dims from `axis` on
        length, others = math.prod(shape[pos:]), list(shape[1:pos])
    else:
        length, others = shape[pos], [d for k, d in enumerate(shape) if k not in (0, pos)]
    exact = all(d == 1 for d in others)
    cap = p["exact_max"] if exact else p["approx_max"]
    if length <= cap:
        return PASS
    mode = "exact mode (other dims 1)" if exact else "approximate mode"
    limit = f"axis length <= {cap} in {mode}"
    return Outcome("fail", limit, str(length), f"softmax axis length {length} exceeds {cap} ({mode})")


def _resize_scales(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    scales = resize_scales(index, i)
    if facts.get("has_sizes"):
        return Outcome("fail", "scales given, not sizes", "sizes input", "output sizes are not supported on DLA")
    if scales is None:
        return _unknown("resize scales")
    cap = p["linear_max"] if facts.get("mode") == "linear" else p["nearest_max"]
    limit = f"scales [1, 1, s, s] with integer s in [1, {cap}]"
    ok = len(scales) == 4 and scales[0] == 1 and scales[1] == 1 and all(
        float(s).is_integer() and 1 <= s <= cap for s in scales[2:])
    if ok:
        return PASS
    return Outcome("fail", limit, fmt(scales), f"scales {fmt(scales)} violate {limit}")


def _resize_modes(p: dict[str, Any], index: GraphIndex, i: int, facts: dict[str, Any]) -> Outcome:
    mode, ctm, nearest = facts.get("mode"), facts.get("coordinate_transformation_mode"), facts.get("nearest_mode")
    if ctm == "pytorch_half_pixel":
        out = index.tensor(index.nodes[i].output[0]).shape
        resized = known_dims(out[2:]) if out is not None else None
        if resized is None:
            return _unknown("resize output shape")
        if all(d > 1 for d in resized):
            ctm = "half_pixel"  # identical to half_pixel when every resized length is > 1 (ONNX spec)
    for allowed in p["allowed"]:
        if allowed[0] == mode and allowed[1] == ctm and (allowed[2] is None or allowed[2] == nearest):
            return PASS
    combos = "; ".join("/".join(a for a in combo if a) for combo in p["allowed"])
    actual = "/".join(str(a) for a in (mode, ctm, nearest if mode == "nearest" else None) if a)
    return Outcome("fail", f"mode in {{{combos}}}", actual, f"resize {actual} is not a DLA mode")


_EVALUATORS: dict[str, Callable[[dict[str, Any], GraphIndex, int, dict[str, Any]], Outcome]] = {
    "range": _range, "equal": _equal, "one_of": _one_of, "less_than": _less_than,
    "deconv_window": _deconv_window, "not_square": _not_square, "constant": _constant, "rank": _rank,
    "axis": _axis, "cbuf": _cbuf, "softmax_length": _softmax_length, "resize_scales": _resize_scales,
    "resize_modes": _resize_modes,
}


def _require_evaluators() -> None:
    """Every check kind of the table schema has an evaluator and every evaluator a schema entry.

    A real check, not an `assert`: `python -O` drops asserts, and a table limit of a kind without
    an evaluator would then fail at lint time instead of at import.
    """
    missing, extra = sorted(set(CHECKS) - set(_EVALUATORS)), sorted(set(_EVALUATORS) - set(CHECKS))
    if missing or extra:
        raise RuntimeError(f"constraints.checks: check kinds without an evaluator: {', '.join(missing) or 'none'}; "
                          f"evaluators without a schema entry: {', '.join(extra) or 'none'}")


_require_evaluators()
