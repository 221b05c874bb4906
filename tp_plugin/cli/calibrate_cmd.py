"""`tp calibrate`: fit the class scores of trained weights to their precision, and write calibrated weights.

A run folder (`tp calibrate runs/NAME`) reads its config.json (model, val_data) and best.safetensors and
writes calibrated.safetensors and calibration.json next to them; `--model/--checkpoint` (or `--weights`)
with `--data` calibrates any weights on a registered dataset. The method: tp_plugin.eval.calibration.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from tp_plugin.train.calibrate import CALIBRATED, REPORT, RunFolderError, check_run_folder

from .errors import CLIError, check_output
from .eval_cmd import check_device

DEFAULT_PAST_SCANS = 10
ROUNDS = 3  # tp_plugin.eval.calibration.ROUNDS (not imported: `tp calibrate --help` stays free of torch)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "calibrate", help="make class scores state precision (Platt per class, folded into the head's weights)",
        description="Runs the model over annotated frames, matches its detections to the ground truth as the "
                    "metrics do (2 m centre distance), fits one logistic map per class from score to precision "
                    "and folds it into the head's class conv: the calibrated weights are the same graph, so "
                    "export, lint and tp run take them as they are. Calibrate on the training world's val split, "
                    "never on the data you report on.")
    p.add_argument("run_dir", nargs="?", type=Path, metavar="RUN_DIR",
                   help="a tp train run folder: its model and val data, its best.safetensors")
    p.add_argument("--model", metavar="NAME", help="registered model (see `tp list`), with --checkpoint and --data")
    p.add_argument("--preset", metavar="NAME", help="model preset, e.g. lite-120m")
    weights = p.add_mutually_exclusive_group()
    weights.add_argument("--checkpoint", type=Path, metavar="FILE", help="weights to calibrate (.safetensors)")
    weights.add_argument("--weights", metavar="NAME", help="shipped pretrained weights (see `tp weights`)")
    p.add_argument("--data", metavar="NAME", help="registered dataset with ground truth, e.g. synthetic")
    p.add_argument("--data-preset", metavar="NAME", help="dataset preset")
    p.add_argument("--root", metavar="PATH", help="dataset folder of a dataset read from disk (zod)")
    p.add_argument("--split", default="val", help="dataset split (default val)")
    p.add_argument("--frames", type=int, default=60, metavar="N", help="annotated frames to fit on (default 60)")
    p.add_argument("--past-scans", type=int, default=DEFAULT_PAST_SCANS, metavar="K",
                   help="past scans a recurrent model streams before each keyframe (default 10; a RUN_DIR: its "
                        "eval.past_scans)")
    p.add_argument("--rounds", type=int, default=ROUNDS, metavar="R", help=f"fit-and-fold rounds (default {ROUNDS})")
    p.add_argument("--floor", type=float, default=0.05, metavar="S", help="lowest score fitted on (default 0.05)")
    p.add_argument("--out", type=Path, metavar="OUT.safetensors",
                   help="calibrated weights (default RUN_DIR/calibrated.safetensors)")
    p.add_argument("--json", type=Path, metavar="OUT.json", help="the fit and the reliability before and after "
                   "(default RUN_DIR/calibration.json, else OUT with .json)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.frames < 1 or args.rounds < 1 or args.past_scans < 0:
        raise CLIError(f"--frames and --rounds must be >= 1 and --past-scans >= 0, got {args.frames}, "
                       f"{args.rounds}, {args.past_scans}")
    if not 0 < args.floor < 1:
        raise CLIError(f"--floor must be in (0, 1), got {args.floor:g}")
    if args.run_dir is not None:
        _check_run_args(args)
    else:
        _check_flag_args(args)
    args.json = args.json or args.out.with_suffix(".json")
    if args.json.resolve() == args.out.resolve():
        raise CLIError(f"--json and --out are the same file ({args.out}): the report would overwrite the weights")
    check_output(args.out, "--out")
    check_output(args.json, "--json")
    check_device(args.device)
    result = _calibrate_run_dir(args) if args.run_dir is not None else _calibrate_flags(args)
    print(format_result(result))
    print(f"wrote {args.out}")
    print(f"wrote {args.json}")
    return 0


def format_result(result: Any) -> str:
    """A table: per class the fitted map and, before -> after, boxes (true ones) at 0.3 and 0.5 and the ECE."""
    rows = [f"{'class':<18} {'objects':>7} {'slope':>6} {'offset':>7}  {'boxes at 0.3 (true)':>24}  "
            f"{'boxes at 0.5 (true)':>22}  {'ECE':>14}"]
    for c, b, a in zip(result.classes, result.before, result.after, strict=True):
        fit = f"{c.slope:6.3f} {c.offset:+7.3f}" if c.fitted else f"{'(too few detections)':>14}"
        rows.append(f"{c.name:<18} {b.objects:7d} {fit}  {_pair(b.at_03, b.true_at_03, a.at_03, a.true_at_03):>24}  "
                    f"{_pair(b.at_05, b.true_at_05, a.at_05, a.true_at_05):>22}  {b.ece:5.3f} -> {a.ece:5.3f}")
    return "\n".join(rows)


def _pair(n0: int, t0: int, n1: int, t1: int) -> str:
    return f"{n0} ({t0}) -> {n1} ({t1})"


def _check_run_args(args: argparse.Namespace) -> None:
    """Checks of the RUN_DIR mode before any work; fills the default outputs."""
    clash = [f"--{a.replace('_', '-')}" for a in ("model", "preset", "checkpoint", "weights", "data", "data_preset",
                                                   "root") if getattr(args, a) is not None]
    if clash:
        raise CLIError(f"RUN_DIR brings its own model and data: drop {', '.join(clash)}")
    try:
        check_run_folder(args.run_dir)
    except RunFolderError as exc:
        raise CLIError(str(exc)) from None
    args.out = args.out or args.run_dir / CALIBRATED
    args.json = args.json or args.run_dir / REPORT


def _check_flag_args(args: argparse.Namespace) -> None:
    """Checks of the --model/--weights mode before any work."""
    if args.root is not None and args.data is None:
        raise CLIError("--root names the folder of a --data dataset (e.g. --data zod --root PATH)")
    if args.data is None or (args.weights is None and (args.model is None or args.checkpoint is None)):
        raise CLIError("give a RUN_DIR, or --model, --checkpoint and --data (or --weights NAME and --data)")
    if args.out is None:
        raise CLIError("give --out OUT.safetensors (RUN_DIR/calibrated.safetensors is the default only for a RUN_DIR)")


def _calibrate_run_dir(args: argparse.Namespace) -> Any:
    from tp_plugin.train.calibrate import calibrate_run

    try:
        _, result = calibrate_run(args.run_dir, frames=args.frames, floor=args.floor, rounds=args.rounds,
                                  device=args.device, out=args.out, report_path=args.json,
                                  past_scans=None if args.past_scans == DEFAULT_PAST_SCANS else args.past_scans,
                                  progress=lambda line: print(line, file=sys.stderr))
    except ValueError as exc:  # a RunFolderError, or a model these frames cannot calibrate
        raise CLIError(str(exc)) from None
    except OSError as exc:
        raise CLIError(f"cannot write {exc.filename or args.out} ({exc.strerror or exc})") from None
    return result


def _calibrate_flags(args: argparse.Namespace) -> Any:
    from tp_plugin.eval.calibration import calibrate, save_calibrated

    model, frames, source = _from_flags(args)
    print(f"calibrating {source} on {len(frames)} annotated frame(s) ...", file=sys.stderr)
    try:
        result = calibrate(model, frames, past_scans=args.past_scans, floor=args.floor, rounds=args.rounds,
                           device=args.device, progress=lambda line: print(line, file=sys.stderr))
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    report = {"source": source, "split": args.split, **result.to_json()}
    try:
        save_calibrated(model, report, args.out, args.json)
    except OSError as exc:
        raise CLIError(f"cannot write {exc.filename or args.out} ({exc.strerror or exc})") from None
    return result


def _from_flags(args: argparse.Namespace) -> tuple[Any, list[Any], str]:
    from .eval_cmd import _build_dataset, load_model, readable_frames

    model = load_model(args, "tp calibrate")
    source = f"weights {args.weights}" if args.weights is not None else f"{args.checkpoint}"
    dataset = _build_dataset(args, model)
    count = min(args.frames, len(dataset))
    skipped: list[str] = []
    frames = list(readable_frames(dataset, count, skipped))
    if not frames:
        raise CLIError(f"none of the {count} {args.data} frame(s) could be read")
    return model, frames, source
