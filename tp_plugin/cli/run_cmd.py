"""`tp run DIR`: stream scans through an exported model on onnxruntime, one line per frame.

`--data synthetic` streams a sequence of the synthetic world; `--scans FOLDER` a recorded drive
(one float32 (N, 4) .npy per scan and a poses.jsonl). Detections go to `--out PRED.jsonl` in
`tp eval`'s format. Bad scan files and time gaps are reported by name and the run goes on.
`--weights NAME` without DIR runs shipped weights (exported once into a cache folder); with DIR it
checks that DIR was exported from them.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections.abc import Iterator
from typing import Any

from .errors import CLIError, check_output, drop_stdout

# the option that sets each BreakPolicy / PostprocessConfig field, for error messages
FLAGS = {"max_time_gap_s": "--max-time-gap", "max_translation_m": "--max-translation",
         "max_rotation_rad": "--max-rotation", "score_threshold": "--score-threshold"}
DATA_PRESETS = ("auto", "fast", "paper")
"""--data-preset choices: the synthetic dataset's presets, or auto (chosen by the model's range)."""


def register(sub: Any) -> None:
    p = sub.add_parser(
        "run", help="stream scans through an exported model (onnxruntime): per-frame latency, detections",
        description="Runs a `tp export` directory with tp_plugin.runtime.StreamingDetector. The hidden state is "
                    "carried from scan to scan and reset on a sequence break (time gap or pose jump).")
    p.add_argument("directory", metavar="DIR", nargs="?", default=None,
                   help="a `tp export` output directory (optional with --weights)")
    p.add_argument("--weights", default=None, metavar="NAME",
                   help="shipped pretrained weights (see `tp weights`): with DIR, check that DIR was exported "
                        "from them; without DIR, export them once into ~/.cache/tp-plugin/exports and run that")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", choices=["synthetic"], help="stream a synthetic sequence")
    src.add_argument("--scans", metavar="FOLDER", help="a recorded drive: *.npy scans + poses.jsonl")
    p.add_argument("--frames", type=int, default=20, help="synthetic: number of scans (default 20)")
    p.add_argument("--seed", type=int, default=0, help="synthetic: world seed (default 0)")
    p.add_argument("--data-preset", choices=DATA_PRESETS, default="auto",
                   help="synthetic: the dataset preset, 32-beam 'fast' or 128-beam 'paper' LiDAR (auto: paper for "
                        "grids over 50 m)")
    p.add_argument("--lidar", dest="data_preset", choices=DATA_PRESETS, default=argparse.SUPPRESS,
                   help=argparse.SUPPRESS)  # the old name of --data-preset
    p.add_argument("--out", default=None, metavar="PRED.jsonl", help="write detections as JSON Lines")
    p.add_argument("--gt", default=None, metavar="GT.jsonl", help="synthetic: also write the ground truth")
    ext = p.add_mutually_exclusive_group()
    ext.add_argument("--sensor-height", type=float, default=None, metavar="H",
                     help="scans are in a sensor frame H metres above the ground (e.g. 1.97 for a roof LiDAR)")
    ext.add_argument("--extrinsic", default=None, metavar="FILE",
                     help="JSON 4x4 ego <- sensor transform applied to every scan and pose")
    p.add_argument("--score-threshold", type=float, default=None, help="minimum class probability (default 0.3)")
    p.add_argument("--max-time-gap", type=float, default=None, metavar="S",
                   help="reset the state when scans are more than S seconds apart (default 0.5)")
    p.add_argument("--max-translation", type=float, default=None, metavar="M",
                   help="reset when the ego moves more than M metres between scans (default 10)")
    p.add_argument("--max-rotation", type=float, default=None, metavar="RAD",
                   help="reset when the heading changes by more than RAD between scans (default 0.5)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: all cores)")
    p.add_argument("--quiet", action="store_true",
                   help="only the summary, no per-frame lines; warnings after the first 3 become a count")
    p.set_defaults(func=run)


def _detector(args: argparse.Namespace, directory: str) -> Any:
    from pydantic import ValidationError

    from tp_plugin.export.manifest import ManifestError
    from tp_plugin.postprocess import PostprocessConfig
    from tp_plugin.runtime import BreakPolicy, StreamingDetector

    limits = {"max_time_gap_s": args.max_time_gap, "max_translation_m": args.max_translation,
              "max_rotation_rad": args.max_rotation}
    try:
        breaks = BreakPolicy(**{k: v for k, v in limits.items() if v is not None})
        post = PostprocessConfig(**({} if args.score_threshold is None else
                                    {"score_threshold": args.score_threshold}))
    except ValidationError as exc:
        err = exc.errors()[0]
        field = str(err["loc"][0]) if err["loc"] else ""
        raise CLIError(f"{FLAGS.get(field, '--' + field.replace('_', '-'))}: {err['msg']}") from None
    if args.threads is not None and args.threads < 1:
        raise CLIError(f"--threads must be >= 1, got {args.threads}")
    try:
        return StreamingDetector(directory, breaks=breaks, postprocess=post, threads=args.threads)
    except ManifestError as exc:
        raise CLIError(str(exc)) from None


def _drive(args: argparse.Namespace) -> Any:
    """The recorded drive of --scans, in the ego frame when --sensor-height or --extrinsic is given."""
    from tp_plugin.data.drive import DriveError, RecordedDrive, load_extrinsic

    extrinsic = None
    if args.sensor_height is not None and not 0.0 <= args.sensor_height <= 10.0:
        raise CLIError(f"--sensor-height must be in [0, 10] metres, got {args.sensor_height:g}")
    if args.extrinsic is not None:
        try:
            extrinsic = load_extrinsic(args.extrinsic)
        except ValueError as exc:
            raise CLIError(f"--extrinsic: {exc}") from None
    try:
        return RecordedDrive(args.scans, sensor_height=args.sensor_height, extrinsic=extrinsic)
    except (DriveError, ValueError) as exc:
        raise CLIError(str(exc)) from None


def _synthetic(args: argparse.Namespace, detector: Any) -> Iterator[tuple[str, Any, Any, bool]]:
    from tp_plugin.runtime.sources import synthetic_sequence

    if not 1 <= args.frames <= 10_000:
        raise CLIError(f"--frames must be in [1, 10000], got {args.frames}")
    if args.seed < 0:
        raise CLIError(f"--seed must be >= 0, got {args.seed}")
    preset = args.data_preset
    if preset == "auto":
        preset = "paper" if detector.grid.x_range[1] - detector.grid.x_range[0] > 50.0 else "fast"
    seq = synthetic_sequence(args.frames, seed=args.seed, grid=detector.grid, preset=preset)
    for k, (scan, boxes) in enumerate(zip(seq.scans, seq.boxes, strict=True)):
        yield synthetic_frame_id(seq.sequence_id, len(seq.scans) - 1 - k), scan, boxes, False


def synthetic_frame_id(keyframe_id: str, back: int) -> str:
    """The frame id of the scan `back` scans before a synthetic keyframe: the keyframe's own dataset id
    (what `tp viz --data synthetic` and `tp eval` call it), `<id>-pastNN` before it, as `tp data` names files."""
    return keyframe_id if back == 0 else f"{keyframe_id}-past{back:02d}"


def _drive_stream(drive: Any, warn: _Warnings) -> Iterator[tuple[str, Any, Any, bool]]:
    for item in drive.scans(on_issue=lambda issue: warn(str(issue))):
        yield item.frame_id, item.scan, None, item.after_gap


class _Warnings:
    """Warnings on stderr; with --quiet the first QUIET_SHOWN, then only a count at the end."""

    QUIET_SHOWN = 3

    def __init__(self, quiet: bool) -> None:
        self.quiet, self.count = quiet, 0

    def __call__(self, message: str) -> None:
        self.count += 1
        if not self.quiet or self.count <= self.QUIET_SHOWN:
            print(f"tp run: warning: {message}", file=sys.stderr)

    def close(self) -> None:
        hidden = self.count - self.QUIET_SHOWN
        if self.quiet and hidden > 0:
            print(f"tp run: warning: {hidden} more warning(s) not shown (--quiet)", file=sys.stderr)


class _Stdout:
    """Lines on stdout that outlive their reader: once it has gone (`| head`), the rest goes to /dev/null."""

    def __init__(self) -> None:
        self.closed = False

    def say(self, *lines: str) -> None:
        if self.closed:
            return
        try:
            for line in lines:
                print(line)
            sys.stdout.flush()
        except BrokenPipeError:
            drop_stdout()
            self.closed = True


def _directory(args: argparse.Namespace) -> str:
    """DIR, checked against --weights when both are given, or the cached export of --weights."""
    if args.weights is None:
        return args.directory
    from .weights_cmd import cached_export, check_exported_from, resolve

    entry = resolve(args.weights)
    if args.directory is None:
        return str(cached_export(entry))
    check_exported_from(args.directory, entry)
    return args.directory


def run(args: argparse.Namespace) -> int:
    from tp_plugin.eval.jsonl import write_boxes_jsonl

    if args.directory is None and args.weights is None:
        raise CLIError("give DIR (a `tp export` directory) or --weights NAME (shipped weights, see `tp weights`)")
    out = None if args.out is None else check_output(args.out, "--out")
    gt_out = None if args.gt is None else check_output(args.gt, "--gt")
    if gt_out is not None and args.data is None:
        raise CLIError("--gt needs --data synthetic (recorded drives have no labels)")
    if args.data is not None and (args.sensor_height is not None or args.extrinsic is not None):
        raise CLIError("--sensor-height/--extrinsic apply to --scans recordings only")
    drive = None if args.data else _drive(args)  # bad --scans input fails before the model loads
    directory = _directory(args)  # may export --weights once (torch with all its threads)
    import torch

    torch.set_num_threads(1)  # torch only decodes here; its spinning pool would slow onnxruntime's threads
    detector = _detector(args, directory)
    warn, stdout = _Warnings(args.quiet), _Stdout()
    stream = _synthetic(args, detector) if drive is None else _drive_stream(drive, warn)
    predictions, truth, totals, resets = {}, {}, [], 0
    for name, scan, gt, after_gap in stream:
        boxes = detector.step(scan, force_reset="after a gap in the recording" if after_gap else None)
        info = detector.last
        predictions[name] = boxes
        if gt is not None:
            truth[name] = gt
        totals.append(info.latency_ms["total"])
        resets += info.reset
        if info.reset and info.index > 0:
            warn(f"{name}: state reset ({info.reason})")
        if not args.quiet:
            stdout.say(format_step(name, info))
        if stdout.closed and out is None and gt_out is None:
            break  # the reader has gone (`| head`) and no file keeps the results: stop quietly
    warn.close()
    if not totals:
        raise CLIError(f"{args.scans}: no usable scans")
    wrote = []  # the files first, then what is printed: a reader that stops early loses no result
    for path, flag, boxes, what in ((out, "--out", predictions, f"detections of {len(predictions)} frames"),
                                    (gt_out, "--gt", truth, "ground-truth boxes")):
        if path is None:
            continue
        try:
            n = write_boxes_jsonl(path, boxes)
        except OSError as exc:
            raise CLIError(f"{flag}: cannot write {path} ({exc.strerror or exc})") from None
        wrote.append(f"wrote {n} {what} to {path}")
    stdout.say(format_summary(detector, totals, resets, sum(len(b) for b in predictions.values())), *wrote)
    return 0


def format_step(name: str, info: Any) -> str:
    lat = info.latency_ms
    state = "reset" if info.reset else "carry"
    return (f"{name}  {state}  points {info.num_points:>7} ({info.num_valid} in range)  boxes {info.num_boxes:>4}  "
            f"prepare {lat['prepare']:6.1f} ms  encoder {lat['encoder']:6.1f} ms  dense {lat['dense']:7.1f} ms  "
            f"post {lat['postprocess']:5.1f} ms  total {lat['total']:7.1f} ms")


def format_summary(detector: Any, totals: list[float], resets: int, boxes: int) -> str:
    med = statistics.median(totals)
    steady = totals[1:] or totals  # the first frame pays onnxruntime's warm-up
    kind = "recurrent" if detector.recurrent else "single-pass"
    return (f"{len(totals)} frames of {detector.manifest.model} ({kind}): latency median {med:.1f} ms "
            f"(after the first frame {statistics.median(steady):.1f} ms, "
            f"max {max(steady):.1f} ms), {resets} state reset(s), {boxes} boxes")
