"""The warp study: how well does each ego-motion compensation move a feature map into the current frame?

    .venv/bin/python benchmarks/bench_motion_warp.py [--steps 1500] [--threads 2] [--seed 0]
        [--write-docs docs/benchmarks.md]

Each motion module is trained ALONE (no detector) on random blob feature maps (8 channels) and random
ZOD-like transforms (tp_plugin.models.warp_study): 48 x 48-cell crops at random places of the
zod-120m memory grid (0.4 m cells, x 0..120 m, y -40..40 m), so crops far from the ego see the large
rotational shifts. Scored by relative warp error on fresh crops and on the full 300 x 200 map:

- no warp: h_prev as it is;
- interpolation: the exact-geometry bilinear warp (grid_sample; GPU fallback, not DLA);
- conv, learned: the `conv` variant trained from no warp (identity) with Adam;
- conv, analytic: the same graph with the displacement set to the exact geometry (its ceiling);
- literal paper conv: one 7x7 conv over concat[h, T broadcast], trained the same way.

With --write-docs the "## Motion warp study" section of that file is replaced (or appended), atomically.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from docs_section import replace_section

from tp_plugin.data.types import BevGrid
from tp_plugin.models.motion import BilinearWarp, ConvMotion, NoWarp
from tp_plugin.models.warp_study import LiteralConvWarp, blob_warp_batch, random_crop, relative_warp_error, train_warp

SECTION = "## Motion warp study"
GRID = BevGrid().downsampled(2)  # the zod-120m memory grid
CHANNELS = 8


def evaluate(modules: dict[str, torch.nn.Module], gen: torch.Generator, crops: int, full_maps: int,
             crop: int) -> dict[str, tuple[float, float]]:
    """Mean relative warp error per module: (on crops with a 4-cell margin, on the full memory grid).

    The interpolation warp is rebuilt for each crop's geometry (it maps metres to the map's cells).
    """
    scores: dict[str, tuple[list[float], list[float]]] = {name: ([], []) for name in modules}
    grids = [(random_crop(GRID, crop, gen), 0) for _ in range(crops)] + [(GRID, 1)] * full_maps
    with torch.no_grad():
        for grid, kind in grids:
            b = blob_warp_batch(grid, 8 if kind == 0 else 2, CHANNELS, gen, margin_cells=4 if kind == 0 else 0)
            for name, module in modules.items():
                if isinstance(module, BilinearWarp):
                    module = BilinearWarp(CHANNELS, grid)
                scores[name][kind].append(relative_warp_error(module(b.prev, b.ego_map), b.target, b.valid))
    return {name: (statistics.mean(a), statistics.mean(f)) for name, (a, f) in scores.items()}


def markdown(results: dict[str, tuple[float, float]], times: dict[str, float], args: argparse.Namespace,
             losses: dict[str, list[float]]) -> str:
    cmd = "`.venv/bin/python benchmarks/bench_motion_warp.py " + " ".join(sys.argv[1:]) + "`"
    lines = [
        SECTION,
        "",
        f"Command: {cmd}. Machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, {os.cpu_count()} visible cores shared with other jobs (load average "
        f"{os.getloadavg()[0]:.1f}). Each module trained alone on random 8-channel blob maps (48 x 48-cell crops "
        f"of the zod-120m memory grid, 0.4 m cells) with ZOD-like transforms: forward U(0, 3 m), lateral "
        f"U(-0.5, 0.5 m), yaw U(-0.03, 0.03 rad) per scan; {args.steps} Adam steps of batch 8. Relative warp "
        f"error ||(pred - exact) . valid|| / ||exact . valid|| (valid: the source lies in the previous map), "
        f"mean over {args.crops} fresh crop batches (4-cell margin) and {args.full_maps} full 300 x 200 maps.",
        "",
        "| motion | DLA ops | trained | rel. warp error, crops | rel. warp error, full map | train s |",
        "|---|---|---|---:|---:|---:|",
    ]
    rows = [
        ("no warp", "yes", "-", "no warp"),
        ("interpolation (bilinear grid_sample)", "no (GPU fallback)", "-", "interpolation"),
        ("conv, learned from no warp", "yes", f"{args.steps} steps", "conv"),
        ("conv, displacement set analytically", "yes", "-", "conv analytic"),
        ("literal paper conv (7x7 on concat[h, T])", "yes", f"{args.literal_steps} steps", "literal"),
    ]
    for label, dla, trained, key in rows:
        crop, full = results[key]
        t = f"{times[key]:.0f}" if key in times else "-"
        lines.append(f"| {label} | {dla} | {trained} | {crop:.3f} | {full:.3f} | {t} |")
    tail = {k: statistics.mean(v[-50:]) for k, v in losses.items()}
    lines += ["", "Final training loss (mean of the last 50 steps): "
              + ", ".join(f"{k} {v:.4f}" for k, v in tail.items()) + ".", "",
              "- The `conv` variant (tp_plugin/models/shift_warp.py) learns a displacement that is linear in the "
              "motion values and their products with each other and with the cell coordinates, and applies it "
              "with gated one-hot shifts (coarse steps of 4 cells, then -3..3 with linear interpolation); the "
              "\"analytic\" row is the same graph with that displacement set to the exact geometry, i.e. the "
              "ceiling of the design. It stays above bilinear interpolation because the coarse boundaries "
              "blend two candidates over a 0.1-cell ramp and the stages zero-pad between them at map edges.",
              "- The literal form cannot move features by more than 3 cells (7x7) and applies the same kernel "
              "whatever T is, so it barely beats no warp; see docs/models_timepillars.md."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500, help="training steps of the conv variant")
    parser.add_argument("--literal-steps", type=int, default=600, help="training steps of the literal conv")
    parser.add_argument("--crops", type=int, default=20, help="evaluation batches of crops")
    parser.add_argument("--full-maps", type=int, default=4, help="evaluation batches (of 2) of full maps")
    parser.add_argument("--crop", type=int, default=48)
    parser.add_argument("--lr", type=float, default=0.15, help="Adam learning rate of the conv variant")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write-docs", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    times, losses = {}, {}

    conv = ConvMotion(CHANNELS)
    t0 = time.perf_counter()
    losses["conv"] = train_warp(conv, GRID, args.steps, gen, crop=args.crop, channels=CHANNELS, lr=args.lr)
    times["conv"] = time.perf_counter() - t0
    print(f"conv trained in {times['conv']:.0f} s", flush=True)

    literal = LiteralConvWarp(CHANNELS, 7)
    t0 = time.perf_counter()
    losses["literal"] = train_warp(literal, GRID, args.literal_steps, gen, crop=args.crop, channels=CHANNELS, lr=3e-3)
    times["literal"] = time.perf_counter() - t0
    print(f"literal conv trained in {times['literal']:.0f} s", flush=True)

    analytic = ConvMotion(CHANNELS, init_cell_size=GRID.cell_size).eval()
    modules = {"no warp": NoWarp(CHANNELS), "interpolation": BilinearWarp(CHANNELS, GRID), "conv": conv,
               "conv analytic": analytic, "literal": literal}
    results = evaluate(modules, torch.Generator().manual_seed(args.seed + 1), args.crops, args.full_maps, args.crop)
    for name, (crop, full) in results.items():
        print(f"{name:>14}: crops {crop:.3f}  full map {full:.3f}")
    section = markdown(results, times, args, losses)
    print(section)
    if args.write_docs is not None:
        replace_section(args.write_docs, SECTION, section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
