"""`tp viz`: a bird's-eye-view PNG of a keyframe with its past scans and boxes.

    tp viz --data synthetic [--split val] [--index I] [--pred PRED.jsonl] [--gt GT.jsonl] --out FILE.png
    tp viz --data zod --root PATH [--data-preset mini] [--split val] [--index I] --out FILE.png
    tp viz --scans FOLDER [--index I] [--sensor-height H | --extrinsic E.json] [--pred ...] --out FILE.png
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import deque
from typing import TYPE_CHECKING, Any, Literal

from .errors import CLIError, check_output

if TYPE_CHECKING:
    from tp_plugin.data.types import Boxes, Scan

_Source = tuple["Scan", list["Scan"], "Boxes | None", str]
DEFAULT_SPLIT = "val"
"""The split drawn without --split: the one `tp run --data synthetic` streams and `tp eval` scores."""


def register(sub: Any) -> None:
    p = sub.add_parser("viz", help="draw a BEV PNG of a keyframe: points, past scans, boxes",
                       description="Draw a bird's-eye view of a keyframe, its past scans and its boxes.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="NAME", help="a registered dataset, e.g. synthetic")
    src.add_argument("--scans", metavar="FOLDER", help="a recorded drive: .npy scans + poses.jsonl")
    p.add_argument("--index", type=int, default=0, help="frame (or usable scan) index, default 0")
    p.add_argument("--split", default=None, help=f"dataset split: train, val or test (default {DEFAULT_SPLIT}, "
                   "as tp run and tp eval)")
    p.add_argument("--seed", type=int, default=None, help="dataset seed")
    p.add_argument("--data-preset", default=None, metavar="NAME",
                   help="dataset preset, e.g. fast (cheap LiDAR) or paper for synthetic, mini for zod")
    p.add_argument("--preset", dest="data_preset", default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # old name
    p.add_argument("--root", default=None, metavar="PATH", help="--data zod: the dataset folder")
    p.add_argument("--past", type=int, default=None, help="past scans to draw (default: all the frame has; "
                   "10 for --scans)")
    p.add_argument("--pred", metavar="PRED.jsonl", help="predictions to draw (dashed)")
    p.add_argument("--gt", metavar="GT.jsonl", help="ground truth to draw instead of the dataset's")
    p.add_argument("--min-score", type=float, default=0.0, help="hide predictions below this score")
    p.add_argument("--color", choices=("height", "age"), default="height", help="colour points by")
    p.add_argument("--x-range", type=float, nargs=2, default=(-10.0, 120.0), metavar=("MIN", "MAX"))
    p.add_argument("--y-range", type=float, nargs=2, default=(-40.0, 40.0), metavar=("MIN", "MAX"))
    p.add_argument("--sensor-height", type=float, default=None,
                   help="--scans in a sensor frame: mount height above the ground, metres")
    p.add_argument("--extrinsic", metavar="E.json", help="--scans: ego <- sensor 4x4 as JSON")
    p.add_argument("--out", required=True, metavar="FILE.png", help="where to write the PNG")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = check_output(args.out, "--out")
    if out.suffix.lower() != ".png":
        raise CLIError(f"--out must name a .png file, got {args.out!r}")
    if args.past is not None and args.past < 0:
        raise CLIError(f"--past must be >= 0, got {args.past}")
    for flag, pair in (("--x-range", args.x_range), ("--y-range", args.y_range)):
        if not (math.isfinite(pair[0]) and math.isfinite(pair[1]) and pair[0] < pair[1]):
            raise CLIError(f"{flag} needs finite MIN < MAX, got {pair[0]:g} {pair[1]:g}")
    if not 0.0 <= args.min_score <= 1.0:
        raise CLIError(f"--min-score must be in [0, 1], got {args.min_score:g}")
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise CLIError("tp viz needs matplotlib: pip install 'tp-plugin[viz]'") from None
    if args.data is not None:
        key, past, gt, frame_id = _from_dataset(args)
    else:
        key, past, gt, frame_id = _from_drive(args)
    if args.gt:
        gt = _boxes_for(args.gt, "gt", frame_id)
    pred = _boxes_for(args.pred, "pred", frame_id) if args.pred else None
    from tp_plugin.viz import render_bev

    title = f"{frame_id}: keyframe + {len(past)} past scans, {len(key.points)} key points"
    if gt is not None:
        title += f", {len(gt)} boxes ({int(gt.ignore.sum())} ignored)"
    if pred is not None:
        title += f", {len(pred)} predictions"
    try:
        render_bev(out, key, past, gt, pred, color_by=args.color, x_range=tuple(args.x_range),
                   y_range=tuple(args.y_range), min_score=args.min_score, title=title)
    except OSError as exc:
        raise CLIError(f"cannot write {out}: {exc.strerror or exc}") from None
    print(f"wrote {out} ({title})")
    return 0


def _from_dataset(args: argparse.Namespace) -> _Source:
    """The keyframe, its past scans (newest first), its boxes and its id from a registered dataset."""
    from registry import ConfigError
    from tp_plugin import registries

    if args.sensor_height is not None or args.extrinsic:
        raise CLIError("--sensor-height and --extrinsic apply to --scans only")
    registries.load_builtins()
    reg = registries.DATASETS
    cfg = reg.preset_config(args.data, args.data_preset) if args.data_preset else reg.default_config(args.data)
    if "split" in cfg:
        cfg["split"] = DEFAULT_SPLIT
    for key in ("split", "seed", "root"):
        value = getattr(args, key)
        if value is not None:
            if key not in cfg:
                raise CLIError(f"dataset {args.data!r} has no {key} option")
            cfg[key] = value
    if args.past is not None and "num_past" in cfg:
        cfg["num_past"] = args.past  # render no more scans than are drawn; the keyframe stays the same
    try:
        ds = reg.build(cfg)
    except ConfigError as exc:
        raise CLIError(str(exc).replace("\n", "; ")) from None
    if not -len(ds) <= args.index < len(ds):
        raise CLIError(f"--index {args.index} is out of range: the dataset has {len(ds)} frames")
    from tp_plugin.data.types import FrameError

    try:
        frame = ds[args.index]
    except FrameError as exc:
        raise CLIError(str(exc)) from None
    past = frame.past if args.past is None else frame.past[: args.past]
    return frame.key, past, frame.boxes, frame.frame_id


def _from_drive(args: argparse.Namespace) -> _Source:
    """The chosen scan of a recorded drive and the scans before it (no boxes: a drive has none)."""
    from tp_plugin.data.drive import DriveError, RecordedDrive, load_extrinsic

    if args.split or args.seed is not None or args.data_preset or args.root:
        raise CLIError("--split, --seed, --data-preset and --root apply to --data only")
    try:
        extrinsic = load_extrinsic(args.extrinsic) if args.extrinsic else None
        drive = RecordedDrive(args.scans, sensor_height=args.sensor_height, extrinsic=extrinsic)
    except (DriveError, ValueError) as exc:
        raise CLIError(str(exc)) from None
    want = 10 if args.past is None else args.past
    window: deque = deque(maxlen=want + 1)  # the chosen scan and the ones before it, no gap between
    count = 0
    note = lambda issue: print(f"tp viz: note: {issue}", file=sys.stderr)  # noqa: E731
    for count, item in enumerate(drive.scans(on_issue=note), start=1):
        if item.after_gap:
            window.clear()
        window.append(item)
        if count > args.index:
            break
    else:
        if count == 0:  # every scan unreadable, empty or all NaN: as `tp run` says
            raise CLIError(f"{args.scans}: no usable scans")
        raise CLIError(f"--index {args.index} is out of range: the drive has {count} readable scans")
    chosen = window[-1]
    past = [w.scan for w in reversed(list(window)[:-1])]
    return chosen.scan, past, None, chosen.frame_id


def _boxes_for(path: str, kind: Literal["gt", "pred"], frame_id: str) -> Boxes:
    """The boxes of one frame from a JSONL file (none, with a note, when the file lacks the frame)."""
    from tp_plugin.data.types import Boxes
    from tp_plugin.eval.jsonl import JsonlError, read_boxes_jsonl

    try:
        frames = read_boxes_jsonl(path, kind)
    except JsonlError as exc:
        raise CLIError(str(exc)) from None
    if frame_id not in frames:
        print(f"tp viz: note: {path} has no boxes for frame {frame_id!r}", file=sys.stderr)
        return Boxes.empty(with_score=kind == "pred")
    return frames[frame_id]
