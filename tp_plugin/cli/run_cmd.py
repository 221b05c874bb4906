"""`tp run DIR`: stream scans through an exported model on onnxruntime, one line per frame.

`--data synthetic` streams a sequence of the synthetic world; `--scans FOLDER` a recorded drive
(one float32 (N, 4) .npy per scan and a poses.jsonl). Detections go to `--out PRED.jsonl` in
`tp eval`'s format. Bad scan files and time gaps are reported by name and the run goes on.
`--weights NAME` without DIR runs shipped weights (exported once into a cache folder); with DIR it
checks that DIR was exported from them. Each frame's line and the summary count the boxes (at
--score-threshold) with fewer than 3 points of their own scan inside, "unsupported", and those with
none (tp_plugin.runtime.stream, tp_plugin.eval.support): measured on the model's output, never a filter.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from .errors import CLIError, check_output, drop_stdout

if TYPE_CHECKING:
    from tp_plugin.runtime.stream import FrameResult, RunSummary, StreamItem

# the option that sets each BreakPolicy / PostprocessConfig field, for error messages
FLAGS = {"max_time_gap_s": "--max-time-gap", "max_translation_m": "--max-translation",
         "max_rotation_rad": "--max-rotation", "score_threshold": "--score-threshold"}
DATA_PRESETS = ("auto", "fast", "paper", "v1")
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
                   help="synthetic: the dataset preset, 'paper' (mixed scenes and sensors), 'fast' (one 32-beam "
                        "LiDAR) or 'v1' (the first world) (auto: paper for grids over 50 m)")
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


def _synthetic(args: argparse.Namespace, detector: Any) -> Iterator[StreamItem]:
    from tp_plugin.runtime.sources import synthetic_sequence
    from tp_plugin.runtime.stream import synthetic_items

    if not 1 <= args.frames <= 10_000:
        raise CLIError(f"--frames must be in [1, 10000], got {args.frames}")
    if args.seed < 0:
        raise CLIError(f"--seed must be >= 0, got {args.seed}")
    preset = args.data_preset
    if preset == "auto":
        preset = "paper" if detector.grid.x_range[1] - detector.grid.x_range[0] > 50.0 else "fast"
    return synthetic_items(synthetic_sequence(args.frames, seed=args.seed, grid=detector.grid, preset=preset))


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
    from tp_plugin.runtime.stream import RunSummary, drive_items, run_stream

    detector = _detector(args, directory)
    warn, stdout = _Warnings(args.quiet), _Stdout()
    items = _synthetic(args, detector) if drive is None else drive_items(drive, lambda issue: warn(str(issue)))
    results = []
    for result in run_stream(detector, items):
        results.append(result)
        info = result.info
        if info.reset and info.index > 0:
            warn(f"{result.frame_id}: state reset ({info.reason})")
        if not args.quiet:
            stdout.say(format_step(result))
        if stdout.closed and out is None and gt_out is None:
            break  # the reader has gone (`| head`) and no file keeps the results: stop quietly
    warn.close()
    if not results:
        raise CLIError(f"{args.scans}: no usable scans")
    predictions = {r.frame_id: r.boxes for r in results}
    truth = {r.frame_id: r.truth for r in results if r.truth is not None}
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
    stdout.say(format_summary(RunSummary.of(detector, results)), *wrote)
    return 0


def format_step(result: FrameResult) -> str:
    """A frame's line: state, points, boxes and how many of them are unsupported, per-stage latency."""
    info, support = result.info, result.support
    lat = info.latency_ms
    state = "reset" if info.reset else "carry"
    return (f"{result.frame_id}  {state}  points {info.num_points:>7} ({info.num_valid} in range)  "
            f"boxes {support.boxes:>4} ({support.unsupported} unsupported, {support.empty} empty)  "
            f"prepare {lat['prepare']:6.1f} ms  encoder {lat['encoder']:6.1f} ms  dense {lat['dense']:7.1f} ms  "
            f"post {lat['postprocess']:5.1f} ms  total {lat['total']:7.1f} ms")


def format_summary(s: RunSummary) -> str:
    """The end-of-run line of a RunSummary."""
    kind = "recurrent" if s.recurrent else "single-pass"
    return (f"{s.frames} frames of {s.model} ({kind}): latency median {s.latency_median_ms:.1f} ms "
            f"(after the first frame {s.steady_median_ms:.1f} ms, max {s.steady_max_ms:.1f} ms), "
            f"{s.resets} state reset(s), {s.boxes} boxes, {s.unsupported} unsupported (fewer than "
            f"{s.min_points} points of their scan inside; {s.empty} with none)")
