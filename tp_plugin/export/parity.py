"""onnxruntime against torch eager: the exported graphs must compute what the model computes.

Two checks, both on inputs the export never saw:
- random: fresh random encoder inputs (points over the grid, random mask) and dense inputs
  (non-negative BEV, random hidden state, the ego map of a random ZOD-like motion, or its gate maps);
- sequence: a stream of scans through the real runtime (`StreamingDetector.infer`), with torch
  carrying its own hidden state next to onnxruntime's for every step.
Each output is compared as max |ort - torch| / scale with scale = max |torch| (the output's own
magnitude), against `tolerance` (1e-4 by default).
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


@dataclass(frozen=True)
class ParityCheck:
    """One output of one case: the max abs difference and the output's scale."""

    case: str
    output: str
    max_abs: float
    scale: float

    @property
    def relative(self) -> float:
        return self.max_abs / self.scale


@dataclass(frozen=True)
class ParityReport:
    """All checks of one model; `passed` when every relative error is within `tolerance`."""

    checks: tuple[ParityCheck, ...]
    tolerance: float
    steps: int

    @property
    def worst(self) -> ParityCheck:
        return max(self.checks, key=lambda c: c.relative)

    @property
    def passed(self) -> bool:
        return all(np.isfinite(c.relative) and c.relative <= self.tolerance for c in self.checks)

    def to_text(self) -> str:
        w = self.worst
        status = "pass" if self.passed else "FAIL"
        return (f"onnxruntime vs torch parity: {status} ({len(self.checks)} outputs compared, random inputs + "
                f"{self.steps}-step sequence); worst {w.relative:.2e} relative ({w.max_abs:.2e} abs, scale "
                f"{w.scale:.3g}) at {w.case} / {w.output}; tolerance {self.tolerance:g}")


def compare(case: str, name: str, reference: np.ndarray, got: np.ndarray) -> ParityCheck:
    """Max abs difference of two arrays of the same shape, relative to the reference's magnitude."""
    reference = np.asarray(reference, dtype=np.float64)
    got = np.asarray(got, dtype=np.float64)
    if reference.shape != got.shape:
        raise ValueError(f"{case} / {name}: onnxruntime shape {got.shape} != torch shape {reference.shape}")
    diff = float(np.abs(reference - got).max()) if reference.size else 0.0
    scale = max(float(np.abs(reference).max()) if reference.size else 0.0, 1e-6)
    return ParityCheck(case, name, diff if np.isfinite(diff) else float("inf"), scale)


def _torch_dense(model: DetectorModule, feeds: Sequence[np.ndarray]) -> tuple[np.ndarray, ...]:
    graph = DenseGraph.of(model).eval()
    with torch.no_grad():
        return tuple(t.numpy() for t in graph(*(torch.from_numpy(np.asarray(f)) for f in feeds)))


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
    checks += [compare("random dense", n, ref, got[n]) for n, ref in zip(outs, _torch_dense(model, feeds),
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
    state = None
    checks = []
    for k, scan in enumerate(scans):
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
        checks += [compare(f"sequence step {k}", name, r.numpy(), ort[name]) for name, r in ref.items()]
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
