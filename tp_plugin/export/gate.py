"""The ship gate: export both graphs, lint dense.onnx for the target, write DIR only if it passes.

`export(model, out, target=...)` stages the export in a hidden sibling folder of ``out``, lints
``dense.onnx`` with the `constraints` linter, and on a pass writes ``manifest.json`` (model,
config, preset, opset, target, lint verdict and findings, sha256 of every file, versions) and
renames the folder onto ``out``. On a fail it removes the staging folder and raises the linter's
`LintError`, whose ``.report`` holds every finding: nothing is written to ``out``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tp_plugin import __version__

from .graphs import DENSE_FILE, ENCODER_FILE, OPSET, GraphSpec, export_graphs, is_recurrent
from .manifest import (
    CheckpointRef,
    ExportManifest,
    GraphIO,
    LintRecord,
    RuntimeSpec,
    Versions,
    file_entries,
    sha256_file,
)
from .staging import StagedDir

if TYPE_CHECKING:
    from constraints import Report
    from tp_plugin.models.protocol import DetectorModule

DEFAULT_TARGET = "orin-dla-trt10"
ENCODER_TARGET = "gpu-trt10"
"""The encoder (scatter, gathers) is meant for the GPU; it is linted for this target, for the record only."""


@dataclass(frozen=True)
class ExportResult:
    """What a passing export wrote: the directory, its manifest and the dense graph's lint report."""

    directory: Path
    manifest: ExportManifest
    report: Report
    encoder_report: Report | None
    graphs: dict[str, GraphSpec]


def model_identity(model: object) -> tuple[str, dict[str, Any] | None]:
    """(registered name, full config) of a registry-built model; (class name, None) otherwise."""
    config = getattr(model, "config", None)
    if isinstance(config, dict) and isinstance(config.get("type"), str):
        return config["type"], dict(config)
    return type(model).__name__, None


def runtime_spec(model: DetectorModule) -> RuntimeSpec:
    """What the streaming runtime needs besides the graphs: grids, N_t, point columns, the state mode.

    `state`: "none" (single pass), "hidden" (h_new is fed back as h_prev with the next scan's ego
    map) or "window" (TimePillars' `preprocessing` motion: the last `window` clouds, moved into the
    current frame, run through the graphs from a zero state every frame). `input_scans` scans are
    aggregated into one encoder input (multi-frame models, with a time-lag column).
    """
    stateful = model if is_recurrent(model) else None
    recurrent = stateful is not None
    window = model.state_kind == "window"
    return RuntimeSpec(
        grid=model.grid,
        head_grid=model.head_grid,
        n_points=int(model.n_points),
        point_dims=int(model.point_dims),
        input_scans=1 if recurrent else int(model.num_scans),
        time_lag=int(model.point_dims) == 5,
        recurrent=recurrent,
        state="window" if window else ("hidden" if recurrent else "none"),
        state_shape=[int(n) for n in stateful.zero_state(1).shape] if stateful is not None else None,
        memory_grid=stateful.memory_grid if stateful is not None else None,
        window=int(model.num_scans) if window else None,
    )


def lint_summary(report: Report) -> dict[str, Any]:
    """The manifest's record of one lint run: verdict, counts, the linter's summary and every finding."""
    return {
        "target": report.target,
        "verdict": report.verdict,
        "counts": report.counts(),
        "summary": report.summary.to_dict(),
        "table_version": report.table_version,
        "findings": [{k: f.to_dict()[k] for k in ("rule", "severity", "node", "op_type", "message")}
                     for f in report.findings],
    }


def versions() -> Versions:
    """The versions an export records (tp-plugin, torch, onnx, onnxruntime)."""
    import onnx
    import onnxruntime
    import torch

    return Versions.model_validate({"tp-plugin": __version__, "torch": torch.__version__, "onnx": onnx.__version__,
                                    "onnxruntime": onnxruntime.__version__})


def export(
    model: DetectorModule,
    out: str | os.PathLike[str],
    *,
    target: str = DEFAULT_TARGET,
    allow_gpu_fallback: bool = False,
    preset: str | None = None,
    opset: int = OPSET,
    checkpoint: str | os.PathLike[str] | None = None,
    weights: str | None = None,
    init_seed: int | None = None,
) -> ExportResult:
    """Export `model` to `out` if its dense graph passes `target`; raise constraints.LintError if not.

    `preset`, `checkpoint` and `weights` (the name of the shipped pretrained weights the checkpoint
    is, see `tp weights`) are recorded in the manifest (the checkpoint must already be loaded into
    `model`). `init_seed` says the weights are untrained, the model's random initialisation from
    that seed (`tp export` without --checkpoint or --weights): the manifest records
    ``"untrained": true`` and the seed. Raises DestinationError (staging) before any work if `out`
    cannot be written, ExportFailure if torch.onnx cannot export a graph, and KeyboardInterrupt on
    Ctrl-C; a raise leaves nothing behind.
    """
    if init_seed is not None and (checkpoint is not None or weights is not None):
        raise ValueError("init_seed marks untrained weights; it cannot come with a checkpoint or weights")
    from constraints import lint

    name, config = model_identity(model)
    staged = StagedDir(out)
    with staged as staging:
        graphs = export_graphs(model, staging, opset=opset)
        report = lint(str(staging / DENSE_FILE), target=target, allow_gpu_fallback=allow_gpu_fallback)
        report = _renamed(report, DENSE_FILE)
        report.raise_for_verdict()  # LintError: the staging folder is removed on the way out
        encoder_report = _renamed(lint(str(staging / ENCODER_FILE), target=ENCODER_TARGET,
                                       allow_gpu_fallback=True), ENCODER_FILE)
        manifest = ExportManifest(
            model=name,
            preset=preset,
            config=config,
            checkpoint=None if checkpoint is None else CheckpointRef(
                file=Path(checkpoint).name, sha256=sha256_file(checkpoint)),
            weights=weights,
            untrained=init_seed is not None,
            init_seed=init_seed,
            opset=opset,
            target=target,
            allow_gpu_fallback=allow_gpu_fallback,
            lint=LintRecord.model_validate(lint_summary(report)),
            encoder_lint=LintRecord.model_validate(lint_summary(encoder_report)),
            files=file_entries(staging),
            graphs={file: GraphIO.model_validate(spec.to_dict()) for file, spec in graphs.items()},
            runtime=runtime_spec(model),
            package_version=__version__,
            versions=versions(),
            created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        )
        manifest.write(staging)
        directory = staged.publish()
    return ExportResult(directory, manifest, report, encoder_report, graphs)


def _renamed(report: Report, name: str) -> Report:
    """The report with its model path shown as the shipped file name (not the staging folder)."""
    import dataclasses

    return dataclasses.replace(report, model=name)
