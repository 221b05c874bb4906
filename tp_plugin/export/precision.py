"""Reduced precision against FP32: an FP16 copy of ``dense.onnx`` and stream comparisons of any variant.

The DLA has no FP32: every layer runs in FP16 or INT8. `fp16_copy` writes the FP16 graph a DLA
FP16 build corresponds to (weights and every intermediate tensor in half precision, float32 I/O).
`compare_streams` runs the FP32 export and a variant of its dense graph (FP16 or the INT8 Q/DQ
graph) side by side over scans: both get the same encoder output and ego map, and each carries
its *own* hidden state, so error that builds up through the recurrence is measured, not hidden.
`compare_random` does the same on random dense inputs.

Each output is scored as in parity.py (max |variant - fp32| / max |fp32|), plus "score", the max
absolute difference of the sigmoid class scores, which is what a detection threshold sees, and the
state's relative L2 difference per frame (`state_drift`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from tp_plugin.data.types import Scan

from .parity import ROUNDING_FACTOR, ParityCheck, ParityReport, compare

if TYPE_CHECKING:
    from tp_plugin.models.protocol import DetectorModule

    from .manifest import ParityRecord

Precision = Literal["fp16", "int8"]
FP16_TOLERANCE = 1e-1
"""FP16 against FP32, max |diff| / scale of every output, random inputs and stream (docs/export.md).

Measured on the three shipped lite-120m models: at most 4.1e-2 (MF PointPillars' box on random inputs;
TimePillars' hidden state 2.2e-2, its heads 3e-3 on a stream)."""
FP16_SCORE_TOLERANCE = 5e-2
"""FP16 against FP32: the largest change of any class score (sigmoid of the logits).

Measured on the shipped models: at most 0.018 (MF PointPillars, random inputs); 0.002-0.005 on streams."""
INT8_SCORE_TOLERANCE = 0.6
"""INT8 against FP32: the largest change of any class score tolerated by the export check.

Set from the measurements in docs/benchmarks.md ("Reduced precision"): over three 60-frame test streams
of the shipped TimePillars the largest single-cell change was 0.37 with the default mixed precision and
0.41 all-INT8 (PointPillars 0.23 on 10 frames), while the detection metrics moved by +0.005 and -0.04 mAP;
a broken calibration (unaligned or clipped ranges) moves scores by ~1."""
INT8_STATE_DRIFT_TOLERANCE = 0.75
"""INT8 against FP32: the largest relative L2 difference of the carried hidden state over the stream.

Measured over three 60-frame streams: at most 0.41 (default, flat from frame 5) and 0.58 (all-INT8, rising)."""


def fp16_copy(dense_path: str | os.PathLike[str], out_path: str | os.PathLike[str]) -> Path:
    """Write the FP16 version of a dense graph (float32 inputs and outputs, half inside); returns its path."""
    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    model = convert_float_to_float16(onnx.load(str(dense_path)), keep_io_types=True, disable_shape_infer=False)
    out = Path(out_path)
    onnx.save(model, str(out))
    return out


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return np.asarray(1.0 / (1.0 + np.exp(-np.asarray(x, dtype=np.float64))))


@dataclass
class StreamComparison:
    """A variant of dense.onnx against FP32: checks per output and case, score changes, state drift per frame."""

    precision: Precision
    checks: list[ParityCheck] = field(default_factory=list)
    score_diff: list[float] = field(default_factory=list)
    state_drift: list[float] = field(default_factory=list)
    resets: list[int] = field(default_factory=list)

    @property
    def worst(self) -> ParityCheck:
        return max(self.checks, key=lambda c: c.relative)

    @property
    def worst_score(self) -> float:
        return max(self.score_diff, default=0.0)

    @property
    def worst_drift(self) -> float:
        return max(self.state_drift, default=0.0)

    def add(self, case: str, reference: dict[str, np.ndarray], got: dict[str, np.ndarray]) -> None:
        self.checks += [compare(case, n, reference[n], got[n]) for n in reference]
        self.score_diff.append(float(np.abs(_sigmoid(got["cls_logits"]) - _sigmoid(reference["cls_logits"])).max()))


def compare_streams(fp32_dir: str | os.PathLike[str], variant: str | os.PathLike[str], precision: Precision,
                    streams: Sequence[Sequence[Scan]], threads: int | None = None,
                    result: StreamComparison | None = None) -> StreamComparison:
    """Stream scans through the FP32 export and through `variant` (a dense graph file), each with its own state."""
    from tp_plugin.runtime import StreamingDetector
    from tp_plugin.runtime.session import GraphSession

    detector = StreamingDetector(fp32_dir, threads=threads)
    other = GraphSession(Path(variant), detector.manifest.graphs["dense.onnx"], threads)
    names = [t.name for t in detector.manifest.graphs["dense.onnx"].inputs]
    outputs = [t.name for t in detector.manifest.graphs["dense.onnx"].outputs]
    result = result or StreamComparison(precision)
    for s, scans in enumerate(streams):
        detector.reset()
        state: np.ndarray | None = None
        for k, scan in enumerate(scans):
            out = detector.infer(scan)
            info = detector.last
            feeds = {n: out[n] for n in names}
            if "h_prev" in feeds and detector.mode == "hidden":  # "window" models restart from zeros each frame
                if state is None or (info is not None and info.reset):
                    state = np.zeros_like(feeds["h_prev"])
                    result.resets.append(len(result.state_drift))
                feeds["h_prev"] = state
            got = other.run(**feeds)
            reference = {n: out[n] for n in outputs}
            result.add(f"stream {s} step {k}", reference, got)
            if "h_new" in got and detector.mode == "hidden":
                state = got["h_new"]
                ref = reference["h_new"]
                result.state_drift.append(float(np.linalg.norm(state - ref) / max(np.linalg.norm(ref), 1e-12)))
    return result


def compare_random(fp32_dir: str | os.PathLike[str], variant: str | os.PathLike[str], model: DetectorModule,
                   precision: Precision, seeds: Sequence[int] = (1, 2), threads: int | None = None,
                   result: StreamComparison | None = None) -> StreamComparison:
    """The FP32 export's dense graph and `variant` on random inputs of the export's shapes (`example_inputs`)."""
    from tp_plugin.export.manifest import load_manifest
    from tp_plugin.runtime.session import GraphSession

    from .graphs import DENSE_FILE, example_inputs

    folder = Path(fp32_dir)
    spec = load_manifest(folder).graphs[DENSE_FILE]
    reference_graph = GraphSession(folder / DENSE_FILE, spec, threads)
    variant_graph = GraphSession(Path(variant), spec, threads)
    names = [t.name for t in spec.inputs]
    result = result or StreamComparison(precision)
    for seed in seeds:
        _, dense_args = example_inputs(model, seed=seed)
        feeds = {n: a.numpy() for n, a in zip(names, dense_args, strict=True)}
        result.add(f"random seed {seed}", reference_graph.run(**feeds), variant_graph.run(**feeds))
    return result


# --- the export's records ------------------------------------------------------------------------

def fp32_record(report: ParityReport) -> dict[str, object]:
    """The manifest's record of the FP32 parity check (onnxruntime against torch), from a ParityReport."""
    w = report.worst
    return {"precision": "fp32", "against": "torch", "steps": report.steps, "outputs_compared": len(report.checks),
            "worst_relative": w.relative, "worst_at": f"{w.case} / {w.output}", "tolerance": report.tolerance,
            "passed": report.passed}


def variant_record(result: StreamComparison, steps: int, tolerance: float | None, score_tolerance: float,
                   drift_tolerance: float | None) -> dict[str, object]:
    """The manifest's record of an FP16 or INT8 check against the FP32 graph; `passed` by the tolerances."""
    w = result.worst
    relative_ok = tolerance is None or (np.isfinite(w.relative) and w.relative <= tolerance)
    drift_ok = drift_tolerance is None or result.worst_drift <= drift_tolerance
    passed = bool(relative_ok and drift_ok and result.worst_score <= score_tolerance)
    record: dict[str, object] = {
        "precision": result.precision, "against": "fp32-onnx", "steps": steps, "outputs_compared": len(result.checks),
        "worst_relative": w.relative, "worst_at": f"{w.case} / {w.output}", "tolerance": tolerance,
        "worst_score": result.worst_score, "score_tolerance": score_tolerance, "passed": passed}
    if result.state_drift:
        record.update(worst_state_drift=result.worst_drift, state_drift_tolerance=drift_tolerance)
    return record


def describe(r: ParityRecord) -> str:
    """One line for a manifest's parity record."""
    status = "pass" if r.passed else ("FAIL" if r.enforced else "fail (recorded, not enforced)")
    against = "torch" if r.against == "torch" else "the FP32 graph"
    text = f"{r.precision.upper()} vs {against}: {status}, worst {r.worst_relative:.2e} relative at {r.worst_at}"
    if r.tolerance is not None:
        text += f" (tolerance {r.tolerance:g})"
        if r.precision == "fp32" and r.passed and r.worst_relative > r.tolerance:
            text += f", within {ROUNDING_FACTOR:g}x torch FP32's own error against its float64 run"
    if r.worst_score is not None:
        text += f"; score change {r.worst_score:.3f} (tolerance {r.score_tolerance:g})"
    if r.worst_state_drift is not None:
        tol = r.state_drift_tolerance
        text += f"; state drift {r.worst_state_drift:.3f}" + (f" (tolerance {tol:g})" if tol is not None else "")
    return text
