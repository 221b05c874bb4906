"""The ship gate: export both graphs, lint dense.onnx for the target, write DIR only if it passes.

`export(model, out, target=...)` stages the export in a hidden sibling folder of ``out``, lints
``dense.onnx`` with the `constraints` linter, and on a pass writes ``manifest.json`` (model,
config, preset, opset, target, lint verdict and findings, sha256 of every file, versions) and
renames the folder onto ``out``. On a fail it removes the staging folder and raises the linter's
`LintError`, whose ``.report`` holds every finding: nothing is written to ``out``.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tp_plugin import __version__

from .graphs import DENSE_FILE, ENCODER_FILE, OPSET, ExportFailure, GraphSpec, export_graphs, is_recurrent
from .manifest import (
    RANGES_FILE,
    CalibrationRecord,
    CheckpointRef,
    ExportManifest,
    GraphIO,
    LintRecord,
    ParityRecord,
    RuntimeSpec,
    Versions,
    file_entries,
    sha256_file,
    shipped_files,
)
from .staging import StagedDir

if TYPE_CHECKING:
    from constraints import Report
    from tp_plugin.data.types import Scan
    from tp_plugin.models.protocol import DetectorModule

    from .quantize import CalibrationSpec

DEFAULT_TARGET = "orin-dla-trt10"
PARITY_STEPS = 10
"""Scans of the synthetic stream each precision check runs (the state carried through them)."""
ENCODER_TARGET = "gpu-trt10"
"""The encoder (scatter, gathers) is meant for the GPU; it is linted for this target, for the record only."""


class PrecisionError(ExportFailure):
    """A precision check failed: the graphs do not compute what the model computes within its tolerance."""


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
    aggregated into one encoder input (multi-frame models, with a time-lag column). `motion_gates`: what
    the host computes dense.onnx's gate maps from (models whose dense part is a `HostGatedDense`).
    """
    from tp_plugin.models.protocol import host_gates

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
        motion_gates=host_gates(model) if recurrent else None,
        subsample=getattr(model, "subsample", "random"),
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
    parity_steps: int = PARITY_STEPS,
    int8: CalibrationSpec | None = None,
    threads: int | None = None,
) -> ExportResult:
    """Export `model` to `out` if its dense graph passes `target`; raise constraints.LintError if not.

    `preset`, `checkpoint` and `weights` (the name of the shipped pretrained weights the checkpoint
    is, see `tp weights`) are recorded in the manifest (the checkpoint must already be loaded into
    `model`). `init_seed` says the weights are untrained, the model's random initialisation from
    that seed (`tp export` without --checkpoint or --weights): the manifest records
    ``"untrained": true`` and the seed. Raises DestinationError (staging) before any work if `out`
    cannot be written, ExportFailure if torch.onnx cannot export a graph, and KeyboardInterrupt on
    Ctrl-C; a raise leaves nothing behind.

    Precision checks (`parity_steps` > 0, over a synthetic stream of that many scans plus random inputs):
    FP32 onnxruntime against torch (tolerance 1e-4), the FP16 copy of dense.onnx against FP32 (refused
    for DLA targets beyond its tolerance: the DLA has no FP32), and with `int8` the Q/DQ graph against
    FP32. A failing check raises PrecisionError; every result is recorded in the manifest's ``parity``.
    `int8` replaces dense.onnx by the calibrated Q/DQ graph (see quantize.py), lints it with the INT8
    rules and ships its range file.
    """
    if init_seed is not None and (checkpoint is not None or weights is not None):
        raise ValueError("init_seed marks untrained weights; it cannot come with a checkpoint or weights")
    from constraints import lint

    from .parity import synthetic_scans

    name, config = model_identity(model)
    staged = StagedDir(out)
    with staged as staging:
        graphs = export_graphs(model, staging, opset=opset)
        report = lint(str(staging / DENSE_FILE), target=target, allow_gpu_fallback=allow_gpu_fallback)
        report = _renamed(report, DENSE_FILE)
        report.raise_for_verdict()  # LintError: the staging folder is removed on the way out
        encoder_report = _renamed(lint(str(staging / ENCODER_FILE), target=ENCODER_TARGET,
                                       allow_gpu_fallback=True), ENCODER_FILE)
        fields: dict[str, Any] = dict(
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
            graphs={file: GraphIO.model_validate(spec.to_dict()) for file, spec in graphs.items()},
            runtime=runtime_spec(model),
            package_version=__version__,
            versions=versions(),
            created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        )
        manifest = ExportManifest(files=file_entries(staging), **fields)
        manifest.write(staging)  # the FP32 folder: the runtime the checks and the calibration stream through
        # one synthetic stream (seed 1) for every check; the INT8 check runs on one scan at least
        scans = synthetic_scans(model, max(parity_steps, 1), seed=1) if parity_steps > 0 or int8 else []
        checks = (_precision_checks(model, staging, target, scans, threads, enforce_fp16=init_seed is None)
                  if parity_steps > 0 else [])
        if int8 is not None:
            calibration, report, int8_check = _quantize(staging, int8, target, allow_gpu_fallback, scans, threads)
            checks.append(int8_check)
            fields.update(precision="int8", calibration=calibration, lint=LintRecord.model_validate(
                lint_summary(report)))
        manifest = ExportManifest(files=file_entries(staging, shipped_files(int8 is not None)),
                                  parity=[ParityRecord.model_validate(c) for c in checks] if checks else None,
                                  **fields)
        failed = [c for c in manifest.parity or [] if not c.passed and c.enforced]
        if failed:
            from .precision import describe

            raise PrecisionError(f"refused: {describe(failed[0])}")
        manifest.write(staging)
        directory = staged.publish()
    return ExportResult(directory, manifest, report, encoder_report, graphs)


def _precision_checks(model: DetectorModule, folder: Path, target: str, scans: list[Scan], threads: int | None,
                      enforce_fp16: bool = True) -> list[dict[str, Any]]:
    """FP32 parity against torch, then the FP16 copy of dense.onnx against FP32.

    An FP16 fail refuses DLA targets for trained weights; untrained exports (random initialisation, for
    shapes, lint and latency) and GPU targets record it without refusing.
    """
    from constraints.targets import load_target

    from .parity import check_parity
    from .precision import (
        FP16_SCORE_TOLERANCE,
        FP16_TOLERANCE,
        compare_random,
        compare_streams,
        fp16_copy,
        fp32_record,
        variant_record,
    )

    fp32 = fp32_record(check_parity(model, folder, scans, threads=threads))
    with tempfile.TemporaryDirectory(prefix="tp-fp16-") as tmp:
        half = fp16_copy(folder / DENSE_FILE, Path(tmp) / DENSE_FILE)
        result = compare_random(folder, half, model, "fp16", threads=threads)
        result = compare_streams(folder, half, "fp16", [scans], threads=threads, result=result)
    fp16 = variant_record(result, len(scans), FP16_TOLERANCE, FP16_SCORE_TOLERANCE, None)
    if not (enforce_fp16 and load_target(target).is_dla):
        fp16["enforced"] = False  # recorded, not enforced: a GPU target can build FP32
    return [fp32, fp16]


def _quantize(folder: Path, spec: CalibrationSpec, target: str, allow_gpu_fallback: bool, scans: list[Scan],
              threads: int | None) -> tuple[CalibrationRecord, Report, dict[str, Any]]:
    """Calibrate and write the Q/DQ dense.onnx over the FP32 one, lint it, check it against FP32."""
    from constraints import lint

    from .precision import INT8_SCORE_TOLERANCE, INT8_STATE_DRIFT_TOLERANCE, compare_streams, variant_record
    from .quantize import quantize_dense

    with tempfile.TemporaryDirectory(prefix=".int8-", dir=folder) as tmp:  # same file system: os.replace
        work = Path(tmp)
        result = quantize_dense(folder, work, spec, threads=threads)
        compared = compare_streams(folder, result.graph, "int8", [scans], threads=threads)
        os.replace(result.graph, folder / DENSE_FILE)
        os.replace(result.ranges_file, folder / RANGES_FILE)
    report = _renamed(lint(str(folder / DENSE_FILE), target=target, allow_gpu_fallback=allow_gpu_fallback),
                      DENSE_FILE)
    report.raise_for_verdict()
    record = CalibrationRecord.model_validate({**spec.record(), "frames": result.frames, "state": result.state,
                                               "qdq_pairs": result.qdq_pairs, "aligned_groups": result.aligned_groups,
                                               "fp16_tensors": result.fp16_tensors})
    check = variant_record(compared, len(scans), None, INT8_SCORE_TOLERANCE,
                           INT8_STATE_DRIFT_TOLERANCE if compared.state_drift else None)
    return record, report, check


def _renamed(report: Report, name: str) -> Report:
    """The report with its model path shown as the shipped file name (not the staging folder)."""
    import dataclasses

    return dataclasses.replace(report, model=name)
