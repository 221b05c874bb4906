"""Benchmark of the synthetic world: one paper-like scan on one core, points per scan, frames, fast preset.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_synthetic.py [--scenes 12] [--repeats 3]
        [--update docs/benchmarks.md]

Prints a markdown section; --update writes it into the file as the "## Synthetic world" section
(replacing only that section, appending it when absent; other sections are left alone).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, before numpy is imported

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from docs_section import replace_section  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tp_plugin.data.synthetic import SyntheticDataset  # noqa: E402
from tp_plugin.registries import DATASETS  # noqa: E402

HEADING = "## Synthetic world"


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def measure(ds: SyntheticDataset, scenes: int, repeats: int) -> dict[str, np.ndarray]:
    """Per scene: median keyframe-scan time over repeats, scene generation time, point count."""
    scan_s, gen_s, points, envs = [], [], [], []
    for i in range(scenes):
        t_gen, scene = _timed(lambda i=i: ds.scene(i))
        times = []
        for _ in range(repeats):
            t, (scan, _) = _timed(lambda scene=scene: ds.scan(scene, 0))
            times.append(t)
        scan_s.append(np.median(times))
        gen_s.append(t_gen)
        points.append(len(scan.points))
        envs.append(scene.environment)
    return {"scan": np.array(scan_s), "gen": np.array(gen_s), "points": np.array(points), "env": np.array(envs)}


def section(args: argparse.Namespace) -> str:
    paper = SyntheticDataset(args.scenes, split="val")
    fast = DATASETS.build({**DATASETS.preset_config("synthetic", "fast"), "split": "val",
                           "num_frames": args.scenes})
    p = measure(paper, args.scenes, args.repeats)
    f = measure(fast, args.scenes, args.repeats)
    frame_s = [np.median([_timed(lambda i=i: paper[i])[0] for _ in range(max(1, args.repeats // 2))])
               for i in range(min(3, args.scenes))]
    urban = p["env"] == "urban"
    cfg = paper.settings.lidar
    lines = [
        HEADING,
        "",
        f"Command: `OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_synthetic.py --scenes {args.scenes} "
        f"--repeats {args.repeats}` (val split, seed 0; every number is a median over scenes of the median "
        f"of {args.repeats} repeats, one thread). Machine: {platform.machine()}, "
        f"{os.cpu_count()} CPUs shared with other jobs, Python {platform.python_version()}, "
        f"numpy {np.__version__}.",
        "",
        "| setting | rays per scan | scan time (s) | p90 scan time (s) | points per scan (median, min-max) |",
        "| --- | --- | --- | --- | --- |",
        f"| paper-like default ({cfg.beams} beams x {cfg.columns} columns, {cfg.max_range:g} m) | "
        f"{paper.lidar.num_rays} | {np.median(p['scan']):.3f} | {np.percentile(p['scan'], 90):.3f} | "
        f"{int(np.median(p['points']))} ({p['points'].min()}-{p['points'].max()}) |",
        f"| paper-like, urban scenes only | | {np.median(p['scan'][urban]):.3f} | "
        f"{np.percentile(p['scan'][urban], 90):.3f} | {int(np.median(p['points'][urban]))} |"
        if urban.any() else "| paper-like, urban scenes only | | - | - | - |",
        f"| `fast` preset ({fast.settings.lidar.beams} beams x {fast.settings.lidar.columns} columns) | "
        f"{fast.lidar.num_rays} | {np.median(f['scan']):.4f} | {np.percentile(f['scan'], 90):.4f} | "
        f"{int(np.median(f['points']))} ({f['points'].min()}-{f['points'].max()}) |",
        "",
        f"- Target: one paper-like scan in under 1 s on one core: median {np.median(p['scan']):.2f} s, "
        f"slowest scene {p['scan'].max():.2f} s.",
        f"- Scene generation (road, road users, clutter): median {np.median(p['gen']) * 1e3:.0f} ms.",
        f"- A whole paper-like frame (keyframe + 10 past scans, boxes, ignore flags): median "
        f"{np.median(frame_s):.2f} s.",
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--update", type=Path, default=None, help="markdown file to write the section into")
    args = parser.parse_args()
    text = section(args)
    print(text)
    if args.update is not None:
        replace_section(args.update, HEADING, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
