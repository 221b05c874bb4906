"""`tp demo [--out DIR]`: the main job end to end with the shipped weights, on a CPU, in under a minute.

1. load the shipped TimePillars and PointPillars weights (lite-120m, sha256 checked);
2. render a synthetic val drive: `--frames` scenes, each a keyframe after its 2 past scans (128-beam LiDAR);
3. export TimePillars (encoder.onnx + dense.onnx) through the ship gate (lint for orin-dla-trt10, manifest);
4. check onnxruntime against torch on fresh random inputs and on a 10-scan stream, state carried;
5. stream the drive through the exported graphs (StreamingDetector, the state reset between scenes),
   run PointPillars in torch on the same keyframes, and score both per distance bin;
6. draw the keyframe with the most far objects in bird's-eye view: ground truth green, detections magenta
   (skipped with a message on a core install without matplotlib, the `viz` extra);
7. stream the real Ouster OS-1-128 drive that ships in the checkout (tests/assets/real_lidar/os1_drive,
   or `--real-scans DIR`) through the same exported TimePillars, count per frame its boxes at score >= 0.3
   and those with fewer than 3 points of the scan inside (`tp run`'s diagnostic, no filter), and draw its
   last frame next to the synthetic picture (bev_real.png). Without a drive (an install from a wheel)
   the step says so and is skipped.

DIR is written all at once: the demo works in a hidden sibling folder and renames it onto DIR at
the end, so a failure or Ctrl-C leaves no partial folder (an earlier demo's DIR stays as it was).
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path
from typing import Any

from .errors import CLIError

WEIGHTS = "timepillars-lite-120m-skip-synth-v3"
BASELINE = "pointpillars-lite-120m-synth-v4"
TARGET = "orin-dla-trt10"
SCANS = 3  # each keyframe after its 2 past scans, as the weights were trained and evaluated
SCORE_FLOOR = 0.05  # scored detections (AP integrates over scores)
SHOW_SCORE = 0.3  # drawn detections
OUTPUTS = ("export", "bev.png", "bev_real.png", "predictions.jsonl", "predictions_pointpillars.jsonl",
           "predictions_real.jsonl", "ground_truth.jsonl", "lint_dense.txt", "summary.json", "summary.md")
REAL_DRIVE = Path(__file__).resolve().parents[2] / "tests" / "assets" / "real_lidar" / "os1_drive"
"""The real Ouster drive of a checkout (the editable install `make demo` makes); absent from a wheel."""
REAL_SENSOR_HEIGHT = 1.97  # the Ouster drive's sensor above its ground (tests/assets/real_lidar/README.md)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "demo", help="the shipped TimePillars on a synthetic drive: export, lint, parity, metrics, BEV picture",
        description="The main job on embedded defaults: no download, CPU only. Writes DIR/export (the shipped "
                    "graphs + manifest), DIR/bev.png, DIR/predictions*.jsonl, DIR/ground_truth.jsonl, "
                    "DIR/lint_dense.txt and DIR/summary.{json,md}.")
    p.add_argument("--out", default="tp-demo", metavar="DIR", help="output folder (default ./tp-demo)")
    p.add_argument("--weights", default=WEIGHTS, metavar="NAME",
                   help=f"shipped TimePillars weights (`tp weights`; default {WEIGHTS})")
    p.add_argument("--frames", type=int, default=16, help="scenes (keyframes) in the val drive (1-200, default 16)")
    p.add_argument("--seed", type=int, default=0, help="synthetic world seed (default 0)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: all cores)")
    p.add_argument("--real-scans", default=None, metavar="DIR",
                   help="a recorded drive (`tp run --scans` format) for step 7 (default: the checkout's Ouster "
                        "drive, tests/assets/real_lidar/os1_drive, when present)")
    p.add_argument("--sensor-height", type=float, default=None, metavar="M",
                   help=f"the drive's sensor above its ground (default {REAL_SENSOR_HEIGHT:g} for the Ouster "
                        "drive; required with --real-scans)")
    p.set_defaults(func=run)


def real_drive(args: argparse.Namespace) -> tuple[Path, float] | None:
    """The drive of step 7 and its sensor height: --real-scans, else the checkout's Ouster drive, else None."""
    if args.real_scans is None:
        if args.sensor_height is not None:
            raise CLIError("--sensor-height goes with --real-scans DIR (the default drive's is known)")
        return (REAL_DRIVE, REAL_SENSOR_HEIGHT) if REAL_DRIVE.is_dir() else None
    folder = Path(args.real_scans)
    if not folder.is_dir():
        raise CLIError(f"--real-scans {folder}: not a folder (a recorded drive: one .npy per scan + poses.jsonl)")
    if args.sensor_height is None:
        raise CLIError(f"--real-scans {folder}: give --sensor-height M, the sensor's height above the ground")
    if not 0.0 < args.sensor_height <= 10.0:
        raise CLIError(f"--sensor-height must be in (0, 10] m, got {args.sensor_height:g}")
    return folder, float(args.sensor_height)


def _check_out(out: Path) -> None:
    """DIR must be absent, empty or an earlier demo's output (only the demo's own files are replaced)."""
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out}: exists and is not a directory")
    here = Path.cwd().resolve()
    if out.is_dir() and (out.resolve() == here or out.resolve() in here.parents):
        # the finished folder replaces DIR by a rename: the current folder would vanish under the shell
        raise CLIError(f"--out {out}: is the current folder or holds it; give a folder inside it, e.g. --out tp-demo")
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir() if p.name not in OUTPUTS)
        if foreign:
            raise CLIError(f"--out {out}: holds files that are not the demo's ({', '.join(foreign[:3])}); "
                           "choose an empty or new folder")


def val_drive(entry: Any, scenes: int, seed: int) -> list[Any]:
    """`scenes` val keyframes of the weights' own world, each with its SCANS - 1 past scans."""
    from tp_plugin.registries import DATASETS, load_builtins

    load_builtins()
    cfg = {**entry.train_config["val_data"], "num_frames": scenes, "seed": seed, "num_past": SCANS - 1}
    dataset = DATASETS.build(cfg)
    return [dataset[i] for i in range(scenes)]


def stream_runtime(detector: Any, frames: list[Any]) -> tuple[dict[str, Any], list[float]]:
    """Keyframe detections of the exported model, each scene streamed from a reset; per-scan latency (ms)."""
    pred, ms = {}, []
    for frame in frames:
        detector.reset()
        for scan in [*reversed(frame.past), frame.key]:
            boxes = detector.step(scan)
            ms.append(detector.last.latency_ms["total"])
        pred[frame.frame_id] = boxes
    return pred, ms


def score(gt: dict[str, Any], pred: dict[str, Any]) -> dict[str, Any]:
    from tp_plugin.eval.metrics import EvalSettings, evaluate
    from tp_plugin.eval.report import result_to_json

    return result_to_json(evaluate(gt, pred, EvalSettings()))


def bin_maps(result: dict[str, Any]) -> dict[str, float | None]:
    """mAP per distance bin: the mean AP over the classes with ground truth in the bin."""
    out: dict[str, float | None] = {}
    for label, per_class in result["bins"].items():
        aps = [v for v in per_class.values() if v is not None]
        out[label] = statistics.mean(aps) if aps else None
    return out


def metrics_table(rows: dict[str, dict[str, Any]]) -> list[str]:
    bins = next(iter(rows.values()))["bins"]
    head = f"      {'model':<13} {'NDS':>6} {'mAP':>6}" + "".join(f" {'mAP ' + b + ' m':>15}" for b in bins)
    lines = [head]
    for name, r in rows.items():
        cells = "".join(f" {'-' if v is None else f'{v:.3f}':>15}" for v in bin_maps(r).values())
        lines.append(f"      {name:<13} {r['NDS']:>6.3f} {r['mAP']:>6.3f}{cells}")
    return lines


def far_keyframe(frames: list[Any], min_x: float = 80.0) -> int:
    """The index of the keyframe with the most annotated (not ignored) boxes beyond `min_x` metres."""
    counts = [int(((f.boxes.center[:, 0] >= min_x) & ~f.boxes.ignore).sum()) for f in frames]
    return max(range(len(frames)), key=lambda k: (counts[k], -k))


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.frames <= 200:
        raise CLIError(f"--frames must be in [1, 200], got {args.frames}")
    if args.threads is not None and args.threads < 1:
        raise CLIError(f"--threads must be >= 1, got {args.threads}")
    out = Path(args.out)
    _check_out(out)
    drive = real_drive(args)
    from .weights_cmd import resolve

    entries = (resolve(args.weights, "timepillars"), resolve(BASELINE, "pointpillars"))  # before any work
    for entry in entries:
        if not isinstance(entry.train_config.get("val_data"), dict):
            raise CLIError(f"weights {entry.name!r}: their index entry has no train_config.val_data to draw "
                           "the demo drive from")
    from tp_plugin.export.staging import DestinationError, StagedDir

    from .demo_steps import Demo

    staged = StagedDir(out, check=_check_out)
    try:
        with staged as work:
            demo = Demo(args, work, *entries, final=out, drive=drive)
            code = demo.run()
            staged.publish()
    except DestinationError as exc:
        raise CLIError(f"--out: cannot create the folder: {exc}") from None
    if demo.failure is not None:  # the folder is complete; the demo's own check failed
        raise demo.failure
    return code
