"""`tp eval`: ZOD / nuScenes-style metrics of predictions against ground truth.

Two modes: ``--gt GT.jsonl --pred PRED.jsonl`` scores box files; ``--model M --checkpoint C
--data synthetic`` runs the model over a registered dataset first (and can save both as JSONL).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from registry import first_error
from tp_plugin.cli.errors import CLIError, check_output

FILE_ARGS = ("gt", "pred")
MODEL_ARGS = ("model", "checkpoint", "weights", "data")


def register(sub: Any) -> None:
    p = sub.add_parser(
        "eval", help="evaluate detections against ground truth: NDS, mAP, ATE/ASE/AOE, range bins",
        description="Prints a table shaped like the TimePillars paper's Tables 3 and 4 and optionally "
                    "writes the metrics as JSON. Either score JSONL box files (--gt, --pred) or run a model "
                    "on a dataset (--model, --checkpoint, --data). Box files hold one box per line: "
                    '{"frame", "class", "x", "y", "z", "length", "width", "height", "yaw", "score"} '
                    '(score for predictions only; ground truth may carry "ignore": true).')
    files = p.add_argument_group("box files")
    files.add_argument("--gt", type=Path, metavar="GT.jsonl", help="ground-truth boxes")
    files.add_argument("--pred", type=Path, metavar="PRED.jsonl", help="predicted boxes with scores")
    files.add_argument("--gt-frames-only", action="store_true",
                       help="score only the prediction frames the ground truth lists (e.g. the keyframes of a "
                            "drive; a line {\"frame\": ID} lists a frame without boxes), leave the others out")
    model = p.add_argument_group("model inference")
    model.add_argument("--model", metavar="NAME", help="registered model (see `tp list`)")
    model.add_argument("--preset", metavar="NAME", help="model preset, e.g. tiny or zod-120m")
    weights = model.add_mutually_exclusive_group()
    weights.add_argument("--checkpoint", type=Path, metavar="FILE",
                         help="weights to load (.safetensors from tp train or save_weights)")
    weights.add_argument("--weights", metavar="NAME",
                         help="shipped pretrained weights (see `tp weights`); --model and --preset default to theirs")
    model.add_argument("--data", metavar="NAME", help="registered dataset, e.g. synthetic")
    model.add_argument("--data-preset", metavar="NAME", help="dataset preset, e.g. fast for synthetic, mini for zod")
    model.add_argument("--root", metavar="PATH", help="dataset folder of a dataset read from disk (zod)")
    model.add_argument("--split", default="val", help="dataset split (default val)")
    model.add_argument("--frames", type=int, default=32, metavar="N", help="frames to evaluate (default 32)")
    model.add_argument("--batch-size", type=int, default=1, metavar="B")
    model.add_argument("--device", default="cpu", help="torch device (default cpu)")
    model.add_argument("--score-threshold", type=float, nargs="+", default=[0.05], metavar="S",
                       help="score floor of the detections scored: one value, or one per class (Vehicle "
                            "VulnerableVehicle Pedestrian); default 0.05, low because AP integrates over scores")
    model.add_argument("--past-scans", type=int, default=10, metavar="K",
                       help="past scans a recurrent model (TimePillars) streams before each keyframe (default 10)")
    model.add_argument("--iou-threshold", type=float, default=0.2, metavar="T", help="NMS BEV IoU (default 0.2)")
    model.add_argument("--max-candidates", type=int, default=4096, metavar="K",
                       help="best-scoring cells per frame kept for NMS (default 4096)")
    model.add_argument("--top-k", type=int, default=500, metavar="K", help="boxes kept per frame (default 500)")
    model.add_argument("--save-gt", type=Path, metavar="GT.jsonl", help="write the ground truth used")
    model.add_argument("--save-pred", type=Path, metavar="PRED.jsonl", help="write the predictions")
    p.add_argument("--json", type=Path, default=None, metavar="OUT.json", help="also write the metrics as JSON")
    p.add_argument("--max-range", type=float, default=250.0, metavar="M",
                   help="evaluate boxes with 0 < BEV range <= M metres (default 250, as the ZOD devkit)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tp_plugin.eval.metrics import EvalSettings, evaluate
    from tp_plugin.eval.report import format_report, write_json

    if not args.max_range > 0:
        raise CLIError(f"--max-range must be > 0, got {args.max_range:g}")
    for opt in ("json", "save_gt", "save_pred"):
        if getattr(args, opt, None) is not None:
            check_output(getattr(args, opt), f"--{opt.replace('_', '-')}")
    model_mode = any(getattr(args, a, None) is not None for a in MODEL_ARGS)
    if args.root is not None and args.data is None:
        raise CLIError("--root names the folder of a --data dataset (e.g. --data zod --root PATH)")
    gt, pred = _run_model(args) if model_mode else _read_files(args)
    unmatched = [f for f in pred if f not in gt]
    if pred and len(unmatched) == len(pred):
        raise CLIError(f"no prediction frame appears in the ground truth (e.g. {unmatched[0]!r}): wrong files?")
    left_out = 0
    if args.gt_frames_only and unmatched:
        pred, left_out, unmatched = {f: b for f, b in pred.items() if f in gt}, len(unmatched), []
    try:
        result = evaluate(gt, pred, EvalSettings(max_range=args.max_range))
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    if args.json is not None:  # written before anything is printed: a reader that stops early (`| head`) loses nothing
        try:
            write_json(args.json, result)
        except OSError as exc:
            raise CLIError(f"--json: cannot write {args.json} ({exc.strerror or exc})") from None
    print(format_report(result))
    if unmatched:
        print(f"note: {len(unmatched)} prediction frame(s) are not in the ground truth; their predictions "
              "count as false positives (--gt-frames-only leaves them out)", file=sys.stderr)
    if left_out:
        print(f"note: --gt-frames-only: {left_out} prediction frame(s) not in the ground truth left out",
              file=sys.stderr)
    if args.json is not None:
        print(f"wrote {args.json}")
    return 0


def _read_files(args: argparse.Namespace) -> tuple[dict, dict]:
    from tp_plugin.eval.jsonl import JsonlError, read_boxes_jsonl

    missing = [f"--{a}" for a in FILE_ARGS if getattr(args, a) is None]
    if missing:
        raise CLIError(f"give --gt and --pred (missing {', '.join(missing)}), or --model, --checkpoint and --data")
    try:
        gt = read_boxes_jsonl(args.gt, "gt")
        pred = read_boxes_jsonl(args.pred, "pred")
    except JsonlError as exc:
        raise CLIError(str(exc)) from None
    if not gt:
        raise CLIError(f"{args.gt}: no ground-truth boxes")
    return gt, pred


def _run_model(args: argparse.Namespace) -> tuple[dict, dict]:
    from tp_plugin.eval.inference import predict_frames
    from tp_plugin.eval.jsonl import write_boxes_jsonl
    from tp_plugin.postprocess.pipeline import PostprocessConfig

    clash = [f"--{a}" for a in FILE_ARGS if getattr(args, a) is not None]
    if args.gt_frames_only:
        clash.append("--gt-frames-only")
    if clash:
        raise CLIError(f"{', '.join(clash)} cannot be combined with --model/--checkpoint/--data")
    if args.weights is not None and args.data is None:
        raise CLIError("model evaluation with --weights needs --data (missing --data)")
    missing = [f"--{a}" for a in ("model", "checkpoint", "data") if getattr(args, a) is None]
    if args.weights is None and missing:
        raise CLIError(f"model evaluation needs --model, --checkpoint and --data (missing {', '.join(missing)}), "
                       "or --weights NAME and --data")
    if args.frames < 1 or args.batch_size < 1:
        raise CLIError(f"--frames and --batch-size must be >= 1, got {args.frames} and {args.batch_size}")
    if args.past_scans < 0:
        raise CLIError(f"--past-scans must be >= 0, got {args.past_scans}")
    try:
        post = PostprocessConfig(score_threshold=tuple(args.score_threshold) if len(args.score_threshold) > 1
                                 else args.score_threshold[0], iou_threshold=args.iou_threshold,
                                 max_candidates=args.max_candidates, top_k=args.top_k)
    except ValueError as exc:
        raise CLIError(f"post-processing options: {first_error(exc)}") from None
    device = check_device(args.device)
    model = load_model(args, "tp eval")
    dataset = _build_dataset(args, model)
    count = min(args.frames, len(dataset))
    print(f"running {args.model}{'/' + args.preset if args.preset else ''} on {count} {args.data} "
          f"{args.split} frame(s) ...", file=sys.stderr)
    skipped: list[str] = []
    from .progress import counting

    with counting(count, "tp eval") as progress:
        gt, pred = predict_frames(model, readable_frames(dataset, count, skipped), post, args.batch_size, device,
                                  progress=progress, past_scans=args.past_scans)
    if skipped:
        print(f"note: skipped {len(skipped)} unreadable frame(s) of {count}: {'; '.join(skipped[:3])}"
              f"{' ...' if len(skipped) > 3 else ''}", file=sys.stderr)
    if not gt:
        raise CLIError(f"none of the {count} {args.data} frame(s) could be read")
    saved = []
    for target, boxes in ((args.save_gt, gt), (args.save_pred, pred)):
        if target is not None:
            write_boxes_jsonl(target, boxes)
            saved.append(target)
    for target in saved:  # both files are written before either line is printed
        print(f"wrote {target}")
    return gt, pred


def check_device(name: str) -> Any:
    """The torch device `name` (a `--device` value); CLIError when unknown or CUDA is not available."""
    import torch

    try:
        device = torch.device(name)
    except RuntimeError:
        raise CLIError(f"--device: unknown torch device {name!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise CLIError("--device cuda: no CUDA device is available")
    return device


def load_model(args: argparse.Namespace, command: str) -> Any:
    """The model of `--weights NAME` (its model and preset filled into args), or of `--model [--preset]` with
    `--checkpoint` loaded; CLIError when it fails or the model is not a detector `command` can run."""
    from tp_plugin.eval.inference import supports_inference
    from tp_plugin.models.weights import CheckpointError, load_weights

    if args.weights is not None:
        from .weights_cmd import build, resolve

        entry = resolve(args.weights, args.model, args.preset)
        args.model, args.preset = entry.model, entry.preset
        model = build(entry)
    else:
        model = _build_model(args)
    if not supports_inference(model):
        raise CLIError(f"model {args.model!r} does not implement the detector contract: {command} cannot run it")
    if args.weights is None:
        try:
            load_weights(model, args.checkpoint)
        except CheckpointError as exc:
            raise CLIError(str(exc)) from None
    return model


def _build_model(args: argparse.Namespace) -> Any:
    from registry import ConfigError, RegistryError
    from tp_plugin import registries
    from tp_plugin.models.weights import saved_model_config

    registries.load_builtins()
    try:
        reg = registries.MODELS
        saved = None if args.preset else saved_model_config(args.checkpoint, args.model)
        if saved is not None:
            return reg.build(saved)
        cfg = reg.preset_config(args.model, args.preset) if args.preset else reg.default_config(args.model)
        return reg.build(cfg)
    except (RegistryError, ConfigError) as exc:
        raise CLIError(first_error(exc)) from None


def _build_dataset(args: argparse.Namespace, model: Any) -> Any:
    """The dataset, limited to the model's BEV grid where the dataset has x_range / y_range."""
    import tp_plugin.data.synthetic  # noqa: F401  (registers the synthetic dataset)
    from registry import ConfigError, RegistryError
    from tp_plugin import registries

    reg = registries.DATASETS
    try:
        cfg = reg.preset_config(args.data, args.data_preset) if args.data_preset else reg.default_config(args.data)
        overrides = {"split": args.split, "num_frames": args.frames,
                     "x_range": list(model.grid.x_range), "y_range": list(model.grid.y_range)}
        if args.root is not None:
            if "root" not in cfg:
                raise CLIError(f"--root: dataset {args.data!r} is not read from a folder")
            overrides["root"] = args.root
        cfg.update({k: v for k, v in overrides.items() if k in cfg})
        return reg.build(cfg)
    except (RegistryError, ConfigError) as exc:
        raise CLIError(first_error(exc)) from None


def readable_frames(dataset: Any, count: int, skipped: list[str]) -> Iterator[Any]:
    """Frames 0 .. count-1 of `dataset`; one that cannot be read (FrameError) is left out, its message
    appended to `skipped`."""
    from tp_plugin.data.types import FrameError

    for i in range(count):
        try:
            yield dataset[i]
        except FrameError as exc:
            skipped.append(str(exc))

