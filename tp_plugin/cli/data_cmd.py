"""`tp data ACTION`: write drive data in `tp run --scans` format. Actions are listed in ACTIONS.

`synthetic-drive` writes scenes of the synthetic world, `zod-to-scans` frames of ZOD (through the
devkit), one keyframe each: its past scans and the keyframe as `.npy` files, `poses.jsonl`,
`ground_truth.jsonl` with the keyframe's boxes and ignore flags, and `drive.json` (the layout is
tp_plugin.data.drive_writer's). `tp run --scans OUT` then streams it and `tp eval --gt-frames-only`
scores the keyframes.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from .errors import CLIError


def register(sub: Any) -> None:
    p = sub.add_parser("data", help="write drive data in `tp run --scans` format (synthetic drives)",
                       description="Writes folders of .npy scans + poses.jsonl that `tp run --scans` streams, "
                                   "with ground truth for `tp eval`.")
    actions = p.add_subparsers(dest="data_action", metavar="ACTION")
    for add in ACTIONS:
        add(actions)
    p.set_defaults(func=lambda args: _no_action(p))


def _no_action(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def register_synthetic_drive(actions: Any) -> None:
    p = actions.add_parser(
        "synthetic-drive", help="scenes of the synthetic world as a recorded drive, with keyframe ground truth",
        description="Writes FRAMES scenes of a split of the synthetic world as one recorded drive: per scene its "
                    "keyframe and the scans before it (oldest first), and ground_truth.jsonl with each keyframe's "
                    "boxes and the training evaluation's ignore flags (no point in any of the keyframe's "
                    "1 + num_past scans). `tp eval --gt-frames-only` then scores the keyframes only.")
    p.add_argument("--out", required=True, metavar="FOLDER", help="a new (or empty) folder to write")
    p.add_argument("--split", choices=["train", "val", "test"], default="test", help="world split (default test)")
    p.add_argument("--frames", type=int, default=20, metavar="N", help="scenes, one keyframe each (default 20)")
    p.add_argument("--scans-per-frame", type=int, default=3, metavar="S",
                   help="scans written per scene: the keyframe and S-1 past scans (default 3; 1 .. 1+num_past)")
    p.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    p.add_argument("--data-preset", choices=["paper", "fast", "v1"], default="paper",
                   help="the synthetic dataset preset: 'paper' (default; the world of the lite-120m training data: "
                        "mixed scene kinds and sensors), 'fast' (that world through one 32-beam LiDAR) or 'v1' "
                        "(the first world, on which the v1 weights were trained)")
    p.add_argument("--lidar", dest="data_preset", choices=["paper", "fast", "v1"], default=argparse.SUPPRESS,
                   help=argparse.SUPPRESS)  # the old name of --data-preset
    p.add_argument("--start", type=int, default=0, metavar="I", help="dataset index of the first scene (default 0)")
    p.add_argument("--quiet", action="store_true", help="no line per scene, only the summary")
    p.set_defaults(func=run_synthetic_drive)


def register_zod_to_scans(actions: Any) -> None:
    p = actions.add_parser(
        "zod-to-scans", help="ZOD frames (keyframe + past sweeps) as a recorded drive, with keyframe ground truth",
        description="Reads ZOD Frames through the official devkit and writes the chosen frames as one recorded "
                    "drive: per frame its past sweeps (chosen by time) and the keyframe in the ego frame, "
                    "poses.jsonl from the frame's ego motion, and ground_truth.jsonl with the keyframe's boxes "
                    "(classes mapped as the zod dataset maps them, unclear and other classes as ignore boxes).")
    p.add_argument("--root", required=True, metavar="PATH", help="ZOD dataset folder (trainval-frames-*.json, "
                   "single_frames/)")
    p.add_argument("--version", choices=["full", "mini"], default="full", help="devkit version (default full)")
    p.add_argument("--split", choices=["train", "val"], default="val", help="devkit split (default val)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--frame", dest="frame_ids", action="append", metavar="ID",
                       help="a ZOD frame id (repeat for several); default: the split's first --frames frames")
    which.add_argument("--frames", type=int, default=None, metavar="N",
                       help="the first N frames of the split, sorted by id (default 1)")
    p.add_argument("--past", type=int, default=10, metavar="K", help="past sweeps per frame (default 10, at most 10)")
    p.add_argument("--out", required=True, metavar="FOLDER", help="a new (or empty) folder to write")
    p.add_argument("--quiet", action="store_true", help="no line per frame, only the summary")
    p.set_defaults(func=run_zod_to_scans)


ACTIONS: tuple[Callable[[Any], None], ...] = (register_synthetic_drive, register_zod_to_scans)
"""One register(actions) per `tp data` action."""


# -- synthetic-drive ----------------------------------------------------------------------------
def run_synthetic_drive(args: argparse.Namespace) -> int:
    from tp_plugin.data.synthetic.config import MAX_FRAMES_PER_SPLIT

    out = _check_new_folder(Path(args.out), "--out")
    if args.frames < 1:
        raise CLIError(f"--frames must be >= 1, got {args.frames}")
    if args.seed < 0 or args.start < 0:
        raise CLIError(f"--seed and --start must be >= 0, got {args.seed} and {args.start}")
    if args.start + args.frames > MAX_FRAMES_PER_SPLIT:
        raise CLIError(f"--start + --frames must be <= {MAX_FRAMES_PER_SPLIT}, got {args.start + args.frames}")
    dataset = synthetic_dataset(args.data_preset, args.split, args.seed, args.start + args.frames)
    limit = 1 + dataset.settings.num_past
    if not 1 <= args.scans_per_frame <= limit:
        raise CLIError(f"--scans-per-frame must be in [1, {limit}] (the keyframe and up to num_past = "
                       f"{limit - 1} past scans), got {args.scans_per_frame}")

    from tp_plugin.data.drive_writer import DriveFrame

    indices = range(args.start, args.start + args.frames)

    def frames() -> Iterator[DriveFrame]:
        for index in indices:
            rendered = dataset.render(index).frame  # boxes with the ignore rule over all 1 + num_past scans
            scans = [*rendered.past[: args.scans_per_frame - 1][::-1], rendered.key]
            yield DriveFrame(rendered.frame_id, scans, rendered.boxes)

    s = dataset.settings
    description = {"source": "synthetic", "split": s.split, "seed": s.seed, "lidar": args.data_preset,
                   "start": args.start, "scans_per_frame": args.scans_per_frame,
                   "ignore_rule": f"a box with no point in any of the keyframe's 1 + num_past ({s.num_past}) scans",
                   "world": {k: v for k, v in dataset.config.items() if k != "num_frames"}}
    info = _write(out, frames(), description, args, "scene", len(indices))
    print(f"wrote {info['frames']} scene(s) ({info['scans']} scans, {info['boxes']} keyframe boxes, "
          f"{info['ignored']} ignored) to {out}")
    return 0


# -- zod-to-scans -------------------------------------------------------------------------------
def run_zod_to_scans(args: argparse.Namespace) -> int:
    from registry import ConfigError
    from tp_plugin.data.drive_writer import DriveFrame
    from tp_plugin.data.types import FrameError
    from tp_plugin.registries import DATASETS, load_builtins

    out = _check_new_folder(Path(args.out), "--out")
    if not 0 <= args.past <= 10:
        raise CLIError(f"--past must be in [0, 10] (ZOD records about 1 s of sweeps at 10 Hz), got {args.past}")
    if args.frames is not None and args.frames < 1:
        raise CLIError(f"--frames must be >= 1, got {args.frames}")
    load_builtins()
    cfg = {"type": "zod", "root": args.root, "version": args.version, "split": args.split, "num_past": args.past}
    try:
        dataset = DATASETS.build(cfg)
    except ConfigError as exc:
        raise CLIError(" ".join(str(exc).split())) from None
    indices = _zod_indices(dataset, args.frame_ids, args.frames or 1, args.split)

    def frames() -> Iterator[DriveFrame]:
        for index in indices:
            try:
                frame = dataset.frame(index)
            except FrameError as exc:
                raise CLIError(str(exc)) from None
            yield DriveFrame(frame.frame_id, [*frame.past[::-1], frame.key], frame.boxes)

    s = dataset.settings
    description = {"source": "zod", "root": str(Path(args.root).absolute()), "version": s.version, "split": s.split,
                   "past": s.num_past, "x_range": list(s.x_range), "y_range": list(s.y_range),
                   "class_map": dict(s.class_map),
                   "ignore_rule": "unclear objects of the three classes; every other class as a don't-care box "
                                  "of every class (the zod dataset's class_map)"}
    info = _write(out, frames(), description, args, "frame", len(indices))
    print(f"wrote {info['frames']} ZOD frame(s) ({info['scans']} scans, {info['boxes']} keyframe boxes, "
          f"{info['ignored']} ignored) to {out}")
    return 0


def _zod_indices(dataset: Any, frame_ids: list[str] | None, count: int, split: str) -> list[int]:
    """Dataset indices of the requested frame ids (zero-padded to six digits), or the first `count`."""
    if not frame_ids:
        return list(range(min(count, len(dataset))))
    position = {fid: i for i, fid in enumerate(dataset.ids)}
    indices = []
    for raw in frame_ids:
        fid = raw.strip().zfill(6)
        if fid not in position:
            raise CLIError(f"--frame {raw}: no frame {fid} in the {split} split ({len(dataset)} frames, e.g. "
                           f"{', '.join(dataset.ids[:3])})")
        indices.append(position[fid])
    return indices


def _write(out: Path, frames: Iterator[Any], description: dict[str, Any], args: argparse.Namespace, noun: str,
           total: int) -> dict[str, Any]:
    """write_drive with a line per frame unless --quiet, and one-line errors."""
    from tp_plugin.atomic import DestinationError
    from tp_plugin.data.drive_writer import write_drive

    def progress(k: int, frame: Any) -> None:
        if not args.quiet:
            points = sum(len(scan.points) for scan in frame.scans)
            print(f"{noun} {k + 1}/{total} {frame.frame_id}: {len(frame.scans)} scans, {points} points, "
                  f"{len(frame.boxes)} boxes ({int(frame.boxes.ignore.sum())} ignored)", flush=True)

    try:
        return write_drive(out, frames, description, progress)
    except DestinationError as exc:  # the folder changed since the check
        raise CLIError(f"--out: {exc}") from None
    except OSError as exc:
        raise CLIError(f"--out: cannot write {out} ({exc.strerror or exc})") from None


def _check_new_folder(out: Path, flag: str) -> Path:
    """`out` if it can become the drive folder: absent or an empty folder, in an existing folder."""
    from tp_plugin.atomic import DestinationError
    from tp_plugin.data.drive_writer import check_new_folder

    try:
        check_new_folder(out)
    except DestinationError as exc:
        raise CLIError(f"{flag}: {exc}") from None
    if not out.absolute().parent.is_dir():
        raise CLIError(f"{flag}: folder {out.absolute().parent} does not exist")
    return out


def synthetic_dataset(lidar: str, split: str, seed: int, num_frames: int) -> Any:
    """The synthetic dataset of a preset ("paper", "fast" or "v1"), as DATASETS builds it."""
    import tp_plugin.data.synthetic  # noqa: F401  (registers the synthetic dataset)
    from tp_plugin.registries import DATASETS, load_builtins

    load_builtins()
    cfg = {**DATASETS.preset_config("synthetic", lidar), "split": split, "seed": seed, "num_frames": num_frames}
    return DATASETS.build(cfg)


