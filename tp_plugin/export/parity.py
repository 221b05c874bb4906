"""onnxruntime against torch eager: the exported graphs must compute what the model computes.

Two checks, both on inputs the export never saw:
- random: fresh random encoder inputs (points over the grid, random mask) and dense inputs
  (non-negative BEV, random hidden state, the ego map of a random ZOD-like motion, or its gate maps);
- sequence: a stream of scans through the real runtime (`StreamingDetector.infer`), with torch
  carrying its own hidden state next to onnxruntime's for every step.
Each output is compared as max |ort - torch| / scale with scale = max |torch| (the output's own
magnitude), against `tolerance` (1e-4 by default).

The dense graph of a single-pass model is also run in float64 (a copy of its modules), and its outputs are
then compared with that exact reference instead: torch's own FP32 is an approximation too, and a deep net
with large logits puts the two FP32 results up to the sum of their roundings apart (MF PointPillars v3:
7.2e-5 of its logits' scale for torch, 9.0e-5 for onnxruntime, 1.6e-4 between them). Such an output passes
when it is within `tolerance` of the float64 result or no further from it than `ROUNDING_FACTOR` times torch
FP32 is: onnxruntime as exact as torch. An export error (a wrong op, layout or weight) is orders of magnitude
above either.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from tp_plugin.data.types import Scan

from .graphs import DenseGraph, dense_input_names, dense_output_names

if TYPE_CHECKING:
    from tp_plugin.models.protocol import DetectorModule

TOLERANCE = 1e-4
ROUNDING_FACTOR = 2.0


@dataclass(frozen=True)
class ParityCheck:
    """One output of one case: the max abs difference and the output's scale."""

    case: str
    output: str
    max_abs: float
    scale: float
    rounding: float | None = None
    """Where the reference is the float64 run: torch FP32's own max abs error against it."""

    @property
    def relative(self) -> float:
        return self.max_abs / self.scale

    def allowed(self, tolerance: float) -> float:
        """The largest max_abs that passes: tolerance x scale, or ROUNDING_FACTOR x torch FP32's own error."""
        return max(tolerance * self.scale, ROUNDING_FACTOR * (self.rounding or 0.0))

    def passes(self, tolerance: float) -> bool:
        return bool(np.isfinite(self.max_abs) and self.max_abs <= self.allowed(tolerance))


@dataclass(frozen=True)
class ParityReport:
    """All checks of one model; `passed` when every relative error is within `tolerance`."""

    checks: tuple[ParityCheck, ...]
    tolerance: float
    steps: int

    @property
    def worst(self) -> ParityCheck:
        """The check nearest to (or furthest beyond) what it may differ by."""
        return max(self.checks, key=lambda c: c.max_abs / c.allowed(self.tolerance) if np.isfinite(c.max_abs)
                   else np.inf)

    @property
    def passed(self) -> bool:
        return all(c.passes(self.tolerance) for c in self.checks)

    def to_text(self) -> str:
        w = self.worst
        status = "pass" if self.passed else "FAIL"
        against = "" if w.rounding is None else (f" against torch float64, torch FP32 itself "
                                                 f"{w.rounding / w.scale:.2e}")
        return (f"onnxruntime vs torch parity: {status} ({len(self.checks)} outputs compared, random inputs + "
                f"{self.steps}-step sequence); worst {w.relative:.2e} relative ({w.max_abs:.2e} abs, scale "
                f"{w.scale:.3g}{against}) at {w.case} / {w.output}; tolerance {self.tolerance:g}"
                + ("" if w.rounding is None else f" or {ROUNDING_FACTOR:g}x torch FP32's error"))


def compare(case: str, name: str, reference: np.ndarray, got: np.ndarray,
            exact: np.ndarray | None = None) -> ParityCheck:
    """Max abs difference of two arrays of the same shape, relative to the reference's magnitude.

    With `exact` (the float64 run of the same graph), `got` is measured against it and the check also
    records torch FP32's (`reference`'s) own distance from it."""
    reference = np.asarray(reference, dtype=np.float64)
    got = np.asarray(got, dtype=np.float64)
    if reference.shape != got.shape:
        raise ValueError(f"{case} / {name}: onnxruntime shape {got.shape} != torch shape {reference.shape}")
    rounding = None
    if exact is not None:
        exact = np.asarray(exact, dtype=np.float64)
        rounding = _max_abs(reference - exact)
        reference = exact
    diff = _max_abs(reference - got)
    scale = max(float(np.abs(reference).max()) if reference.size else 0.0, 1e-6)
    return ParityCheck(case, name, diff, scale, rounding)


def _max_abs(diff: np.ndarray) -> float:
    value = float(np.abs(diff).max()) if diff.size else 0.0
    return value if np.isfinite(value) else float("inf")


def float64_copy(module: torch.nn.Module) -> torch.nn.Module:
    """A float64 copy of a dense part (single-pass models: a recurrent one's memory and motion compute in
    float32 by design, and its reference stays torch FP32)."""
    import copy

    return copy.deepcopy(module).double().eval()


def _torch_dense(graph: torch.nn.Module, feeds: Sequence[np.ndarray],
                 dtype: torch.dtype = torch.float32) -> tuple[np.ndarray, ...]:
    with torch.no_grad():
        return tuple(t.numpy() for t in graph(*(torch.from_numpy(np.asarray(f)).to(dtype) for f in feeds)))


def random_checks(model: DetectorModule, folder: Path, seed: int, threads: int | None) -> list[ParityCheck]:
    """Encoder and dense graphs on fresh random inputs (seed != the export's seed 0)."""
    from tp_plugin.export.graphs import example_inputs
    from tp_plugin.export.manifest import load_manifest
    from tp_plugin.runtime.session import GraphSession

    graphs = load_manifest(folder).graphs
    enc = GraphSession(folder / "encoder.onnx", graphs["encoder.onnx"], threads)
    dense = GraphSession(folder / "dense.onnx", graphs["dense.onnx"], threads)
    (points, mask), dense_args = example_inputs(model, seed=seed)
    with torch.no_grad():
        bev = model.encoder(points, mask).numpy()
    checks = [compare("random encoder", "bev", bev, enc.run(points=points.numpy(), mask=mask.numpy())["bev"])]
    names, outs = dense_input_names(model), dense_output_names(model)
    feeds = [a.numpy() for a in dense_args]
    got = dense.run(**dict(zip(names, feeds, strict=True)))
    graph = DenseGraph.of(model).eval()
    reference = _torch_dense(graph, feeds)
    exact = (_torch_dense(float64_copy(graph), feeds, torch.float64) if not graph.recurrent
             else (None,) * len(outs))
    checks += [compare("random dense", n, ref, got[n], ex) for n, ref, ex in zip(outs, reference, exact,
                                                                                 strict=True)]
    return checks


def sequence_checks(model: DetectorModule, folder: Path, scans: Sequence[Scan],
                    threads: int | None) -> list[ParityCheck]:
    """Stream scans through the runtime; torch eager runs the same host inputs with its own state.

    The torch reference of a recurrent model is its own streaming API, ``model.step(points, mask,
    transform6, state)`` with ``state=None`` on a reset, so the runtime's zero state, ego map and
    past-cloud window are checked against the model's definition, not against a re-implementation.
    """
    from tp_plugin.runtime import StreamingDetector

    detector = StreamingDetector(folder, threads=threads)
    dense64 = None if detector.recurrent else float64_copy(model.dense)
    state = None
    checks = []
    for k, scan in enumerate(scans):
        exact: dict[str, np.ndarray] = {}
        ort = detector.infer(scan)
        info = detector.last
        points, mask = torch.from_numpy(ort["points"]), torch.from_numpy(ort["mask"])
        with torch.no_grad():
            if detector.recurrent:
                if info is not None and info.reset:
                    state = None
                head, state = model.step(points, mask, torch.from_numpy(ort["transform6"][None]), state)
                ref = {"cls_logits": head.cls_logits, "box": head.box}
                if detector.mode == "hidden":
                    ref = {"bev": model.encoder(points, mask), **ref, "h_new": state}
            else:
                bev = model.encoder(points, mask)
                head = model.dense(bev)
                ref = {"bev": bev, "cls_logits": head.cls_logits, "box": head.box}
                assert dense64 is not None
                head64 = dense64(bev.double())
                exact = {"cls_logits": head64.cls_logits.numpy(), "box": head64.box.numpy()}
        checks += [compare(f"sequence step {k}", name, r.numpy(), ort[name], exact.get(name))
                   for name, r in ref.items()]
    return checks


def check_parity(
    model: DetectorModule,
    folder: str | os.PathLike[str],
    scans: Sequence[Scan] | None = None,
    *,
    steps: int = 10,
    seed: int = 1,
    tolerance: float = TOLERANCE,
    threads: int | None = None,
) -> ParityReport:
    """Compare an export directory with its torch model (eval mode) on random inputs and a sequence.

    `scans` defaults to `steps` consecutive scans of a synthetic sequence matching the model's grid.
    """
    folder = Path(folder)
    was_training = model.training
    model.eval()
    try:
        if scans is None:
            scans = synthetic_scans(model, steps, seed)
        checks = random_checks(model, folder, seed, threads) + sequence_checks(model, folder, scans, threads)
    finally:
        model.train(was_training)
    return ParityReport(tuple(checks), tolerance, len(scans))


def synthetic_scans(model: DetectorModule, steps: int, seed: int) -> list[Scan]:
    """`steps` consecutive scans of one synthetic sequence (the data layer's world)."""
    from tp_plugin.runtime.sources import synthetic_sequence

    return synthetic_sequence(steps, seed=seed, grid=model.grid).scans
