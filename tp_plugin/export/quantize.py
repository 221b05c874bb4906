"""INT8 post-training quantization of ``dense.onnx``: calibration by streaming, aligned ranges, a Q/DQ graph.

`quantize_dense(fp32_dir, out_path, spec)` does three things:

1. calibrates: scans (the synthetic world's train split, or a recorded drive) are streamed through the
   FP32 export with `StreamingDetector`, so TimePillars' ``h_prev`` input sees the hidden states of a
   running stream, not zeros; onnxruntime's calibrator (entropy, percentile or min-max) turns the
   dense graph's tensors into ranges, a few frames at a time;
2. aligns the ranges the DLA needs equal in INT8 (one range for the inputs and output of a Concat,
   for the inputs of an ElementWise op, for a Pooling input and output; see
   ../shared/reference/dla_support.md and `constraints`' INT8 rules) by taking their union;
3. writes a Q/DQ graph with onnxruntime's static quantization: symmetric signed INT8, per-channel
   weights, per-tensor activations; and the per-tensor dynamic-range file (tensor name -> absolute
   range) for tools that set ranges themselves (TensorRT's setDynamicRange, trtexec --calib).

Mixed precision: the tensors of `fp16_modules` (default TimePillars' motion compensation) keep no
Q/DQ, so those layers run in FP16 inside the INT8 build (measured: all-INT8 TimePillars loses 0.049
mAP, INT8 with an FP16 motion compensation none). The head maps (``cls_logits``, ``box``) always
leave the graph unquantized. The hidden state crosses the graph boundary every frame: `state="int8"`
quantizes ``h_prev`` where it enters and ``h_new`` where it leaves (the state is stored and
re-quantized as INT8 every frame); `state="fp16"` keeps both unquantized at the boundary (on the DLA
they stay FP16; onnxruntime's CPU runs them in FP32), while INT8 layers reading them keep their own Q/DQ.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import logging
import os
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from tp_plugin.data.types import Scan

CalibMethod = Literal["entropy", "percentile", "minmax"]
StatePrecision = Literal["int8", "fp16"]
CALIB_METHODS: tuple[CalibMethod, ...] = ("entropy", "percentile", "minmax")
DEFAULT_STATE: StatePrecision = "fp16"
"""The measured default for TimePillars' state boundary (docs/benchmarks.md, "Reduced precision")."""
DEFAULT_FP16_MODULES: tuple[str, ...] = ("motion",)
"""Submodules of the dense part kept in FP16 inside the INT8 graph (mixed precision; absent ones are ignored).

Measured on the shipped TimePillars (docs/benchmarks.md, "Reduced precision"): all-INT8 loses 0.049 mAP;
with the motion compensation in FP16 it loses none (0.566 against FP32 0.559), with the ConvGRU in FP16
instead 0.043. The quantized interpolation ramps and gates of the warp are what moves the memory."""
RANGES_FILE = "dense.ranges.json"
ELEMENTWISE = ("Add", "Sub", "Mul", "Max", "Min", "Sum", "Div", "Pow")
POOLING = ("MaxPool", "AveragePool")
SAME_SCALE = ("Slice", "Reshape", "Transpose", "Squeeze", "Unsqueeze", "Flatten", "Split", "Gather", "Identity",
              "Resize")
"""Ops onnxruntime's Q/DQ quantizer gives their input's scale on the output: they join their input's group."""
CHUNK = 4
"""Frames per calibrator pass: onnxruntime keeps every intermediate tensor of a pass in memory."""


class CalibrationError(ValueError):
    """Calibration cannot run: no usable scans, or a source that does not fit the model."""


@dataclass(frozen=True)
class CalibrationSpec:
    """How to calibrate: the scan source, how many frames, the method, the seed and the state boundary.

    `source` is "synthetic" (the synthetic world's `split`, `data_preset` LiDAR, sequences of
    `sequence_length` scans from `seed`) or a recorded-drive folder (its first `frames` scans, in order).
    """

    source: str = "synthetic"
    frames: int = 64
    method: CalibMethod = "minmax"
    seed: int = 0
    state: StatePrecision = DEFAULT_STATE
    fp16_modules: tuple[str, ...] = DEFAULT_FP16_MODULES
    sequence_length: int = 16
    split: str = "train"
    data_preset: str = "paper"
    percentile: float = 99.999

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise CalibrationError(f"calibration frames must be >= 1, got {self.frames}")
        if self.method not in CALIB_METHODS:
            raise CalibrationError(f"calibration method {self.method!r} is not one of {', '.join(CALIB_METHODS)}")
        if self.state not in ("int8", "fp16"):
            raise CalibrationError(f"state precision {self.state!r} is not 'int8' or 'fp16'")
        if not 50.0 < self.percentile <= 100.0:
            raise CalibrationError(f"percentile must be in (50, 100], got {self.percentile}")
        bad = [m for m in self.fp16_modules if not m or not all(part.isidentifier() for part in m.split("."))]
        if bad:
            raise CalibrationError(f"FP16 module {bad[0]!r} is not a module path (e.g. 'memory', 'motion')")

    def record(self) -> dict[str, Any]:
        """What the manifest records of the calibration."""
        data = asdict(self)
        data["fp16_modules"] = list(self.fp16_modules)
        if self.source != "synthetic":
            data["source"] = Path(self.source).name
            for key in ("sequence_length", "split", "data_preset"):
                data.pop(key)
        if self.method != "percentile":
            data.pop("percentile")
        return data


# --- calibration scans ---------------------------------------------------------------------------

def calibration_streams(spec: CalibrationSpec, grid: Any) -> Iterator[Sequence[Scan]]:
    """The calibration scans as streams (each one runs from a reset), `spec.frames` scans in all."""
    if spec.source == "synthetic":
        from tp_plugin.runtime.sources import synthetic_sequence

        left, index = spec.frames, 0
        while left > 0:
            n = min(spec.sequence_length, left)
            yield synthetic_sequence(n, seed=spec.seed, grid=grid, preset=spec.data_preset, index=index,
                                     split=spec.split).scans
            left -= n
            index += 1
        return
    from tp_plugin.data.drive import DriveError, RecordedDrive

    try:
        drive = RecordedDrive(spec.source)
    except (DriveError, OSError) as exc:
        raise CalibrationError(f"--calib {spec.source}: {exc}") from None
    scans: list[Scan] = []
    for item in drive.scans():
        scans.append(item.scan)
        if len(scans) == spec.frames:
            break
    if not scans:
        raise CalibrationError(f"--calib {spec.source}: no usable scans")
    yield scans


def dense_feeds(fp32_dir: Path, streams: Iterable[Sequence[Scan]], threads: int | None = None
                ) -> Iterator[dict[str, np.ndarray]]:
    """The dense graph's inputs frame by frame, as the FP32 runtime builds them (state carried in a stream)."""
    from tp_plugin.runtime import StreamingDetector

    detector = StreamingDetector(fp32_dir, threads=threads)
    names = [t.name for t in detector.manifest.graphs["dense.onnx"].inputs]
    for scans in streams:
        detector.reset()
        for scan in scans:
            out = detector.infer(scan)
            yield {n: np.ascontiguousarray(out[n]) for n in names}


class _Reader:
    """onnxruntime's CalibrationDataReader protocol over at most `limit` feeds of an iterator."""

    def __init__(self, feeds: Iterator[dict[str, np.ndarray]], limit: int) -> None:
        self.feeds, self.left = feeds, limit

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self.left <= 0:
            return None
        self.left -= 1
        return next(self.feeds, None)


# --- ranges ---------------------------------------------------------------------------------------

def calibrate(dense_path: Path, feeds: Iterator[dict[str, np.ndarray]], spec: CalibrationSpec,
              workdir: Path) -> dict[str, tuple[float, float]]:
    """(low, high) of every tensor of the dense graph over the calibration feeds, by `spec.method`."""
    from onnxruntime.quantization.calibrate import CalibrationMethod, create_calibrator

    method = {"entropy": CalibrationMethod.Entropy, "percentile": CalibrationMethod.Percentile,
              "minmax": CalibrationMethod.MinMax}[spec.method]
    options: dict[str, Any] = {"symmetric": True}
    if spec.method == "percentile":
        options["percentile"] = spec.percentile
    calibrator = create_calibrator(dense_path, None, augmented_model_path=str(workdir / "augmented.onnx"),
                                   calibrate_method=method, extra_options=options)
    seen = 0
    while seen < spec.frames:
        chunk = list(itertools.islice(feeds, min(CHUNK, spec.frames - seen)))
        if not chunk:
            break
        calibrator.collect_data(_Reader(iter(chunk), len(chunk)))  # type: ignore[arg-type]
        seen += len(chunk)
    if seen == 0:
        raise CalibrationError("calibration saw no frames")
    data = calibrator.compute_data()
    ranges: dict[str, tuple[float, float]] = {}
    for name, td in data.data.items():
        low, high = (float(np.asarray(v).reshape(-1)[0]) for v in td.range_value)
        ranges[name] = (low, high)
    return ranges


def alignment_groups(model: Any) -> list[set[str]]:
    """Tensors that must share one INT8 range on the DLA: Concat in+out, ElementWise ins, Pooling in+out."""
    constants = {init.name for init in model.graph.initializer}
    constants |= {o for n in model.graph.node if n.op_type == "Constant" for o in n.output}
    parent: dict[str, str] = {}

    def find(x: str) -> str:
        parent.setdefault(x, x)
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for node in model.graph.node:
        if node.op_type == "Concat" or node.op_type in POOLING:
            members = [*node.input, *node.output[:1]]
        elif node.op_type in SAME_SCALE:
            members = [node.input[0], *node.output]
        elif node.op_type in ELEMENTWISE:
            members = list(node.input)
        else:
            continue
        members = [m for m in members if m and m not in constants]
        for m in members[1:]:
            parent[find(m)] = find(members[0])
        if members:
            find(members[0])
    groups: dict[str, set[str]] = {}
    for name in parent:
        groups.setdefault(find(name), set()).add(name)
    return [g for g in groups.values() if len(g) > 1]


def align(ranges: dict[str, tuple[float, float]], groups: Sequence[set[str]]) -> dict[str, tuple[float, float]]:
    """`ranges` with every group's members set to the group's symmetric union range."""
    out = dict(ranges)
    for group in groups:
        known = [ranges[t] for t in group if t in ranges]
        if not known:
            continue
        bound = max(max(abs(lo), abs(hi)) for lo, hi in known)
        for t in group:
            out[t] = (-bound, bound)
    return out


def module_tensors(model: Any, modules: Sequence[str], root: str = "dense") -> set[str]:
    """The non-constant tensors read or written by the nodes of the named submodules (``root.<module>``).

    The module of a node is the torch module path the dynamo exporter records in its
    ``pkg.torch.onnx.name_scopes`` metadata (e.g. ['', 'dense', 'dense.memory', ...]).
    """
    constants = {init.name for init in model.graph.initializer}
    prefixes = tuple(f"{root}.{m}" for m in modules)
    out: set[str] = set()
    unscoped = []
    for node in model.graph.node:
        scopes = next((p.value for p in node.metadata_props if p.key == "pkg.torch.onnx.name_scopes"), "")
        if any(f"'{p}'" in scopes or f"'{p}." in scopes for p in prefixes):
            out |= {t for t in (*node.input, *node.output) if t and t not in constants}
        elif not scopes:
            unscoped.append(node)
    # a node the exporter left without a module (e.g. the Split of TimePillars' motion_gates input) whose every
    # output is a tensor of the modules belongs to them, and so do its inputs
    for node in unscoped:
        if node.output and all(o in out for o in node.output):
            out |= {t for t in node.input if t and t not in constants}
    return out


# --- the Q/DQ graph ---------------------------------------------------------------------------------

def write_qdq(dense_path: Path, out_path: Path, ranges: dict[str, tuple[float, float]], method: CalibMethod,
              workdir: Path) -> None:
    """onnxruntime's static Q/DQ quantization of `dense_path` with the given ranges (through its cache)."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.calibrate import TensorData, TensorsData, save_tensors_data

    ort_method = {"entropy": CalibrationMethod.Entropy, "percentile": CalibrationMethod.Percentile,
                  "minmax": CalibrationMethod.MinMax}[method]
    data = TensorsData(ort_method, {name: TensorData(lowest=np.float32(lo), highest=np.float32(hi))
                                    for name, (lo, hi) in ranges.items()})
    cache = workdir / "calibration.json"
    save_tensors_data(data, cache)
    quantize_static(str(dense_path), str(out_path), None, quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=QuantType.QInt8, weight_type=QuantType.QInt8, calibrate_method=ort_method,
                    calibration_cache_path=str(cache),
                    extra_options={"ActivationSymmetric": True, "WeightSymmetric": True})


def unquantize_boundary(model: Any, names: Sequence[str]) -> int:
    """Remove the Q/DQ pairs on the named graph inputs and outputs; returns how many were removed.

    A tensor x (a graph input or an inner tensor) feeding QuantizeLinear -> DequantizeLinear: the DQ's
    consumers read x itself. A graph output y produced by DequantizeLinear(QuantizeLinear(t)): y becomes
    the output of t's producer, and nodes inside the graph that read y keep reading it through the Q/DQ
    pair (so TimePillars' head stays INT8 while h_new leaves the graph unquantized).
    """
    graph = model.graph
    producers = {o: n for n in graph.node for o in n.output}
    consumers: dict[str, list[Any]] = {}
    for n in graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    removed, drop = 0, []
    outputs = {o.name for o in graph.output}
    for name in names:
        if name not in outputs:  # a graph input or an inner tensor: its readers read it unquantized
            for q in [c for c in consumers.get(name, []) if c.op_type == "QuantizeLinear"]:
                for dq in [c for c in consumers.get(q.output[0], []) if c.op_type == "DequantizeLinear"]:
                    for user in consumers.get(dq.output[0], []):
                        for k, i in enumerate(user.input):
                            if i == dq.output[0]:
                                user.input[k] = name
                    drop.append(dq)
                    removed += 1
                if all(c in drop for c in consumers.get(q.output[0], [])):
                    drop.append(q)
        if name in outputs:
            dq = producers.get(name)
            if dq is None or dq.op_type != "DequantizeLinear":
                continue
            q = producers.get(dq.input[0])
            if q is None or q.op_type != "QuantizeLinear":
                continue
            source = q.input[0]
            inner = producers.get(source)
            if inner is None:
                continue
            for k, o in enumerate(inner.output):  # the producer writes the graph output itself, unquantized
                if o == source:
                    inner.output[k] = name
            for user in consumers.get(source, []):
                for k, i in enumerate(user.input):
                    if i == source:
                        user.input[k] = name
            readers = consumers.get(name, [])
            if readers:  # nodes inside the graph read the output too: they keep their Q/DQ pair
                dq.output[0] = f"{name}_dequantized"
                for user in readers:
                    for k, i in enumerate(user.input):
                        if i == name:
                            user.input[k] = dq.output[0]
            else:
                drop += [q, dq]
            removed += 1
    keep = [n for n in graph.node if all(n is not d for d in drop)]
    del graph.node[:]
    graph.node.extend(keep)
    return removed


@dataclass(frozen=True)
class QuantizeResult:
    """What `quantize_dense` wrote: the Q/DQ graph, the range file, the record for the manifest."""

    graph: Path
    ranges_file: Path
    frames: int
    qdq_pairs: int
    aligned_groups: int
    state: StatePrecision | None
    fp16_tensors: int = 0


def quantize_dense(fp32_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], spec: CalibrationSpec,
                   threads: int | None = None) -> QuantizeResult:
    """Calibrate `fp32_dir` (a FP32 export) on `spec`'s scans; write OUT_DIR/dense.onnx (Q/DQ) and the ranges."""
    import onnx

    from tp_plugin.atomic import write_text_atomic
    from tp_plugin.export.manifest import load_manifest

    fp32_dir, out_dir = Path(fp32_dir), Path(out_dir)
    manifest = load_manifest(fp32_dir)
    recurrent = manifest.runtime.state == "hidden"
    dense_path = fp32_dir / "dense.onnx"
    counter = _Counter(dense_feeds(fp32_dir, calibration_streams(spec, manifest.runtime.grid), threads))
    with tempfile.TemporaryDirectory(prefix="tp-calib-") as tmp, _quiet_quantizer():
        work = Path(tmp)
        ranges = calibrate(dense_path, iter(counter), spec, work)
        fp32 = onnx.load(str(dense_path))
        state: StatePrecision | None = spec.state if recurrent else None
        island = module_tensors(fp32, spec.fp16_modules) - {"cls_logits", "box"}
        if state == "int8":
            island -= {"h_prev", "h_new"}  # the state boundary stays quantized as asked
        # the groups the DLA needs equal, among the tensors that stay INT8
        groups = [g - island for g in alignment_groups(fp32) if len(g - island) > 1]
        ranges = align(ranges, groups)
        qdq_path = work / "dense.qdq.onnx"
        write_qdq(dense_path, qdq_path, ranges, spec.method, work)
        model = onnx.load(str(qdq_path))
    # the head maps leave the graph unquantized (FP16 on the DLA): decode reads logits and box values
    unquantize_boundary(model, ("cls_logits", "box", *(("h_prev", "h_new") if state == "fp16" else ()),
                                *sorted(island - {"h_prev", "h_new"})))
    onnx.checker.check_model(model)
    out = out_dir / "dense.onnx"
    tmp_out = out.with_name(f".{out.name}.tmp")
    onnx.save(model, str(tmp_out))
    os.replace(tmp_out, out)
    pairs = sum(1 for n in model.graph.node if n.op_type == "QuantizeLinear")
    absolute = quantized_ranges(model)
    ranges_file = out_dir / RANGES_FILE
    write_text_atomic(ranges_file, json.dumps({"format": "tp-plugin-ranges", "format_version": 1,
                                               "method": spec.method, "frames": counter.count,
                                               "ranges": absolute}, indent=1) + "\n")
    return QuantizeResult(out, ranges_file, counter.count, pairs, len(groups), state, len(island))


@contextlib.contextmanager
def _quiet_quantizer() -> Iterator[None]:
    """Silence onnxruntime.quantization's advice on the root logger and its calibrator's progress prints."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        root.setLevel(level)


def quantized_ranges(model: Any) -> dict[str, float]:
    """Tensor name -> absolute range (scale * 127) of every per-tensor QuantizeLinear of a Q/DQ graph."""
    from onnx import numpy_helper

    consts = {init.name: numpy_helper.to_array(init) for init in model.graph.initializer}
    out = {}
    for node in model.graph.node:
        scale = consts.get(node.input[1]) if node.op_type == "QuantizeLinear" else None
        if scale is not None and scale.size == 1:
            out[node.input[0]] = float(scale.reshape(-1)[0]) * 127.0
    return dict(sorted(out.items()))


class _Counter:
    """An iterator that counts what it yielded."""

    def __init__(self, items: Iterator[dict[str, np.ndarray]]) -> None:
        self.items, self.count = items, 0

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        for item in self.items:
            self.count += 1
            yield item
