"""Write annotated keyframes as a recorded drive in `tp run --scans` format, with keyframe ground truth.

    OUT/<frame id>-past02.npy, <frame id>-past01.npy, <frame id>.npy   float32 (N, 4) scans, oldest first
    OUT/poses.jsonl          file, timestamp, pose (world <- ego) per scan; frame k's first scan is at
                             SCENE_SPACING_S * k seconds, so `tp run` resets its state between frames
    OUT/ground_truth.jsonl   each keyframe's boxes under its frame id (the stem `tp run` gives its
                             detections), ignore flags included; a keyframe with no box is a frame-only line
    OUT/drive.json           what was written (the caller's description plus the totals)

The folder is built next to OUT and renamed into place at the end (tp_plugin.atomic.StagedDir), so OUT
is complete or absent.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from tp_plugin.atomic import DestinationError, StagedDir

from .types import Boxes, Scan

DRIVE_FORMAT = 1
SCENE_SPACING_S = 100.0
"""Seconds between the first scans of consecutive frames: far beyond any break policy's time gap."""

DRIVE_FILE, GT_FILE, POSES_FILE = "drive.json", "ground_truth.jsonl", "poses.jsonl"


class DriveFrame(NamedTuple):
    """One keyframe to write: its scans oldest first (the keyframe last) and its boxes."""

    frame_id: str
    scans: list[Scan]
    boxes: Boxes


def scan_names(frame_id: str, num_scans: int) -> list[str]:
    """File names of a frame's scans, oldest first: `<id>-pastKK.npy` ..., then the keyframe `<id>.npy`."""
    return [f"{frame_id}-past{back:02d}.npy" if back else f"{frame_id}.npy"
            for back in range(num_scans - 1, -1, -1)]


def write_drive(out: Path, frames: Iterable[DriveFrame], description: dict[str, Any],
                progress: Callable[[int, DriveFrame], None] | None = None) -> dict[str, Any]:
    """Write `frames` as the drive folder `out` (see the module docstring); returns drive.json's data.

    Within a frame, scan timestamps keep their spacing (`scan.timestamp` differences). Raises
    DestinationError when `out` is a file or a non-empty folder, OSError when it cannot be written;
    nothing is left behind then.
    """
    from tp_plugin.eval.jsonl import write_boxes_jsonl

    staged = StagedDir(out, check=check_new_folder)
    with staged as tmp:
        poses, truth, totals = [], {}, {"scans": 0, "points": 0}
        for k, frame in enumerate(frames):
            if frame.frame_id in truth:
                raise ValueError(f"frame {frame.frame_id} is given twice")
            first = frame.scans[0].timestamp
            for name, scan in zip(scan_names(frame.frame_id, len(frame.scans)), frame.scans, strict=True):
                np.save(tmp / name, np.ascontiguousarray(scan.points[:, :4], dtype=np.float32), allow_pickle=False)
                stamp = round(SCENE_SPACING_S * k + (scan.timestamp - first), 6)
                poses.append({"file": name, "timestamp": stamp, "pose": np.asarray(scan.pose, np.float64).tolist()})
                totals["points"] += len(scan.points)
            totals["scans"] += len(frame.scans)
            truth[frame.frame_id] = frame.boxes
            if progress is not None:
                progress(k, frame)
        (tmp / POSES_FILE).write_text("".join(json.dumps(p) + "\n" for p in poses), encoding="utf-8")
        write_boxes_jsonl(tmp / GT_FILE, truth)
        info = {"format": DRIVE_FORMAT, **description, "frames": len(truth), "scans": totals["scans"],
                "points": totals["points"], "boxes": sum(len(b) for b in truth.values()),
                "ignored": sum(int(b.ignore.sum()) for b in truth.values()), "scene_spacing_s": SCENE_SPACING_S,
                "keyframes": list(truth), "files": {"poses": POSES_FILE, "ground_truth": GT_FILE}}
        (tmp / DRIVE_FILE).write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
        staged.publish()
    return info


def check_new_folder(out: Path) -> None:
    """Raise DestinationError unless `out` is absent or an empty folder (a drive is never overwritten)."""
    if out.exists() and not out.is_dir():
        raise DestinationError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        raise DestinationError(f"{out} is not empty; name a new or empty folder")
