"""What a narrower TimePillars memory would buy per frame (issue 24): untrained exports, timed beside PointPillars.

    .venv/bin/python benchmarks/bench_tp_variants.py [--hidden 16 8 4] [--frames 30] [--threads 2]

TimePillars `lite-120m-skip` (the shipped TimePillars' preset: the head reads the backbone beside the memory) is
exported with memory.hidden_channels (= the warped state's channels, motion.channels) set to each --hidden value,
and PointPillars `lite-120m` beside it; the graphs' cost does not depend on the weights, so the exports are
untrained (`init_seed` 0, no parity checks). Each export streams the same synthetic 128-beam scans through its
StreamingDetector (state carried), the detectors taking turns frame by frame, in one process (threads that do not
spin); per frame the encoder, the dense step (dense.onnx and, for TimePillars, the host's gate maps) and their sum.
Medians over the frames after the first two. A smaller reach is not among the variants: the config refuses a
`motion.max_shift_cells` below what the ZOD-like motion range needs on the grid (6 cells at lite-120m's 0.8 m).
What a variant costs in mAP needs its training (benchmarks/study.py); this measures only what it buys.
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def timepillars_config(hidden: int) -> dict[str, Any]:
    """The lite-120m-skip config with a memory (and warped state) of `hidden` channels."""
    from tp_plugin.registries import MODELS

    cfg = copy.deepcopy(MODELS.preset_config("timepillars", "lite-120m-skip"))
    width = cfg["head"]["in_channels"] - cfg["memory"]["hidden_channels"]  # the backbone's output channels
    cfg["memory"]["hidden_channels"] = hidden
    cfg["motion"]["channels"] = hidden
    cfg["head"]["in_channels"] = width + hidden
    return {"type": "timepillars", **cfg}


def export_untrained(cfg: dict[str, Any], out: Path) -> Path:
    import torch

    from tp_plugin.export import export
    from tp_plugin.registries import MODELS

    torch.manual_seed(0)
    export(MODELS.build(cfg).eval(), out, init_seed=0, parity_steps=0)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hidden", nargs="+", type=int, default=[16, 8, 4])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    import torch

    from tp_plugin.registries import MODELS, load_builtins
    from tp_plugin.runtime import StreamingDetector
    from tp_plugin.runtime.sources import synthetic_sequence

    torch.set_num_threads(1)  # as `tp run`
    load_builtins()
    with tempfile.TemporaryDirectory() as tmp:
        folders = {"pointpillars lite-120m": export_untrained(
            {"type": "pointpillars", **MODELS.preset_config("pointpillars", "lite-120m")}, Path(tmp) / "pp")}
        for h in args.hidden:
            folders[f"timepillars lite-120m-skip, memory {h}"] = export_untrained(timepillars_config(h),
                                                                                  Path(tmp) / f"tp{h}")
        detectors = {name: StreamingDetector(folder, threads=args.threads) for name, folder in folders.items()}
        grid = next(iter(detectors.values())).grid
        scans = synthetic_sequence(args.frames, seed=0, grid=grid).scans
        rows: dict[str, list[dict[str, float]]] = {name: [] for name in detectors}
        for scan in scans:
            for name, det in detectors.items():
                det.infer(scan)
                assert det.last is not None
                ms = det.last.latency_ms
                rows[name].append({"encoder": ms["encoder"], "dense": ms["dense"],
                                   "graphs": ms["encoder"] + ms["dense"]})
    med = {name: {k: statistics.median(r[k] for r in rs[2:] or rs) for k in ("encoder", "dense", "graphs")}
           for name, rs in rows.items()}
    base = med["pointpillars lite-120m"]
    print(f"Command: `.venv/bin/python benchmarks/bench_tp_variants.py {' '.join(argv or sys.argv[1:])}`. Machine: "
          f"{platform.machine()}, {os.cpu_count()} cores (load average {os.getloadavg()[0]:.1f} at the end), "
          f"onnxruntime {args.threads} intra-op threads; {args.frames} synthetic scans, medians after the first two.\n")
    print("| export | encoder ms | dense ms (with host gate maps) | encoder + dense ms | / PointPillars |")
    print("|---|---:|---:|---:|---:|")
    for name, m in med.items():
        ratio = m["graphs"] / base["graphs"]
        print(f"| {name} | {m['encoder']:.1f} | {m['dense']:.1f} | {m['graphs']:.1f} | {ratio:.3f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
