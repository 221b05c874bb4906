"""`tp export MODEL --out DIR`: encoder.onnx + dense.onnx, linted for the target, shipped with a manifest.

Exit 0: DIR holds the two graphs and manifest.json. Exit 1: dense.onnx fails the target's lint;
the report is printed and nothing is written. Exit 2: bad input (one line on stderr). Exit 130:
interrupted (Ctrl-C), nothing written. Without --checkpoint or --weights the weights are the model's
random initialisation from `UNTRAINED_SEED` (so two such exports are identical), and the printout
and the manifest (``"untrained": true``) say so.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .errors import CLIError

UNTRAINED_SEED = 0
"""The torch seed of the random initialisation exported when no weights are given."""


def register(sub: Any) -> None:
    p = sub.add_parser(
        "export", help="export a model to ONNX (encoder.onnx + dense.onnx) through the DLA ship gate",
        description="Exports the two graphs with static shapes (batch 1), opset 18 and embedded weights, lints "
                    "dense.onnx for the target and writes DIR (graphs + manifest.json) only if it passes.")
    p.add_argument("model", help="registered model name (see `tp list`)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", default=None, help="a named preset, e.g. tiny or zod-120m")
    src.add_argument("--config", default=None, metavar="FILE", help="JSON config of the model ({'type': MODEL, ...})")
    weights = p.add_mutually_exclusive_group()
    weights.add_argument("--checkpoint", default=None, metavar="FILE",
                         help="weights to load (.safetensors from tp train or save_weights)")
    weights.add_argument("--weights", default=None, metavar="NAME",
                         help="shipped pretrained weights (see `tp weights`); the preset defaults to theirs")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (written only on a pass)")
    p.add_argument("--target", default=None, help="lint target of dense.onnx (default orin-dla-trt10)")
    p.add_argument("--allow-gpu-fallback", action="store_true",
                   help="let documented GPU fallbacks through (the linter's partition limits still apply)")
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (default 18, the lowest the encoder needs)")
    p.add_argument("--parity-steps", type=int, default=None, metavar="N",
                   help="scans of the synthetic stream the FP32, FP16 (and INT8) checks run (default 10; 0 skips "
                        "the checks and the manifest records none)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads for the checks and calibration")
    q = p.add_argument_group("INT8 (a calibrated Q/DQ dense.onnx)")
    q.add_argument("--int8", action="store_true", help="quantize dense.onnx to INT8 (Q/DQ), calibrated on --calib")
    q.add_argument("--calib", default=None, metavar="DATA",
                   help="'synthetic' (the synthetic world's train split) or a recorded drive folder (tp run --scans)")
    q.add_argument("--calib-frames", type=int, default=None, metavar="N", help="calibration frames (default 64)")
    q.add_argument("--calib-method", choices=["entropy", "percentile", "minmax"], default=None,
                   help="how tensor ranges come from the calibration data (default minmax)")
    q.add_argument("--calib-seed", type=int, default=None, help="seed of the synthetic calibration scenes (default 0)")
    q.add_argument("--int8-fp16", default=None, metavar="MODULES",
                   help="comma-separated submodules kept FP16 inside the INT8 graph (default motion: "
                        "TimePillars' motion compensation; e.g. motion,memory; 'none' quantizes everything)")
    q.add_argument("--int8-state", choices=["int8", "fp16"], default=None,
                   help="TimePillars' hidden state at the graph boundary: quantized, or kept FP16 (default fp16)")
    p.set_defaults(func=run)


def model_config(name: str, preset: str | None, config_file: str | None) -> dict[str, Any]:
    """The full config dict for MODEL from a preset, a JSON file, or the model's defaults."""
    from tp_plugin import registries

    registries.load_builtins()
    reg = registries.MODELS
    if config_file is None:
        return reg.preset_config(name, preset) if preset else reg.default_config(name)
    from .build import read_json

    cfg = read_json(config_file)
    if not isinstance(cfg, dict):
        raise CLIError(f"{config_file}: a model config must be a JSON object")
    cfg = dict(cfg)
    kind = cfg.setdefault("type", name)
    if kind != name:
        raise CLIError(f"{config_file}: config is for model {kind!r}, not {name!r}")
    return cfg


def load_checkpoint(model: Any, path: str | Path) -> None:
    """Load a .safetensors weights file strictly into model (load_weights); CLIError on any problem."""
    from tp_plugin.models.weights import CheckpointError, load_weights

    try:
        load_weights(model, path)
    except CheckpointError as exc:
        raise CLIError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from tp_plugin import registries
    from tp_plugin.export import DEFAULT_TARGET, OPSET, DestinationError
    from tp_plugin.export.staging import check_destination

    target = args.target or DEFAULT_TARGET
    opset = OPSET if args.opset is None else args.opset
    if opset < OPSET:
        raise CLIError(f"--opset {opset}: the encoder's scatter-max needs opset >= {OPSET}")
    import onnx.defs

    if opset > onnx.defs.onnx_opset_version():  # torch.onnx would silently emit its default opset instead
        raise CLIError(f"--opset {opset}: the installed onnx knows opsets up to {onnx.defs.onnx_opset_version()}")
    calib = calibration_spec(args)
    steps = 10 if args.parity_steps is None else args.parity_steps
    if steps < 0:
        raise CLIError(f"--parity-steps {steps}: must be >= 0")
    if args.threads is not None and args.threads < 1:
        raise CLIError(f"--threads {args.threads}: must be >= 1")
    out = Path(args.out)
    try:
        check_destination(out.absolute())
    except DestinationError as exc:
        raise CLIError(f"--out: {exc}") from None
    _check_target(target)
    if args.weights is not None:
        from .weights_cmd import build, resolve

        if args.config is not None:
            raise CLIError("--weights cannot be combined with --config (the weights' preset gives the config)")
        entry = resolve(args.weights, args.model, args.preset)
        args.preset = entry.preset
        model, checkpoint = build(entry), entry.path
    else:
        from tp_plugin.models.weights import saved_model_config

        saved = None if args.preset or args.config else saved_model_config(args.checkpoint, args.model)
        config = saved if saved is not None else model_config(args.model, args.preset, args.config)
        checkpoint = args.checkpoint
        if checkpoint:
            model = registries.MODELS.build(config)
            load_checkpoint(model, checkpoint)
        else:
            model = build_untrained(config)
    init_seed = None if checkpoint or args.weights else UNTRAINED_SEED
    what = f"{args.model}{f' ({args.preset})' if args.preset else ''}"
    doing = "exporting the two graphs, linting dense.onnx" + (", calibrating INT8" if calib else "")
    result = ship(model, out, target=target, allow_gpu_fallback=args.allow_gpu_fallback, preset=args.preset,
                  opset=opset, checkpoint=checkpoint, weights=args.weights, init_seed=init_seed,
                  progress=f"tp export: {what}: {doing} for {target}", parity_steps=steps, int8=calib,
                  threads=args.threads)
    print(format_result(result, args.model, args.preset))
    return 0


def calibration_spec(args: argparse.Namespace) -> Any:
    """The CalibrationSpec of --int8 and its --calib* flags (None without --int8); CLIError on a bad combination."""
    given = [f for f, v in (("--calib", args.calib), ("--calib-frames", args.calib_frames),
                            ("--calib-method", args.calib_method), ("--calib-seed", args.calib_seed),
                            ("--int8-state", args.int8_state), ("--int8-fp16", args.int8_fp16)) if v is not None]
    if not args.int8:
        if given:
            raise CLIError(f"{given[0]} needs --int8")
        return None
    if args.calib is None:
        raise CLIError("--int8 needs --calib DATA: 'synthetic' or a recorded drive folder")
    if args.calib != "synthetic" and not Path(args.calib).is_dir():
        raise CLIError(f"--calib {args.calib}: not 'synthetic' and not a folder")
    from tp_plugin.export.quantize import CalibrationError, CalibrationSpec

    values: dict[str, Any] = {"source": args.calib, "frames": args.calib_frames, "method": args.calib_method,
                              "seed": args.calib_seed, "state": args.int8_state}
    if args.int8_fp16 is not None:
        modules = [m.strip() for m in args.int8_fp16.split(",")]
        values["fp16_modules"] = () if modules == ["none"] else tuple(modules)
    try:
        return CalibrationSpec(**{k: v for k, v in values.items() if v is not None})
    except CalibrationError as exc:
        raise CLIError(str(exc)) from None


def build_untrained(config: dict[str, Any], seed: int = UNTRAINED_SEED) -> Any:
    """The model of `config` with its random initialisation drawn from `seed` (torch's global RNG is kept)."""
    import torch

    from tp_plugin import registries

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return registries.MODELS.build(config)


def ship(model: Any, out: str | Path, *, target: str | None = None, allow_gpu_fallback: bool = False,
         preset: str | None = None, opset: int | None = None, checkpoint: str | Path | None = None,
         weights: str | None = None, init_seed: int | None = None, progress: str | None = None,
         parity_steps: int | None = None, int8: Any = None, threads: int | None = None) -> Any:
    """export() through the ship gate, its refusals as CLIError: exit 1 on a lint fail or export failure.

    `progress`: the text of an elapsed-time line on stderr while it runs (a terminal only; see .progress).
    """
    from constraints.errors import LintError, TargetError
    from tp_plugin.export import DEFAULT_TARGET, OPSET, DestinationError, ExportFailure, export
    from tp_plugin.export.gate import PARITY_STEPS
    from tp_plugin.export.quantize import CalibrationError

    from .progress import elapsed

    target = target or DEFAULT_TARGET
    try:
        with elapsed(progress or "", quiet=progress is None):  # closed (line cleared) before a report prints
            return export(model, out, target=target, allow_gpu_fallback=allow_gpu_fallback, preset=preset,
                          opset=OPSET if opset is None else opset, checkpoint=checkpoint, weights=weights,
                          init_seed=init_seed, parity_steps=PARITY_STEPS if parity_steps is None else parity_steps,
                          int8=int8, threads=threads)
    except LintError as exc:
        from constraints.formats import report_to_text

        print(report_to_text(exc.report))
        raise CLIError(f"refused: dense.onnx fails {target} ({exc.report.counts()['error']} error(s)); "
                       f"nothing written to {out}", code=1) from None
    except (DestinationError, TargetError) as exc:
        raise CLIError(str(exc)) from None
    except ExportFailure as exc:
        raise CLIError(str(exc), code=1) from None
    except CalibrationError as exc:
        raise CLIError(str(exc)) from None


def _check_target(target: str) -> None:
    """CLIError naming the known targets unless `target` is one."""
    from constraints.errors import TargetError
    from constraints.targets import load_target

    try:
        load_target(target)
    except TargetError as exc:
        raise CLIError(str(exc)) from None


def format_result(result: Any, name: str, preset: str | None) -> str:
    """A few lines: where it went, each graph's I/O and size, the lint verdict."""

    def io(specs: list[Any]) -> str:
        return ", ".join(f"{t.name} {tuple(t.shape)}" for t in specs)

    m = result.manifest  # an ExportManifest
    weights = f" with weights {m.weights}" if m.weights else ""
    if m.untrained:
        weights = f" with UNTRAINED weights (random initialisation, seed {m.init_seed})"
    lines = [f"exported {name}{f' (preset {preset})' if preset else ''}{weights} to {result.directory}"]
    for file, spec in m.graphs.items():
        size = m.files[file].bytes / 1e6
        lines.append(f"  {file:<13} {io(spec.inputs)} -> {io(spec.outputs)}  [{size:.1f} MB, "
                     f"sha256 {m.files[file].sha256[:12]}]")
    counts = result.report.counts()
    lines.append(f"lint dense.onnx for {m.target}: {result.report.verdict} ({counts['error']} errors, "
                 f"{counts['warning']} warnings, {counts['info']} info)"
                 + (" with GPU fallback allowed" if m.allow_gpu_fallback else ""))
    if m.calibration is not None:
        c = m.calibration
        state = f", hidden state {c.state} at the graph boundary" if c.state else ""
        if c.fp16_tensors:
            state += f", {', '.join(c.fp16_modules)} kept FP16 ({c.fp16_tensors} tensors)"
        lines.append(f"INT8: dense.onnx is a Q/DQ graph ({c.qdq_pairs} Q/DQ pairs, {c.aligned_groups} range groups "
                     f"aligned), calibrated {c.method} on {c.frames} frames of {c.source}{state}; ranges in "
                     f"{c.ranges_file}")
    from tp_plugin.export.precision import describe

    lines += [f"parity {describe(r)}" for r in m.parity or []]
    lines.append(f"manifest: {result.directory / 'manifest.json'}")
    if m.untrained:
        lines.append("note: the weights are untrained (the manifest says \"untrained\": true): the graphs are for "
                     "checking shapes, lint and latency only; pass --checkpoint FILE or --weights NAME to ship a "
                     "trained model")
    return "\n".join(lines)

