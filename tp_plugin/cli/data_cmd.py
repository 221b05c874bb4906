"""`tp data ACTION`: write drive data in `tp run --scans` format. Actions are listed in ACTIONS.

`synthetic-drive` writes scenes of the synthetic world as a recorded drive, one scene per keyframe:

    OUT/<frame id>-past02.npy, <frame id>-past01.npy, <frame id>.npy   float32 (N, 4) scans, oldest first
    OUT/poses.jsonl          file, timestamp, pose (world <- ego) per scan; scene k starts at 100 k s,
                             so `tp run` resets its state between scenes (time gap)
    OUT/ground_truth.jsonl   each keyframe's boxes under its frame id (the stem `tp run` gives its
                             detections), with the training evaluation's ignore flags; a keyframe with
                             no box is a frame-only line
    OUT/drive.json           what was written: split, seed, frames, scans per frame, lidar, world config

The folder is built next to OUT and renamed into place at the end, so OUT is complete or absent.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .errors import CLIError

DRIVE_FORMAT = 1
SCENE_SPACING_S = 100.0
"""Seconds between the first scans of consecutive scenes: far beyond any break policy's time gap."""

DRIVE_FILE, GT_FILE = "drive.json", "ground_truth.jsonl"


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
    p.add_argument("--lidar", choices=["paper", "fast"], default="paper",
                   help="128-beam 'paper' LiDAR (default; the lite-120m training data) or the 32-beam 'fast' one "
                        "(the synthetic 'fast' preset, as tp eval --data-preset fast)")
    p.add_argument("--start", type=int, default=0, metavar="I", help="dataset index of the first scene (default 0)")
    p.add_argument("--quiet", action="store_true", help="no line per scene, only the summary")
    p.set_defaults(func=run_synthetic_drive)


ACTIONS: tuple[Callable[[Any], None], ...] = (register_synthetic_drive,)
"""One register(actions) per `tp data` action; a new action (e.g. zod-to-scans) adds its function here."""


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
    dataset = synthetic_dataset(args.lidar, args.split, args.seed, args.start + args.frames)
    limit = 1 + dataset.settings.num_past
    if not 1 <= args.scans_per_frame <= limit:
        raise CLIError(f"--scans-per-frame must be in [1, {limit}] (the keyframe and up to num_past = "
                       f"{limit - 1} past scans), got {args.scans_per_frame}")

    def progress(k: int, frame_id: str, points: int, boxes: Any) -> None:
        if not args.quiet:
            print(f"scene {k + 1}/{args.frames} {frame_id}: {args.scans_per_frame} scans, {points} points, "
                  f"{len(boxes)} boxes ({int(boxes.ignore.sum())} ignored)", flush=True)

    try:
        info = write_synthetic_drive(dataset, out, range(args.start, args.start + args.frames),
                                     args.scans_per_frame, lidar=args.lidar, progress=progress)
    except OSError as exc:
        raise CLIError(f"--out: cannot write {out} ({exc.strerror or exc})") from None
    print(f"wrote {info['frames']} scene(s) ({info['scans']} scans, {info['boxes']} keyframe boxes, "
          f"{info['ignored']} ignored) to {out}")
    return 0


def _check_new_folder(out: Path, flag: str) -> Path:
    """`out` if it can become the drive folder: absent or an empty folder, in an existing folder."""
    if out.exists() and not out.is_dir():
        raise CLIError(f"{flag}: {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        raise CLIError(f"{flag}: {out} is not empty; name a new or empty folder")
    if not out.absolute().parent.is_dir():
        raise CLIError(f"{flag}: folder {out.absolute().parent} does not exist")
    return out


def synthetic_dataset(lidar: str, split: str, seed: int, num_frames: int) -> Any:
    """The synthetic dataset of a LiDAR preset ("paper" or "fast"), as DATASETS builds it."""
    import tp_plugin.data.synthetic  # noqa: F401  (registers the synthetic dataset)
    from tp_plugin.registries import DATASETS, load_builtins

    load_builtins()
    cfg = {**DATASETS.preset_config("synthetic", lidar), "split": split, "seed": seed, "num_frames": num_frames}
    return DATASETS.build(cfg)


def scan_names(frame_id: str, scans_per_frame: int) -> list[str]:
    """File names of a scene's scans, oldest first: `<id>-pastKK.npy` ..., then the keyframe `<id>.npy`."""
    return [f"{frame_id}-past{back:02d}.npy" if back else f"{frame_id}.npy"
            for back in range(scans_per_frame - 1, -1, -1)]


def write_synthetic_drive(dataset: Any, out: Path, indices: Sequence[int], scans_per_frame: int, *,
                          lidar: str, progress: Callable[[int, str, int, Any], None] | None = None) -> dict[str, Any]:
    """Write scenes `indices` of `dataset` as a drive folder `out` (see the module docstring); drive.json's data.

    Ground truth is `dataset.render(i)`'s keyframe boxes, so the ignore rule is the dataset's own over
    the keyframe's 1 + num_past scans, whatever `scans_per_frame` is.
    """
    import numpy as np

    from tp_plugin.eval.jsonl import write_boxes_jsonl

    s = dataset.settings
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.absolute().parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        poses, truth, totals = [], {}, {"scans": 0, "points": 0}
        for k, index in enumerate(indices):
            rendered = dataset.render(index).frame
            scans = [*rendered.past[: scans_per_frame - 1][::-1], rendered.key]  # oldest first
            for j, (name, scan) in enumerate(zip(scan_names(rendered.frame_id, scans_per_frame), scans, strict=True)):
                np.save(tmp / name, np.ascontiguousarray(scan.points[:, :4], dtype=np.float32), allow_pickle=False)
                stamp = round(SCENE_SPACING_S * k + j * s.scan_period, 6)
                poses.append({"file": name, "timestamp": stamp, "pose": np.asarray(scan.pose, np.float64).tolist()})
                totals["points"] += len(scan.points)
            totals["scans"] += len(scans)
            truth[rendered.frame_id] = rendered.boxes
            if progress is not None:
                progress(k, rendered.frame_id, sum(len(scan.points) for scan in scans), rendered.boxes)
        (tmp / "poses.jsonl").write_text("".join(json.dumps(p) + "\n" for p in poses), encoding="utf-8")
        write_boxes_jsonl(tmp / GT_FILE, truth)
        info = drive_info(dataset, list(indices), scans_per_frame, lidar, truth, totals)
        (tmp / DRIVE_FILE).write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, out)  # an empty `out` folder is replaced; a non-empty one raises OSError
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return info


def drive_info(dataset: Any, indices: list[int], scans_per_frame: int, lidar: str, truth: dict[str, Any],
               totals: dict[str, int]) -> dict[str, Any]:
    """drive.json: how the drive was made and what it holds."""
    s = dataset.settings
    return {
        "format": DRIVE_FORMAT, "source": "synthetic", "split": s.split, "seed": s.seed, "lidar": lidar,
        "start": indices[0] if indices else 0, "frames": len(indices), "scans_per_frame": scans_per_frame,
        "scans": totals["scans"], "points": totals["points"],
        "boxes": sum(len(b) for b in truth.values()), "ignored": sum(int(b.ignore.sum()) for b in truth.values()),
        "scene_spacing_s": SCENE_SPACING_S, "keyframes": list(truth),
        "ignore_rule": f"a box with no point in any of the keyframe's 1 + num_past ({s.num_past}) scans",
        "world": {k: v for k, v in dataset.config.items() if k != "num_frames"},
        "files": {"poses": "poses.jsonl", "ground_truth": GT_FILE},
    }


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
