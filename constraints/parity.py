"""The parity gate of `tp-lint --fix`: the original and the fixed graph on onnxruntime, same seeded inputs.

**Inputs.** `seeded_inputs` draws one array per graph input from its static shape and element type
(floats from a normal distribution with mean 0 and standard deviation 2, so activations reach both
sides of a clip; integers in [0, 4); booleans at random) with numpy's PCG64 seeded by `seed`. Both
models run on CPU, one thread, graph optimizations off (the graphs as written are compared, not what
onnxruntime fuses them into).

**The rule, per output.** Let `error` = max |fixed - original|, `scale` = max |original| (finite
values) and `noise` = the original graph's own float32 noise floor (below). A float output matches when

    error <= tolerance * max(1e-12, scale)                       (relative: tolerance 1e-4), or
    error <= NOISE_FACTOR * noise  and  noise <= NOISE_CAP * scale  (within the graph's own noise: 4x, cap 1%).

A correct rewrite changes only float rounding (a pool chain sums in another order, Mul/Add/Clip
rounds where HardSigmoid's kernel does not), so its error is one more sample of the rounding noise of
the graph; a wrong one (a wrong kernel, a slope 1e-3 off) is far outside that noise. The relative
criterion alone cannot tell them apart where the graph amplifies rounding: a detector whose Sigmoid
map peaks at 5e-4 under random inputs (onnxruntime's Sigmoid is accurate to ~6e-8 absolute there, so
one rounding step is 1e-4 of the peak), or random-weight classifiers with logits of 1e3 whose own
optimized run moves them by 2. `noise` is the largest deviation of the original's outputs under two
float32-equivalent evaluations of the same graph on the same inputs: (1) `rounded_everywhere`: every
run-time float tensor a node computes moved one or two ulps (times 1 +- eps, the sign seeded per
tensor, as another summation order or a fused kernel moves a whole tensor), on inputs one ulp away
(`one_ulp_away`); moving only the inputs is not enough: a rewrite's rounding is coherent over a whole
tensor (one pooled mean scales a whole channel), random input ulps mostly cancel, and a quantized
output (that Sigmoid) then often shows no change at all; (2) onnxruntime with all its graph
optimizations (fused and re-laid-out kernels). An evaluation onnxruntime cannot run is skipped. They
are measured only when some float output misses the relative criterion, so a graph that matches to
1e-4 costs no extra run. NOISE_FACTOR 4 leaves room for the spread of such samples (the corpus's
correct fixes came at 0.5-2.2x the floor); NOISE_CAP refuses to call outputs checked when their own
noise exceeds 1% of their scale: there parity cannot tell a rewrite from rounding. NaNs must sit at
the same places; integer, bool and string outputs must be equal.

**Maps and sequences** (a ZipMap's list of dicts, a sequence of tensors): the structure must be equal
(lengths, keys, element types and shapes, every non-float value), and the float values in it, taken
in structure order, follow the rule above. A value of any other kind is refused with its type
(`reason`). onnxruntime is imported here only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from constraints.errors import ModelInputError

if TYPE_CHECKING:
    import numpy as np
    from onnx import ModelProto

TOLERANCE = 1e-4
INPUT_STD = 2.0
NOISE_FACTOR = 4.0
NOISE_CAP = 1e-2


@dataclass(frozen=True)
class OutputParity:
    """One output of the parity run: max |fixed - original|, the output scale, their ratio, the graph's own
    noise floor (None when not measured) and the criterion that accepted it ('' when none; `reason` why)."""

    name: str
    max_abs_error: float
    scale: float
    relative_error: float
    ok: bool
    noise_floor: float | None = None
    criterion: str = ""  # "relative", "noise" or "equal"
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "max_abs_error": self.max_abs_error, "scale": self.scale,
                "relative_error": self.relative_error, "noise_floor": self.noise_floor,
                "criterion": self.criterion or None, "ok": self.ok, "reason": self.reason or None}

    def describe(self, tolerance: float) -> str:
        """'output 'y' max abs error 2e-07 of scale 0.0005 (relative 0.0004 > 0.0001; noise floor ...)'."""
        text = f"output '{self.name}' "
        if self.reason:
            return text + self.reason
        if self.criterion == "equal":
            return text + "equals the original's (no float values)"
        sign = "<=" if self.criterion == "relative" else ">"
        text += (f"max abs error {self.max_abs_error:.3g} of scale {self.scale:.3g} (relative "
                 f"{self.relative_error:.2g} {sign} {tolerance:g}")
        if self.noise_floor is not None:
            within = "<=" if self.criterion == "noise" else ">"
            text += f"; error {within} {NOISE_FACTOR:g} x noise floor {self.noise_floor:.3g}"
            if self.noise_floor > NOISE_CAP * self.scale:
                text += f", a floor over {NOISE_CAP:g} of the scale"
        return text + ")"


@dataclass(frozen=True)
class Parity:
    """Every output of one parity run; `ok` when all match (see the module's rule)."""

    outputs: tuple[OutputParity, ...]
    tolerance: float
    seed: int
    noise_factor: float = field(default=NOISE_FACTOR)
    noise_cap: float = field(default=NOISE_CAP)

    @property
    def ok(self) -> bool:
        return all(o.ok for o in self.outputs)

    @property
    def worst(self) -> OutputParity | None:
        """A failing output (the largest relative error first), else the float output with the largest one."""
        return max(self.outputs, key=lambda o: (not o.ok, o.criterion != "equal", o.relative_error), default=None)

    def failure(self) -> str:
        """'' when every output matches, else one line naming each output that does not."""
        failed = [o.describe(self.tolerance) for o in self.outputs if not o.ok]
        return "parity check failed: " + "; ".join(failed) if failed else ""

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "tolerance": self.tolerance, "noise_factor": self.noise_factor,
                "noise_cap": self.noise_cap, "seed": self.seed, "outputs": [o.to_dict() for o in self.outputs]}


def input_arrays(model: ModelProto) -> dict[str, tuple[np.dtype[Any], tuple[int, ...]]]:
    """Numpy dtype and static shape of every graph input (not initializers); ModelInputError for an input
    without static dims, naming the --input-shape to give."""
    from onnx import helper

    weights = {t.name for t in model.graph.initializer}
    found: dict[str, tuple[np.dtype[Any], tuple[int, ...]]] = {}
    for vi in model.graph.input:
        if vi.name in weights:
            continue
        tensor = vi.type.tensor_type
        dims = [d.dim_value if d.WhichOneof("value") == "dim_value" and d.dim_value >= 0 else None
                for d in tensor.shape.dim]  # Paddle2ONNX marks a dynamic dim -1
        if vi.type.WhichOneof("value") != "tensor_type" or not tensor.HasField("shape") or None in dims:
            shown = "x".join(str(d.dim_value or d.dim_param or "?") for d in tensor.shape.dim)
            raise ModelInputError(f"graph input '{vi.name}' has no static shape ({shown or 'unknown'}); --fix needs "
                                  f"static input shapes: give --input-shape {vi.name}:DIMS")
        shape = tuple(int(d) for d in dims if d is not None)
        found[vi.name] = (helper.tensor_dtype_to_np_dtype(tensor.elem_type), shape)
    return found


def seeded_inputs(model: ModelProto, seed: int = 0) -> dict[str, np.ndarray]:
    """One array per graph input (see `input_arrays`), drawn with PCG64 seeded by `seed`."""
    import numpy as np

    rng = np.random.default_rng(seed)
    feeds: dict[str, np.ndarray] = {}
    for name, (dtype, shape) in input_arrays(model).items():
        if np.issubdtype(dtype, np.floating):
            feeds[name] = (rng.standard_normal(shape) * INPUT_STD).astype(dtype)
        elif dtype == np.bool_:
            feeds[name] = rng.random(shape) < 0.5
        else:
            feeds[name] = rng.integers(0, 4, shape).astype(dtype)
    return feeds


def one_ulp_away(feeds: Mapping[str, np.ndarray], seed: int = 0) -> dict[str, np.ndarray]:
    """`feeds` with every float element moved one ulp up or down (PCG64 seeded by `seed` picks which);
    other inputs as they are."""
    import numpy as np

    rng = np.random.default_rng([seed, 1])
    moved: dict[str, np.ndarray] = {}
    for name, array in feeds.items():
        if np.issubdtype(array.dtype, np.floating):
            up = np.nextafter(array, np.array(np.inf, array.dtype))
            down = np.nextafter(array, np.array(-np.inf, array.dtype))
            moved[name] = np.where(rng.random(array.shape) < 0.5, up, down).astype(array.dtype)
        else:
            moved[name] = array
    return moved


def run(model: ModelProto, feeds: Mapping[str, np.ndarray], optimized: bool = False) -> dict[str, Any]:
    """Every graph output of `model` on onnxruntime (CPU, one thread, no graph optimizations unless
    `optimized`: then all of them). Tensors are arrays; maps and sequences as onnxruntime returns them."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimized
                                        else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    options.log_severity_level = 3
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(names, dict(feeds)), strict=True))


def compare(original: ModelProto, fixed: ModelProto, seed: int = 0, tolerance: float = TOLERANCE,
            feeds: Mapping[str, np.ndarray] | None = None) -> Parity:
    """Run both models on the same inputs (`feeds`, else `seeded_inputs(original, seed)`) and compare
    every output by the module's rule, measuring the original's noise floor when the relative criterion
    is not enough. ModelInputError when onnxruntime cannot run the original; an error from the fixed
    graph propagates (the driver reports it as a failed fix)."""
    inputs = dict(feeds) if feeds is not None else seeded_inputs(original, seed)
    try:
        want = {name: _flatten(value) for name, value in run(original, inputs).items()}
    except Exception as exc:
        text = " ".join(str(exc).split())[:300]
        raise ModelInputError(f"onnxruntime cannot run the original model, so --fix cannot check its parity: "
                              f"{type(exc).__name__}: {text}") from None
    got = {name: _flatten(value) for name, value in run(fixed, inputs).items()}
    results = {name: _measure(name, w, got.get(name), tolerance) for name, w in want.items()}
    pending = [name for name, r in results.items() if r.reason == "" and not r.ok]
    if pending:
        noise = _noise_floors(original, inputs, seed, {name: want[name] for name in pending})
        for name in pending:
            results[name] = _within_noise(results[name], noise[name])
    return Parity(tuple(results.values()), tolerance, seed)


# -- flattening and measuring -------------------------------------------------------------------------------

@dataclass
class _Flat:
    """An output as its structure (`shape`: every length, key, dtype, shape and non-float value, or why it
    cannot be compared: `unsupported`), its float values in structure order and its other arrays."""

    shape: list[Any] = field(default_factory=list)
    floats: list[np.ndarray] = field(default_factory=list)
    exact: list[np.ndarray] = field(default_factory=list)
    unsupported: str = ""

    def values(self) -> np.ndarray:
        import numpy as np

        parts = [f.astype(np.float64).ravel() for f in self.floats]
        return np.concatenate(parts) if parts else np.zeros(0)


def _flatten(value: Any, flat: _Flat | None = None, depth: int = 0) -> _Flat:
    import numpy as np

    flat = _Flat() if flat is None else flat
    if depth > 32:
        flat.unsupported = flat.unsupported or "nests deeper than 32 levels"
    elif isinstance(value, np.ndarray | np.generic):
        array = np.asarray(value)
        flat.shape.append(("tensor", array.dtype.str, array.shape))
        (flat.floats if np.issubdtype(array.dtype, np.floating) else flat.exact).append(array)
    elif isinstance(value, float):
        flat.shape.append(("float",))
        flat.floats.append(np.asarray(value, np.float64))
    elif value is None or isinstance(value, bool | int | str | bytes):
        flat.shape.append(("value", type(value).__name__, value))
    elif isinstance(value, list | tuple):
        flat.shape.append(("sequence", len(value)))
        for item in value:
            _flatten(item, flat, depth + 1)
    elif isinstance(value, dict):
        keys = sorted(value, key=lambda k: (type(k).__name__, k))
        flat.shape.append(("map", tuple((type(k).__name__, k) for k in keys)))
        for key in keys:
            _flatten(value[key], flat, depth + 1)
    else:
        flat.unsupported = flat.unsupported or f"is a {type(value).__name__}, which the parity gate cannot compare"
    return flat


def _same_structure(a: _Flat, b: _Flat) -> bool:
    import numpy as np

    return a.shape == b.shape and all(np.array_equal(x, y) for x, y in zip(a.exact, b.exact, strict=True))


def _measure(name: str, want: _Flat, got: _Flat | None, tolerance: float) -> OutputParity:
    """The relative criterion; a structural mismatch fails with its reason."""
    import numpy as np

    inf = float("inf")

    def refused(reason: str) -> OutputParity:
        return OutputParity(name, inf, 0.0, inf, False, reason=reason)

    if want.unsupported:
        return refused(f"{want.unsupported} (onnxruntime's value of the original)")
    if got is None:
        return refused("is missing from the fixed graph's outputs")
    if got.unsupported:
        return refused(f"{got.unsupported} (onnxruntime's value of the fixed graph)")
    if want.shape != got.shape:
        return refused("differs in structure, element type or shape (or in a non-float value) from the original's")
    if not all(np.array_equal(x, y) for x, y in zip(want.exact, got.exact, strict=True)):
        return refused("differs from the original's (integer, bool or string values must be equal)")
    if not want.floats:
        return OutputParity(name, 0.0, 0.0, 0.0, True, criterion="equal")
    a, b = want.values(), got.values()
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    if not np.array_equal(nan_a, nan_b):
        return refused("has NaNs at other places than the original's")
    error, scale = _error(a, b), float(np.max(np.abs(a[np.isfinite(a)]), initial=0.0))
    relative = error / max(1e-12, scale)
    ok = relative <= tolerance
    return OutputParity(name, error, scale, relative, ok, criterion="relative" if ok else "")


def _error(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| over the non-NaN places of `a` (equal infinities differ by nothing)."""
    import numpy as np

    both = ~np.isnan(a)
    with np.errstate(invalid="ignore"):
        diff = np.where(a[both] == b[both], 0.0, np.abs(a[both] - b[both]))
    return float(np.nan_to_num(np.max(diff, initial=0.0), nan=np.inf))


def _noise_floors(original: ModelProto, inputs: dict[str, np.ndarray], seed: int,
                  want: dict[str, _Flat]) -> dict[str, float]:
    """The largest deviation of each output in `want` under the float32-equivalent evaluations (every
    run-time tensor rounded away, on inputs one ulp away; onnxruntime's optimizations); an output whose
    structure changes gets inf."""
    floors = dict.fromkeys(want, 0.0)
    rounded = rounded_everywhere(original, seed)
    evaluations = [(rounded, one_ulp_away(inputs, seed), False)] if rounded is not None else []
    for model, feeds, optimized in [*evaluations, (original, inputs, True)]:
        try:
            sample = run(model, feeds, optimized=optimized)
        except Exception:  # an evaluation onnxruntime cannot do is no sample
            continue
        for name, flat in want.items():
            other = _flatten(sample[name]) if name in sample else None
            if other is None or other.unsupported or not _same_structure(flat, other):
                floors[name] = float("inf")
            else:
                floors[name] = max(floors[name], _error(flat.values(), other.values()))
    return floors


_EPSILON = {1: 2.0**-23, 10: 2.0**-10, 11: 2.0**-52}  # float32, float16, float64: one ulp of 1


def rounded_everywhere(model: ModelProto, seed: int = 0) -> ModelProto | None:
    """A copy of `model` whose every run-time float tensor a node computes is multiplied by 1 + eps or
    1 - eps (eps one ulp of 1 in its type, the sign drawn per tensor with PCG64 seeded by `seed`): each
    value moves one or two ulps, as another summation order or a fused kernel would move it. Tensors that
    do not depend on the input data (weights, the float shape arithmetic after Shape/Size, which feeds
    Resize sizes and Reshape targets) stay exact. None when onnx's shape inference cannot type the graph."""
    import numpy as np
    import onnx
    from onnx import helper, numpy_helper

    try:
        inferred = onnx.shape_inference.infer_shapes(model)
    except Exception:
        return None
    graph = inferred.graph
    elem = {vi.name: vi.type.tensor_type.elem_type for vi in [*graph.value_info, *graph.output, *graph.input]
            if vi.type.WhichOneof("value") == "tensor_type"}
    weights = {t.name for t in model.graph.initializer}
    data = {vi.name for vi in model.graph.input if vi.name not in weights}  # run-time values, not shapes
    rng = np.random.default_rng([seed, 2])
    copy = onnx.ModelProto()
    copy.CopyFrom(model)
    factors: dict[tuple[int, bool], str] = {}
    nodes: list[onnx.NodeProto] = []
    for node in model.graph.node:
        copied = onnx.NodeProto()
        copied.CopyFrom(node)
        nodes.append(copied)
        if node.op_type in ("Shape", "Size") or not data.intersection(node.input):
            continue
        for k, t in enumerate(node.output):
            if not t or elem.get(t) not in _EPSILON:
                continue
            data.add(t)
            up = bool(rng.random() < 0.5)
            key = (elem[t], up)
            if key not in factors:
                dtype = helper.tensor_dtype_to_np_dtype(elem[t])
                factors[key] = f"__parity_round_{elem[t]}_{'up' if up else 'down'}"
                value = np.array(1.0 + (1 if up else -1) * _EPSILON[elem[t]], dtype)
                copy.graph.initializer.append(numpy_helper.from_array(value, factors[key]))
            copied.output[k] = f"{t}/__parity_exact"
            nodes.append(helper.make_node("Mul", [copied.output[k], factors[key]], [t]))
        data.update(t for t in node.output if t)
    del copy.graph.node[:]
    copy.graph.node.extend(nodes)
    return copy


def _within_noise(result: OutputParity, noise: float) -> OutputParity:
    """`result` (which missed the relative criterion) judged against the graph's noise floor."""
    import dataclasses

    ok = noise <= NOISE_CAP * result.scale and result.max_abs_error <= NOISE_FACTOR * noise
    return dataclasses.replace(result, noise_floor=noise, ok=ok, criterion="noise" if ok else "")
