"""Per-frame latency of the streaming onnxruntime runtime (StreamingDetector) per model and preset.

For each (model, preset): build the model (seed 0), export it through the gate into a temporary
folder, stream a synthetic sequence through `StreamingDetector` and report the median per-frame
latency of each stage over the frames after the first (onnxruntime's warm-up): host preparation
(aggregation, range filter, N_t matching), encoder.onnx, dense.onnx (with the ego map), decode + NMS.

    .venv/bin/python benchmarks/bench_runtime.py [--presets tiny zod-120m] [--models ...] [--frames 6]
        [--threads 2] [--write-docs docs/benchmarks.md]

With --write-docs the "## Export and runtime" section of that file is replaced (or appended), atomically.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from docs_section import replace_section

SECTION = "## Export and runtime"
STAGES = ("prepare", "encoder", "dense", "postprocess", "total")


def bench(name: str, preset: str, frames: int, threads: int) -> dict[str, object]:
    from tp_plugin.export import export
    from tp_plugin.registries import MODELS, load_builtins
    from tp_plugin.runtime import StreamingDetector
    from tp_plugin.runtime.sources import synthetic_sequence

    load_builtins()
    torch.manual_seed(0)
    model = MODELS.build(MODELS.preset_config(name, preset)).eval()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        result = export(model, Path(tmp) / "export", preset=preset)
        export_s = time.perf_counter() - t0
        sizes = {f: e.bytes for f, e in result.manifest.files.items()}
        detector = StreamingDetector(result.directory, threads=threads)
        data_preset = "fast" if preset == "tiny" else "paper"
        seq = synthetic_sequence(frames, seed=0, grid=detector.grid, preset=data_preset)
        per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
        points = []
        for scan in seq.scans:
            detector.step(scan)
            info = detector.last
            for s in STAGES:
                per_stage[s].append(info.latency_ms[s])
            points.append(info.num_valid)
    steady = {s: statistics.median(v[1:] or v) for s, v in per_stage.items()}
    return {"model": name, "preset": preset, "export_s": export_s, "sizes": sizes, "frames": frames,
            "valid": int(statistics.median(points)), "ms": steady, "first_ms": per_stage["total"][0],
            "lint": result.report.verdict, "data": data_preset}


def section(rows: list[dict[str, object]], argv: list[str], threads: int) -> str:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    cmd = " ".join(["benchmarks/bench_runtime.py", *argv])
    lines = [
        SECTION,
        "",
        f"Command: `.venv/bin/python {cmd}`. Machine: {platform.machine()}, {os.cpu_count()} visible cores "
        f"shared with other jobs (load average {load:.1f} at the end: treat the numbers as upper bounds), "
        f"onnxruntime CPUExecutionProvider with {threads} intra-op threads, torch {torch.__version__}. "
        "Each model is exported through the gate (`export()`, lint orin-dla-trt10), then a synthetic sequence "
        "is streamed through `tp_plugin.runtime.StreamingDetector`: the medians are over the frames after the "
        "first (onnxruntime's warm-up, shown separately). `prepare` = past-scan aggregation + range filter + "
        "N_t matching (numpy); `encoder` = encoder.onnx; `dense` = dense.onnx (plus the ego map); `post` = "
        "decode + rotated NMS. Synthetic data: `fast` LiDAR (32 beams) for tiny, `paper` (128 beams, "
        "~190k points) for zod-120m. Untrained weights (the head's class prior keeps NMS small).",
        "",
        "| model | preset | frames | valid points | prepare ms | encoder ms | dense ms | post ms | total ms "
        "| Hz | first frame ms | export s | encoder.onnx MB | dense.onnx MB |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        ms = r["ms"]
        sizes = r["sizes"]
        lines.append(
            f"| {r['model']} | {r['preset']} | {r['frames']} | {r['valid']:,} | {ms['prepare']:.1f} | "
            f"{ms['encoder']:.1f} | {ms['dense']:.1f} | {ms['postprocess']:.1f} | {ms['total']:.1f} | "
            f"{1000.0 / ms['total']:.1f} | {r['first_ms']:.0f} | {r['export_s']:.0f} | "
            f"{sizes['encoder.onnx'] / 1e6:.2f} | {sizes['dense.onnx'] / 1e6:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["pointpillars", "mf_pointpillars", "timepillars"])
    parser.add_argument("--presets", nargs="+", default=["tiny", "zod-120m"])
    parser.add_argument("--frames", type=int, default=6, help="scans streamed per model (>= 2)")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--write-docs", type=Path, default=None, help=f"markdown file whose '{SECTION}' to set")
    args = parser.parse_args(argv)
    if args.frames < 2:
        parser.error("--frames must be >= 2 (the first frame is the warm-up)")
    torch.set_num_threads(1)  # torch only builds the model and the export here
    rows = []
    for preset in args.presets:
        for name in args.models:
            row = bench(name, preset, args.frames, args.threads)
            ms = row["ms"]
            print(f"{name:16s} {preset:9s} total {ms['total']:8.1f} ms (prepare {ms['prepare']:.1f}, encoder "
                  f"{ms['encoder']:.1f}, dense {ms['dense']:.1f}, post {ms['postprocess']:.1f}); first frame "
                  f"{row['first_ms']:.0f} ms; export {row['export_s']:.0f} s", flush=True)
            rows.append(row)
    text = section(rows, [a for a in argv if not a.startswith("--write-docs") and a != str(args.write_docs)],
                   args.threads)
    print(text)
    if args.write_docs is not None:
        replace_section(args.write_docs, SECTION, text)
        print(f"wrote the '{SECTION}' section of {args.write_docs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
