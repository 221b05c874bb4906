"""The schema of a support table's limits: check kinds, their parameters and the facts they read.

`limit_problems` validates one limit of one op against it. Everything a limit names is checked
when the table loads: the check kind, its parameters and their types, the facts (known names,
defined for that op, of a kind the check can compare), the rule id, the severity and the scope.
A typo therefore makes the table fail to load (with the close match), never a weaker gate: a
misspelt fact would otherwise be "unknown" at lint time, a warning instead of an error.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeGuard

from constraints.catalog import RULES
from constraints.facts import FACT_KINDS, FACT_NAMES, facts_for
from registry.errors import suggest

AXES = ("N", "C", "H", "W")
SEVERITIES = ("error", "warning")
SCOPES = ("device", "parser")
META_KEYS = ("rule", "check", "sources", "hint", "severity", "scope", "note")
_NUMERIC = ("int", "ints", "number")
_ANY_KIND = tuple(sorted(set(FACT_KINDS.values())))

# Default-domain ONNX op types (every opset up to opset 29 of ONNX 1.24) and the experimental ops of early ONNX
# that the TensorRT parser still imports; a table may name no other op type.
_OP_TYPES_TEXT = """
    Abs Acos Acosh Add AffineGrid And ArgMax ArgMin Asin Asinh Atan Atanh Attention AveragePool
    BatchNormalization Bernoulli BitCast BitShift BitwiseAnd BitwiseNot BitwiseOr BitwiseXor
    BlackmanWindow Cast CastLike CausalConvWithState Ceil Celu CenterCropPad Clip Col2Im Compress Concat
    ConcatFromSequence Constant ConstantOfShape Conv ConvInteger ConvTranspose Cos Cosh CumProd CumSum
    DFT DeformConv DepthToSpace DequantizeLinear DequantizePacked Det Div Dropout DynamicQuantizeLinear
    Einsum Elu Equal Erf Exp Expand Expm1 EyeLike Flatten Floor GRU Gather GatherElements GatherND GeGLU
    Gelu Gemm GlobalAveragePool GlobalLpPool GlobalMaxPool Greater GreaterOrEqual GridSample
    GroupNormalization GroupedMatMul HammingWindow HannWindow HardSigmoid HardSwish Hardmax Identity If
    ImageDecoder InstanceNormalization IsInf IsNaN LRN LSTM LayerNormalization LeakyRelu Less
    LessOrEqual LinearAttention Log Log1p LogCumSumExp LogSoftmax Loop LpNormalization LpPool MatMul
    MatMulInteger Max MaxPool MaxRoiPool MaxUnpool Mean MeanVarianceNormalization MelWeightMatrix Min
    Mish Mod Mul Multinomial Neg NegativeLogLikelihoodLoss NonMaxSuppression NonZero Not OneHot Optional
    OptionalGetElement OptionalHasElement Or PRelu Pack Pad Pow QLinearConv QLinearMatMul QuantizeLinear
    RMSNormalization RNN RandomNormal RandomNormalLike RandomUniform RandomUniformLike Range Reciprocal
    ReduceL1 ReduceL2 ReduceLogSum ReduceLogSumExp ReduceMax ReduceMean ReduceMin ReduceProd ReduceSum
    ReduceSumSquare RegexFullMatch Relu Reshape Resize ReverseSequence RoiAlign RotaryEmbedding Round
    STFT Scan Scatter ScatterElements ScatterND Selu SequenceAt SequenceConstruct SequenceEmpty
    SequenceErase SequenceInsert SequenceLength SequenceMap Shape Shrink Sigmoid Sign Sin Sinh Size
    Slice Softmax SoftmaxCrossEntropyLoss Softplus Softsign SpaceToDepth Split SplitToSequence Sqrt
    Squeeze StringConcat StringNormalizer StringSplit Sub Sum SwiGLU Swish Tan Tanh TensorScatter
    TfIdfVectorizer ThresholdedRelu Tile TopK Transpose Trilu Unique Unpack Unsqueeze Upsample Where Xor
    ATen Affine ConstantFill Crop DynamicSlice GRUUnit GivenTensorFill ImageScaler ParametricSoftplus Scale
    ScaledTanh
"""
ONNX_OP_TYPES = frozenset(_OP_TYPES_TEXT.split())


@dataclass(frozen=True)
class CheckSpec:
    """One check kind: parameter -> value kind, the fact kinds it compares, the facts it reads itself."""

    required: dict[str, str]
    optional: dict[str, str] = field(default_factory=dict)
    fact_kinds: tuple[str, ...] = ()  # kinds the facts named by "fact" / "other" may have
    reads: tuple[str, ...] = ()  # facts the evaluator reads without a parameter naming them

    @property
    def keys(self) -> frozenset[str]:
        return frozenset(META_KEYS) | frozenset(self.required) | frozenset(self.optional)


# check kind -> its schema (the evaluators live in constraints/checks.py; their sets must agree)
CHECKS: dict[str, CheckSpec] = {
    "range": CheckSpec({"fact": "fact"}, {"min": "number", "max": "number"}, fact_kinds=_NUMERIC),
    "equal": CheckSpec({"fact": "fact", "value": "like_fact"}, fact_kinds=_ANY_KIND),
    "one_of": CheckSpec({"fact": "fact", "values": "like_fact_list"}, fact_kinds=_ANY_KIND),
    "less_than": CheckSpec({"fact": "fact", "other": "fact"}, fact_kinds=("ints",)),
    "deconv_window": CheckSpec({"fact": "fact", "max": "positive", "long": "positives"}, fact_kinds=("ints",)),
    "not_square": CheckSpec({"fact": "fact", "min": "positive", "max": "positive"}, fact_kinds=("ints",)),
    "constant": CheckSpec({"inputs": "indices"}),
    "rank": CheckSpec({"value": "positive"}, {"inputs": "indices"}),
    "axis": CheckSpec({"fact": "fact", "allowed": "axes"}, fact_kinds=("axis",)),
    "cbuf": CheckSpec({"banks": "positive", "bytes": "positive"}, reads=("spatial_dims", "kernel", "dilations")),
    "softmax_length": CheckSpec({"approx_max": "positive", "exact_max": "positive"}, reads=("axis",)),
    "resize_scales": CheckSpec({"nearest_max": "number", "linear_max": "number"}, reads=("has_sizes", "mode")),
    "resize_modes": CheckSpec({"allowed": "resize_combos"},
                              reads=("mode", "coordinate_transformation_mode", "nearest_mode")),
}


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> TypeGuard[float]:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _non_empty_list(v: Any, item: Callable[[Any], bool]) -> bool:
    return isinstance(v, list) and bool(v) and all(item(x) for x in v)


_VALUE_KINDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "int": (_is_int, "an integer"),
    "number": (_is_number, "a number"),
    "positive": (lambda v: _is_int(v) and v > 0, "a positive integer"),
    "ints": (lambda v: _non_empty_list(v, _is_int), "a non-empty list of integers"),
    "positives": (lambda v: _non_empty_list(v, lambda x: _is_int(x) and x > 0),
                  "a non-empty list of positive integers"),
    "indices": (lambda v: _non_empty_list(v, lambda x: _is_int(x) and x >= 0), "a non-empty list of input indices"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "str": (lambda v: isinstance(v, str) and bool(v), "a non-empty string"),
    "axis": (lambda v: v in AXES, f"one of {', '.join(AXES)}"),
    "axes": (lambda v: _non_empty_list(v, lambda x: x in AXES), f"a non-empty list of axes among {', '.join(AXES)}"),
    "resize_combos": (lambda v: _non_empty_list(v, lambda c: isinstance(c, list) and len(c) == 3 and all(
        isinstance(x, str) for x in c[:2]) and (c[2] is None or isinstance(c[2], str))),
        "a non-empty list of [mode, coordinate_transformation_mode, nearest_mode or null]"),
}


def known_op(op_type: str) -> str:
    """'' for an ONNX op type; otherwise the problem, with the close match."""
    return "" if op_type in ONNX_OP_TYPES else f"unknown ONNX op type {op_type!r}{suggest(op_type, ONNX_OP_TYPES)}"


def _fact_problem(name: Any, op: str, kinds: tuple[str, ...], check: str) -> str:
    """'' when `name` is a fact that `op` defines with a kind `check` compares; else the problem."""
    if not isinstance(name, str) or name not in FACT_NAMES:
        defined = facts_for(op) if op else FACT_NAMES
        return f"unknown fact {name!r}{suggest(str(name), defined) or suggest(str(name), FACT_NAMES)}"
    if op and name not in facts_for(op):
        return f"fact {name!r} is not defined for {op} (it has: {', '.join(sorted(facts_for(op)))})"
    if kinds and FACT_KINDS[name] not in kinds:
        return f"check {check!r} cannot compare fact {name!r} (a {FACT_KINDS[name]} fact)"
    return ""


def limit_problems(raw: dict[str, Any], op: str, where: str) -> list[str]:
    """Every problem of one limit of `op` (its citation tags are checked by the table loader)."""
    problems: list[str] = []
    rule, check = raw.get("rule"), raw.get("check")
    lim_rules = [r for r in RULES if r.startswith("LIM")]
    if rule not in RULES:
        problems.append(f"{where}.rule: unknown rule id {rule!r}{suggest(str(rule), lim_rules)}")
    elif rule not in lim_rules:
        problems.append(f"{where}.rule: {rule} is not a LIM rule; a limit reports LIM101-LIM{lim_rules[-1][3:]}")
    for key, allowed in (("severity", SEVERITIES), ("scope", SCOPES)):
        value = raw.get(key, allowed[0])
        if value not in allowed:
            close = suggest(str(value), allowed)
            problems.append(f"{where}.{key}: {value!r} must be one of {', '.join(allowed)}{close}")
    spec = CHECKS.get(check) if isinstance(check, str) else None
    if not isinstance(check, str) or spec is None:
        problems.append(f"{where}.check: unknown check {check!r}{suggest(str(check), CHECKS)} "
                        f"(known: {', '.join(CHECKS)})")
        return problems
    for key in raw:
        if key not in spec.keys:
            problems.append(f"{where}.{key}: unknown key for check {check!r}{suggest(key, spec.keys)}")
    fact = raw.get("fact")
    for param, kind in {**spec.required, **spec.optional}.items():
        if param not in raw:
            if param in spec.required:
                problems.append(f"{where}: check {check!r} needs {param!r}")
            continue
        value = raw[param]
        if kind == "fact":
            problem = _fact_problem(value, op, spec.fact_kinds, check)
        elif kind in ("like_fact", "like_fact_list"):
            problem = _value_problem(value, fact, kind == "like_fact_list")
        else:
            test, text = _VALUE_KINDS[kind]
            problem = "" if test(value) else f"must be {text}, not {value!r}"
        if problem:
            problems.append(f"{where}.{param}: {problem}")
    if check == "range":
        lo, hi = raw.get("min"), raw.get("max")
        if lo is None and hi is None:
            problems.append(f"{where}: check 'range' needs 'min' or 'max'")
        elif _is_number(lo) and _is_number(hi) and lo > hi:
            problems.append(f"{where}: min {lo} is above max {hi}")
    missing = [name for name in spec.reads if op and name not in facts_for(op)]
    if missing:
        problems.append(f"{where}.check: {check!r} reads {', '.join(missing)}, which {op} does not define")
    return problems


def _value_problem(value: Any, fact: Any, many: bool) -> str:
    """'' when `value` (or each of a list) has the kind of `fact`; facts themselves are checked apart."""
    kind = FACT_KINDS.get(fact) if isinstance(fact, str) else None
    if kind is None:
        return ""
    test, text = _VALUE_KINDS[kind]
    if many:
        if not isinstance(value, list) or not value:
            return f"must be a non-empty list of values of fact {fact!r}, not {value!r}"
        bad = [v for v in value if not test(v)]
        return f"{bad[0]!r} is not a value of fact {fact!r} ({text})" if bad else ""
    return "" if test(value) else f"{value!r} is not a value of fact {fact!r} ({text})"
