"""N_t at range: points per annotated object by distance bin after matching a cloud to N_t points.

PointPillars reads the keyframe, MF PointPillars the keyframe plus 2 motion-compensated scans. For
each, the input cloud of paper-world val frames is filtered to the `lite-120m` range and matched to
N_t points with `random` or `range_aware` subsampling (tp_plugin.models.pillars), and the points
inside each non-ignored Vehicle box are counted.

    .venv/bin/python benchmarks/bench_subsampling.py --frames 20 --write-docs docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BINS = ((0.0, 50.0), (50.0, 100.0), (100.0, np.inf))


def points_in_boxes(points: np.ndarray, boxes: object) -> np.ndarray:
    """Points of `points` (N, >=3) inside each box (BEV footprint and z extent), (M,) counts."""
    out = np.zeros(len(boxes.center), np.int64)
    for m in range(len(out)):
        c, s = np.cos(boxes.yaw[m]), np.sin(boxes.yaw[m])
        d = points[:, :3] - boxes.center[m]
        u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        half = boxes.size[m] / 2
        out[m] = int(np.sum((np.abs(u) <= half[0]) & (np.abs(v) <= half[1]) & (np.abs(d[:, 2]) <= half[2])))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--cache", default=str(Path.home() / ".cache" / "tp-plugin" / "render"))
    ap.add_argument("--write-docs", default=None)
    args = ap.parse_args()

    from tp_plugin.models.inputs import frame_points
    from tp_plugin.models.pillars import filter_points, match_point_count
    from tp_plugin.registries import DATASETS, MODELS, load_builtins
    from tp_plugin.train.render_cache import RenderCache

    load_builtins()
    grid = MODELS.build(MODELS.preset_config("pointpillars", "lite-120m")).grid
    ds = DATASETS.build({"type": "synthetic", "split": "val", "num_frames": args.frames})
    cache = RenderCache(ds, args.cache)
    cases = [("PointPillars (1 scan)", 1, 60_000), ("PointPillars (1 scan)", 1, 100_000),
             ("MF PointPillars (3 scans)", 3, 60_000), ("MF PointPillars (3 scans)", 3, 250_000)]
    rows = []
    in_range = {1: [], 3: []}
    stats: dict[tuple, list[list[int]]] = {}
    for i in range(args.frames):
        frame = cache.frame(i, 1 + ds.settings.num_past).frame
        keep = (frame.boxes.label == 0) & ~frame.boxes.ignore
        boxes = frame.boxes.select(keep)
        rng_bev = np.hypot(boxes.center[:, 0], boxes.center[:, 1])
        for scans in (1, 3):
            cloud = filter_points(frame_points(frame, scans, False), grid)
            in_range[scans].append(len(cloud))
            for name, s, n in cases:
                if s != scans:
                    continue
                for mode in ("random", "range_aware"):
                    pts, mask = match_point_count(cloud, n, True, np.random.default_rng(i), mode)
                    counts = points_in_boxes(pts[mask], boxes)
                    for b, (lo, hi) in enumerate(BINS):
                        stats.setdefault((name, n, mode, b), []).extend(counts[(rng_bev >= lo) & (rng_bev < hi)])
    for name, _scans, n in cases:
        for mode in ("random", "range_aware"):
            cells = [np.mean(stats[(name, n, mode, b)]) if stats[(name, n, mode, b)] else float("nan")
                     for b in range(len(BINS))]
            rows.append(f"| {name} | {n:,} | {mode} | " + " | ".join(f"{c:.1f}" for c in cells) + " |")
    text = "\n".join([
        f"Points inside the range per frame: keyframe {np.mean(in_range[1]):,.0f}, 3 aggregated scans "
        f"{np.mean(in_range[3]):,.0f} (mean over {args.frames} val frames).", "",
        "| model input | N_t | subsampling | points per Vehicle [0, 50) m | [50, 100) m | [100, inf) m |",
        "| --- | ---: | --- | ---: | ---: | ---: |", *rows])
    print(text)
    if args.write_docs:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from docs_section import replace_section

        heading = "## N_t at range: points per vehicle after subsampling (lite-120m)"
        cmd = "python benchmarks/bench_subsampling.py " + " ".join(sys.argv[1:])
        replace_section(Path(args.write_docs), heading, f"{heading}\n\nCommand: `{cmd}`.\n\n{text}\n")


if __name__ == "__main__":
    main()
