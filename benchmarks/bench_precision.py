"""Reduced precision against FP32: hidden-state drift over long streams, and FP16 detections for `tp eval`.

    # drift of the FP16 copy and of the INT8 export's dense.onnx against FP32, state carried by each
    python benchmarks/bench_precision.py drift --fp32 tp-lite --int8 "INT8=tp-int8" \
        --int8 "INT8 all=tp-int8-all" --frames 60 --streams 3 --plot docs/img/precision_drift.png
    # FP16 detections on a recorded drive (then: tp eval --gt DRIVE/ground_truth.jsonl --pred pred_fp16.jsonl)
    python benchmarks/bench_precision.py fp16-predictions --fp32 tp-lite --scans test100 --out pred_fp16.jsonl

INT8 detections come from the CLI itself (`tp export ... --int8 --calib synthetic`, `tp run`), see
docs/benchmarks.md ("Reduced precision"). Drift is the relative L2 difference of the carried hidden
state ||h_variant - h_fp32|| / ||h_fp32|| per frame; both streams see the same encoder output and ego
maps, each carries its own state from a zero start.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHECKPOINTS = (1, 2, 5, 10, 20, 30, 40, 50, 60, 80, 100)


def drift(args: argparse.Namespace) -> None:
    from tp_plugin.export.manifest import load_manifest
    from tp_plugin.export.precision import compare_streams, fp16_copy
    from tp_plugin.runtime.sources import synthetic_sequence

    fp32 = Path(args.fp32)
    grid = load_manifest(fp32).runtime.grid
    streams = [synthetic_sequence(args.frames, seed=args.seed, grid=grid, preset="paper", index=k,
                                  split="test").scans for k in range(args.streams)]
    curves: dict[str, np.ndarray] = {}
    scores: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        variants = {"FP16": fp16_copy(fp32 / "dense.onnx", Path(tmp) / "dense16.onnx")}
        for spec in args.int8 or []:
            label, _, folder = spec.rpartition("=")
            variants[label or f"INT8 ({Path(folder).name})"] = Path(folder) / "dense.onnx"
        for label, path in variants.items():
            result = compare_streams(fp32, path, "fp16" if label == "FP16" else "int8", streams, threads=args.threads)
            curves[label] = np.asarray(result.state_drift).reshape(args.streams, args.frames)
            scores[label] = result.worst_score
    frames = [f for f in CHECKPOINTS if f <= args.frames]
    print(f"Hidden-state drift ||h - h_fp32|| / ||h_fp32|| by frame, median (max) over {args.streams} streams "
          f"of {args.frames} frames; growth = the largest median after frame 10 / the median at frame 10\n")
    print("| variant | " + " | ".join(f"frame {f}" for f in frames)
          + " | growth after frame 10 | worst score change |")
    print("|---|" + "---:|" * (len(frames) + 2))
    for label, c in curves.items():
        cells = [f"{np.median(c[:, f - 1]):.4f} ({c[:, f - 1].max():.4f})" for f in frames]
        medians = np.median(c, axis=0)
        at10 = max(float(medians[min(9, args.frames - 1)]), 1e-12)
        growth = float(medians[10:].max() / at10) if args.frames > 10 else 1.0
        print(f"| {label} | " + " | ".join(cells) + f" | {growth:.2f} | {scores[label]:.3f} |")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        x = np.arange(1, args.frames + 1)
        for label, c in curves.items():
            ax.plot(x, np.median(c, axis=0), label=f"{label} (median)")
            ax.fill_between(x, c.min(axis=0), c.max(axis=0), alpha=0.2)
        ax.set_yscale("log")
        ax.set_xlabel("frame of the stream (state carried)")
        ax.set_ylabel("relative L2 state difference vs FP32")
        ax.set_title("TimePillars hidden-state drift (lite-120m, synthetic test)")
        ax.legend()
        fig.tight_layout()
        out = Path(args.plot)
        tmp_png = out.with_name(f".{out.name}.tmp.png")
        fig.savefig(tmp_png, dpi=110)
        tmp_png.replace(out)
        print(f"\nplot: {out}")


def fp16_predictions(args: argparse.Namespace) -> None:
    from tp_plugin.data.drive import RecordedDrive
    from tp_plugin.eval.jsonl import write_boxes_jsonl
    from tp_plugin.export.precision import fp16_copy
    from tp_plugin.postprocess import PostprocessConfig
    from tp_plugin.runtime import StreamingDetector
    from tp_plugin.runtime.session import GraphSession

    detector = StreamingDetector(args.fp32, threads=args.threads,
                                 postprocess=PostprocessConfig(score_threshold=args.score_threshold))
    predictions = {}
    with tempfile.TemporaryDirectory() as tmp:
        half = fp16_copy(Path(args.fp32) / "dense.onnx", Path(tmp) / "dense16.onnx")
        detector.dense = GraphSession(half, detector.manifest.graphs["dense.onnx"], args.threads)
        for item in RecordedDrive(args.scans).scans():
            predictions[item.frame_id] = detector.step(item.scan, force_reset="gap" if item.after_gap else None)
    n = write_boxes_jsonl(args.out, predictions)
    print(f"wrote {n} FP16 detections of {len(predictions)} frames to {args.out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("drift", help="hidden-state drift of FP16 and INT8 against FP32 over long streams")
    d.add_argument("--fp32", required=True, help="a FP32 `tp export` folder of a recurrent model")
    d.add_argument("--int8", action="append", metavar="[LABEL=]DIR",
                   help="a `tp export --int8` folder of the same model (repeatable)")
    d.add_argument("--frames", type=int, default=60)
    d.add_argument("--streams", type=int, default=3)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--threads", type=int, default=2)
    d.add_argument("--plot", default=None)
    d.set_defaults(func=drift)
    p = sub.add_parser("fp16-predictions", help="stream a drive through the FP16 copy of dense.onnx")
    p.add_argument("--fp32", required=True)
    p.add_argument("--scans", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--score-threshold", type=float, default=0.05)
    p.add_argument("--threads", type=int, default=2)
    p.set_defaults(func=fp16_predictions)
    args = parser.parse_args()
    args.func(args)


if __name__ == "__main__":
    main()
