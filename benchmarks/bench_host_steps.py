"""The host's own steps of a `tp run --scans` frame, each alone: scan read, preparation, gate maps, decode, NMS.

    .venv/bin/python benchmarks/bench_host_steps.py EXPORTS_DIR DRIVE [--preset lite-120m] [--repeat 20]
    PYTHONPATH=OLD_CHECKOUT .venv/bin/python benchmarks/bench_host_steps.py ...   # the same steps, older code

EXPORTS_DIR holds MODEL-PRESET export folders (as bench_run_frame_rounds.sh), DRIVE a `tp data synthetic-drive`
folder. Each model streams the drive once through its StreamingDetector (its own state, as `tp run`), keeping every
frame's scan, relative motion and head maps; then each step is timed alone on those inputs, `--repeat` times per
frame, best of the repeats, median over the frames:
- read: RecordedDrive.load of the frame's file (the read-ahead worker's work);
- prepare: StreamingDetector.encoder_inputs (range mask, N_t matching; MF PointPillars' 3-scan aggregation);
- gates: StreamingDetector.motion_input (TimePillars: the gate maps fed to dense.onnx);
- decode: decode_head_maps at --score-threshold; NMS: nms_boxes of those candidates (the runtime's settings).
In a frame the same steps cost more (caches cold after the graphs, the read-ahead beside them): bench_run_frame.py
measures them there. Run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))  # after PYTHONPATH: an older checkout given there is the one imported

MODELS = ("pointpillars", "mf_pointpillars", "timepillars")
STEPS = ("read", "prepare", "gates", "decode", "NMS")


def best_ms(fn: Any, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times) * 1e3


def measure(folder: Path, drive_dir: Path, threshold: float, repeat: int, frames: int | None) -> dict[str, float]:
    from tp_plugin.data.drive import RecordedDrive
    from tp_plugin.postprocess import PostprocessConfig
    from tp_plugin.postprocess.decode import decode_head_maps
    from tp_plugin.postprocess.nms import nms_boxes
    from tp_plugin.runtime import StreamingDetector, drive_items
    from tp_plugin.runtime.detector import relative_transform

    drive = RecordedDrive(drive_dir)
    config = PostprocessConfig(score_threshold=threshold)
    det = StreamingDetector(folder, postprocess=config, threads=2)
    rows: dict[str, list[float]] = {s: [] for s in STEPS}
    files = {Path(e.path).stem: k for k, e in enumerate(drive.entries)}
    prev = None
    for k, item in enumerate(drive_items(drive, prefetch=False)):
        if frames is not None and k >= frames:
            break
        index = files[item.frame_id]
        rows["read"].append(best_ms(lambda index=index: drive.load(index), repeat))
        rows["prepare"].append(best_ms(lambda scan=item.scan: det.encoder_inputs(scan), repeat))
        if det.recurrent and prev is not None:
            rel = relative_transform(item.scan.pose, prev.pose)
            rows["gates"].append(best_ms(lambda rel=rel: det.motion_input(rel), repeat))
        out = det.infer(item.scan)
        cand = decode_head_maps(out["cls_logits"], out["box"], det.head_grid, config.score_threshold,
                                config.max_candidates)[0]
        rows["decode"].append(best_ms(lambda o=out: decode_head_maps(o["cls_logits"], o["box"], det.head_grid,
                                                                     config.score_threshold, config.max_candidates),
                                      repeat))
        rows["NMS"].append(best_ms(lambda c=cand: nms_boxes(c, config.iou_threshold, config.top_k, None), repeat))
        prev = item.scan
    return {s: statistics.median(v) if v else float("nan") for s, v in rows.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("exports", type=Path)
    parser.add_argument("drive", type=Path)
    parser.add_argument("--preset", default="lite-120m")
    parser.add_argument("--score-threshold", type=float, default=0.3)
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--frames", type=int, default=None, help="first N scans of the drive (default all)")
    args = parser.parse_args(argv)
    import torch

    import tp_plugin

    torch.set_num_threads(1)  # as `tp run`
    print(f"code: {Path(tp_plugin.__file__).parent.parent}; best of {args.repeat} per frame, median over frames (ms)")
    print("| export | " + " | ".join(f"{s} ms" for s in STEPS) + " |")
    print("|---|" + "---:|" * len(STEPS))
    for model in MODELS:
        folder = args.exports / f"{model}-{args.preset}"
        if not folder.is_dir():
            continue
        ms = measure(folder, args.drive, args.score_threshold, args.repeat, args.frames)
        print(f"| {folder.name} | " + " | ".join("—" if ms[s] != ms[s] else f"{ms[s]:.2f}" for s in STEPS) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
