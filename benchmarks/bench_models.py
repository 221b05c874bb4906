"""Benchmark the models on this CPU: host preprocessing, pillarize + encode 200k points, one forward per model.

    .venv/bin/python benchmarks/bench_models.py [--preset zod-120m] [--repeats 5] [--models NAME ...]
        [--threads 2] [--write-docs docs/benchmarks.md]

Every timing is the median of `--repeats` runs after one warm-up, in eval mode under no_grad, batch 1,
on a synthetic LiDAR-like cloud (300k raw points, of which >200k fall inside the zod-120m range).
With --write-docs the "## Models" section of that markdown file is replaced (or appended), atomically;
other sections are left as they are.

Stateful models (timepillars) register how one streaming frame is timed in FORWARD_FNS.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from docs_section import replace_section

from tp_plugin.models.pillars import prepare_points
from tp_plugin.registries import MODELS, load_builtins

MODELS_TO_BENCH: tuple[str, ...] = ("pointpillars", "mf_pointpillars", "timepillars")
"""Models timed by default (add yours here once registered)."""

FORWARD_FNS: dict[str, Callable[[Any, torch.Tensor, torch.Tensor], Any]] = {}
"""name -> fn(model, points, mask) timing one frame; default is model(points, mask)."""

SECTION = "## Models"

# -- TimePillars (models B): one streaming frame = a step with a warm hidden state and a ZOD-like motion
TIMEPILLARS_MOTION = (0.9996, -0.028, 0.028, 0.9996, -2.5, 0.05)  # ~25 m/s, 0.028 rad yaw per scan


_TIMEPILLARS_INPUTS: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}


def _timepillars_inputs(model: Any, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """A warm hidden state (random, tanh-bounded like the GRU's) and TIMEPILLARS_MOTION; made once, not timed."""
    key = (id(model), batch)
    if key not in _TIMEPILLARS_INPUTS:
        gen = torch.Generator().manual_seed(0)
        h = torch.tanh(torch.randn(*model.zero_state(batch).shape, generator=gen))
        _TIMEPILLARS_INPUTS[key] = (h, torch.tensor([TIMEPILLARS_MOTION] * batch))
    return _TIMEPILLARS_INPUTS[key]


def _timepillars_frame(model: Any, points: torch.Tensor, mask: torch.Tensor) -> Any:
    h, t6 = _timepillars_inputs(model, points.shape[0])
    return model.step(points, mask, t6, h)


def _timepillars_dense(model: Any, bev: torch.Tensor) -> Any:
    h, t6 = _timepillars_inputs(model, bev.shape[0])
    return model.dense(bev, h, model.make_ego_map(t6, bev.shape[0]))


def _dense_gmacs(model: Any, name: str, bev: torch.Tensor) -> float:
    """Multiply-accumulates (1e9) of one dense pass, in its exported (DLA) form."""
    from torch.utils.flop_counter import FlopCounterMode

    from tp_plugin.models.shift_warp import export_form

    with export_form(), FlopCounterMode(display=False) as counter:
        DENSE_FNS[name](model, bev) if name in DENSE_FNS else model.dense(bev)
    return counter.get_total_flops() / 2e9


FORWARD_FNS["timepillars"] = _timepillars_frame
DENSE_FNS: dict[str, Callable[[Any, torch.Tensor], Any]] = {"timepillars": _timepillars_dense}
"""name -> fn(model, bev) timing the dense part of a model whose dense takes more than the BEV."""


def synthetic_cloud(n: int, point_dims: int, seed: int = 0) -> np.ndarray:
    """A LiDAR-like cloud around the ego: dense near, sparse far, ground plus objects, some junk rows."""
    rng = np.random.default_rng(seed)
    r = 2.0 + 150.0 * rng.uniform(size=n) ** 1.6
    a = rng.uniform(-0.35 * np.pi, 0.35 * np.pi, n)
    z = np.where(rng.uniform(size=n) < 0.6, rng.normal(0.0, 0.05, n), rng.uniform(-0.5, 3.0, n))
    cols = [r * np.cos(a), r * np.sin(a), z, rng.uniform(0, 1, n)]
    cols += [rng.choice([0.0, 0.1, 0.2], n) for _ in range(point_dims - 4)]
    pts = np.stack(cols, axis=1).astype(np.float32)
    pts[rng.choice(n, n // 1000, replace=False), 0] = np.nan
    return pts


def median_time(fn: Callable[[], Any], repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_model(name: str, preset: str, repeats: int) -> dict[str, Any]:
    torch.manual_seed(0)
    model = MODELS.build(MODELS.preset_config(name, preset)).eval()
    raw = synthetic_cloud(300_000, model.point_dims)
    pts_np, mask_np = prepare_points(raw, model.grid, model.n_points, model.point_dims)
    points, mask = torch.from_numpy(pts_np)[None], torch.from_numpy(mask_np)[None]
    forward = FORWARD_FNS.get(name, lambda m, p, k: m(p, k))
    with torch.no_grad():
        bev = model.encoder(points, mask)
        row = {
            "model": name,
            "params": sum(p.numel() for p in model.parameters()),
            "raw": len(raw),
            "valid": int(mask_np.sum()),
            "prepare_s": median_time(
                lambda: prepare_points(raw, model.grid, model.n_points, model.point_dims), repeats),
            "encoder_s": median_time(lambda: model.encoder(points, mask), repeats),
            "dense_s": median_time(lambda: DENSE_FNS[name](model, bev), repeats) if name in DENSE_FNS else
            median_time(lambda: model.dense(bev), repeats) if hasattr(model, "dense") and
            name not in FORWARD_FNS else float("nan"),
            "forward_s": median_time(lambda: forward(model, points, mask), repeats),
            "dense_gmac": _dense_gmacs(model, name, bev) if hasattr(model, "dense") else float("nan"),
        }
    return row


def markdown(rows: list[dict[str, Any]], args: argparse.Namespace) -> str:
    cmd = "`.venv/bin/python benchmarks/bench_models.py " + " ".join(sys.argv[1:]) + "`"
    lines = [
        SECTION,
        "",
        f"Command: {cmd}. Machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, {os.cpu_count()} visible cores shared with other jobs (load average "
        f"{os.getloadavg()[0]:.1f} at the end, so treat the numbers as upper bounds). Preset `{args.preset}`, "
        f"batch 1, eval + no_grad, median of {args.repeats} runs after one warm-up. Synthetic cloud: "
        "300k raw points; `prepare` = range/NaN filter + N_t matching in numpy; `encoder` = in-graph "
        "pillarize (decorate, scatter-add means) + Linear/BN/ReLU + scatter-max to (C, L, W); `dense` = "
        "backbone + head on the pseudo-image; `forward` = encoder + dense (the whole network).",
        "",
        "| model | params | valid points (N_t) | prepare ms | encoder ms | dense ms | forward ms | forward Hz |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        dense = "-" if np.isnan(r["dense_s"]) else f"{1e3 * r['dense_s']:.0f}"
        lines.append(
            f"| {r['model']} | {r['params']:,} | {r['valid']:,} | {1e3 * r['prepare_s']:.0f} | "
            f"{1e3 * r['encoder_s']:.0f} | {dense} | {1e3 * r['forward_s']:.0f} | {1 / r['forward_s']:.2f} |"
        )
    by_name = {r["model"]: r for r in rows}
    if "timepillars" in by_name and "pointpillars" in by_name:  # issue 4: per-frame cost budget 1.5x
        tp, pp = by_name["timepillars"], by_name["pointpillars"]
        lines += ["", f"TimePillars / PointPillars per-frame cost: forward {tp['forward_s'] / pp['forward_s']:.2f}x, "
                  f"dense {tp['dense_s'] / pp['dense_s']:.2f}x, dense MACs {tp['dense_gmac']:.1f} vs "
                  f"{pp['dense_gmac']:.1f} GMAC = {tp['dense_gmac'] / pp['dense_gmac']:.2f}x in the exported form "
                  "(budget 1.5x; the paper's A100 TensorRT figures give "
                  "2.17x). TimePillars' frame = `model.step` with a warm hidden state and a 25 m/s, 0.028 rad/scan "
                  "motion: the encoder, then dense = backbone, 1x1 projection to the memory width, `conv` motion "
                  "compensation of the state, ConvGRU, head on the new state."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="zod-120m")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--models", nargs="+", default=None, help=f"default: {' '.join(MODELS_TO_BENCH)}")
    parser.add_argument("--write-docs", type=Path, default=None, help="markdown file whose '## Models' section to set")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    load_builtins()
    names = args.models or [n for n in MODELS_TO_BENCH if n in MODELS.list()]
    rows = []
    for name in names:
        row = bench_model(name, args.preset, args.repeats)
        print(f"{name}: forward {1e3 * row['forward_s']:.0f} ms (encoder {1e3 * row['encoder_s']:.0f} ms, "
              f"prepare {1e3 * row['prepare_s']:.0f} ms)", flush=True)
        rows.append(row)
    section = markdown(rows, args)
    print(section)
    if args.write_docs is not None:
        replace_section(args.write_docs, SECTION, section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
