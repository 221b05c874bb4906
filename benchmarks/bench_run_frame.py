"""Where a `tp run --scans` frame goes: read, prepare, encoder, dense, decode, NMS, against its two graphs alone.

For each export directory, the scans of a recorded drive (`tp data synthetic-drive`) are streamed as
`tp run DIR --scans FOLDER --threads T` does (tp_plugin.data.drive.RecordedDrive, StreamingDetector.step,
torch on one thread). Per frame, the two graphs are then run once more, alone (InferenceSession.run on the
very feeds of that frame), so every frame has its own side-by-side reference. `read` = the wait for the next
scan (drive_items, which reads it ahead in a thread; `--no-read-ahead`: the file load itself), `prepare` =
the detector's host input building (aggregation, range filter, N_t matching, break checks), `encoder` /
`dense` = the detector's graph calls (dense with the host's motion input), `decode` / `NMS` =
the post-processing (timed by wrapping the two functions of tp_plugin.postprocess.pipeline). Medians over the
frames after the first (warm-up). Each score threshold runs in turn, all drives/models interleaved per frame.

    .venv/bin/python benchmarks/bench_run_frame.py EXPORT_DIR [EXPORT_DIR ...] --scans FOLDER
        [--threads 2] [--score-thresholds 0.3 0.05] [--frames N] [--compare-before] [--spinning] [--no-read-ahead]
        [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

STAGES = ("read", "prepare", "encoder", "dense", "decode", "NMS", "frame", "graphs")


class Timed:
    """Wraps a function, adding its run time (s) to `self.total`."""

    def __init__(self, fn: Any) -> None:
        self.fn, self.total = fn, 0.0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.total += time.perf_counter() - t0


def use_reference_host_path(det: Any) -> None:
    """Make `det` build its inputs as the runtime did before the host speedups (the `before` rows).

    prepare: frame_points + prepare_points (models.pillars); the ego map: make_ego_map from scratch (the gate
    maps of an export that takes them have no earlier host path: the runtime's).
    """
    import numpy as np

    from tp_plugin.data.transforms import reduce_to_2d
    from tp_plugin.data.types import Frame
    from tp_plugin.models.inputs import frame_points
    from tp_plugin.models.motion import make_ego_map
    from tp_plugin.models.pillars import prepare_points

    def encoder_inputs(scan: Any) -> tuple[Any, Any]:
        past = list(det._past)[: det.input_scans - 1] if det.input_scans > 1 else []
        cloud = frame_points(Frame(key=scan, past=past), det.input_scans, det.time_lag)
        points, mask = prepare_points(cloud, det.grid, det.n_points, det.point_dims, training=False,
                                      mode=det.manifest.subsample)
        return points[None], mask[None]

    def ego_map(relative: Any) -> Any:
        out = make_ego_map(reduce_to_2d(relative)[None], det.memory_grid)
        return np.ascontiguousarray(out.numpy(), dtype=np.float32)

    host_motion = det.motion_input

    def motion_input(relative: Any) -> tuple[str, Any]:
        if det.spec.motion_gates is not None:  # gate maps: no earlier host path to compare with
            return host_motion(relative)
        return "ego_map", ego_map(relative)

    det.encoder_inputs = encoder_inputs
    det.motion_input = motion_input


class Streamed:
    """One export streamed over the drive, with its per-frame breakdown."""

    def __init__(self, directory: Path, scans: Path, threads: int, threshold: float, before: bool = False,
                 spinning: bool = False, prefetch: bool = True) -> None:
        import functools

        import tp_plugin.runtime.session as session_module
        from tp_plugin.data.drive import RecordedDrive
        from tp_plugin.postprocess import PostprocessConfig
        from tp_plugin.runtime import StreamingDetector

        self.name = (directory.name + (" (before)" if before else "") + (" (spinning threads)" if spinning else "")
                     + ("" if prefetch else " (no read-ahead)"))
        self.drive = RecordedDrive(scans)
        options = session_module.session_options
        if spinning:  # the runtime's sessions as they were before: worker threads spin after each run
            session_module.session_options = functools.partial(options, spinning=True)  # type: ignore[assignment]
        try:
            self.det = StreamingDetector(directory, postprocess=PostprocessConfig(score_threshold=threshold),
                                         threads=threads)
        finally:
            session_module.session_options = options  # type: ignore[assignment]
        if before:
            use_reference_host_path(self.det)
        self.feeds: dict[str, dict[str, Any]] = {}
        for which in ("encoder", "dense"):
            session = getattr(self.det, which)
            original = session.run

            def recording(_orig: Any = original, _which: str = which, **feeds: Any) -> Any:
                self.feeds[_which] = feeds
                return _orig(**feeds)

            session.run = recording
        self.rows: list[dict[str, float]] = []
        self.boxes: list[int] = []
        from tp_plugin.runtime.stream import drive_items

        self.stream = drive_items(self.drive, prefetch=prefetch)  # as `tp run --scans` reads the drive

    def frame(self, decode: Timed, nms: Timed) -> None:
        t0 = time.perf_counter()
        item = next(self.stream)
        t1 = time.perf_counter()
        decode.total = nms.total = 0.0
        boxes = self.det.step(item.scan, force_reset="after a gap in the recording" if item.after_gap else None)
        t2 = time.perf_counter()
        lat = self.det.last.latency_ms if self.det.last else {}
        row = {"read": (t1 - t0) * 1e3, "prepare": lat["prepare"], "encoder": lat["encoder"],
               "dense": lat["dense"], "decode": decode.total * 1e3, "NMS": nms.total * 1e3,
               "frame": (t2 - t0) * 1e3}
        alone = 0.0
        for which in ("encoder", "dense"):
            session = getattr(self.det, which).session
            feeds = self.feeds[which]
            t = time.perf_counter()
            session.run(None, feeds)
            alone += time.perf_counter() - t
        row["graphs"] = alone * 1e3
        self.rows.append(row)
        self.boxes.append(len(boxes))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("exports", nargs="+", type=Path)
    parser.add_argument("--scans", type=Path, required=True)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--score-thresholds", nargs="+", type=float, default=[0.3, 0.05])
    parser.add_argument("--frames", type=int, default=None, help="first N scans of the drive (default all)")
    parser.add_argument("--quick", action="store_true", help="8 scans")
    parser.add_argument("--compare-before", action="store_true",
                        help="also stream each export with the host input path of before the speedups, interleaved")
    parser.add_argument("--no-read-ahead", dest="prefetch", action="store_false",
                        help="read each scan file when its frame starts (drive_items(prefetch=False), as before)")
    parser.add_argument("--spinning", action="store_true",
                        help="stream with onnxruntime's spinning worker threads (the runtime's sessions before); "
                             "run it as its own process: threads spinning after one detector's frame slow the next")
    args = parser.parse_args(argv)
    if args.quick:
        args.frames = 8
    import torch

    torch.set_num_threads(1)  # as `tp run`
    import tp_plugin.postprocess.pipeline as pipeline

    decode, nms = Timed(pipeline.decode_head_maps), Timed(pipeline.nms_boxes)
    pipeline.decode_head_maps, pipeline.nms_boxes = decode, nms  # type: ignore[assignment]
    results = []
    for thr in args.score_thresholds:
        runs = [Streamed(d, args.scans, args.threads, thr, before, args.spinning, args.prefetch) for d in args.exports
                for before in ((False, True) if args.compare_before else (False,))]
        n = len(runs[0].drive) if args.frames is None else min(args.frames, len(runs[0].drive))
        for _ in range(n):
            for r in runs:
                r.frame(decode, nms)
        results.append((thr, runs))
    load = os.getloadavg()[0]
    print(f"Command: `.venv/bin/python benchmarks/bench_run_frame.py {' '.join(map(str, argv))}`. Machine: "
          f"{platform.machine()}, {os.cpu_count()} cores shared with other jobs (load average {load:.1f} at the "
          f"end), onnxruntime {args.threads} intra-op threads, torch 1 thread (as `tp run`); medians over the "
          "frames after the first; `graphs` = encoder.onnx + dense.onnx run alone on the same feeds, per frame; "
          "ratio = median over frames of frame / graphs.\n")
    print("| export | score threshold | frames | boxes/frame | read ms | prepare ms | encoder ms | dense ms "
          "| decode ms | NMS ms | frame ms | graphs alone ms | frame / graphs |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for thr, runs in results:
        for r in runs:
            steady = r.rows[1:] or r.rows
            med = {s: statistics.median(row[s] for row in steady) for s in STAGES}
            ratio = statistics.median(row["frame"] / row["graphs"] for row in steady)
            print(f"| {r.name} | {thr:g} | {len(r.rows)} | {statistics.median(r.boxes):.0f} | "
                  + " | ".join(f"{med[s]:.1f}" for s in STAGES) + f" | {ratio:.3f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
