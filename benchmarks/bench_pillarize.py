"""Benchmark pillarize + encode (points -> BEV pseudo-image) against a plain OpenPCDet-style reference.

    .venv/bin/python benchmarks/bench_pillarize.py [--preset zod-120m] [--model pointpillars]
        [--sizes 25000 50000 100000 200000 400000] [--repeats 7] [--threads 2] [--quick] [--no-onnx]
        [--write-docs FILE]

`ours` is the registry's encoder (`model.encoder`, eval mode, no_grad) at the preset. `reference` is written
here the way OpenPCDet's dynamic pillar VFE does it: torch.unique over the cell ids of the valid points,
scatter-mean for the pillar means (decoration), a per-point Linear, BatchNorm1d (eval) and ReLU over the
(N, C) features, a scatter_reduce(amax) into the (P, C) pillars and a zero (C, L*W) canvas written at the
pillars' cells. `encoder.onnx` is the encoder exported at each size as `tp export` writes it, run by the
runtime's onnxruntime session. All run on the same weights and the same points; the script checks that they
agree.

Each size: one warm-up each, then `--repeats` rounds that time ours, the reference and the encoder's graph
path (`forward_graph`, the static-shape form eval ran before) back to back, rotating the order, so the
machine's load hits all alike; medians are reported, and a ratio is the median of the per-round ratios.
The scaling exponent is the least-squares slope of log(time) against log(N). Points: the
synthetic LiDAR-like cloud of bench_models.py (1.5 N raw points, range-filtered and matched to N).
With --write-docs the "## Pillarize + encode" section of that markdown file is replaced (or appended).

The script re-executes itself with OMP_WAIT_POLICY=PASSIVE (--omp-wait-policy; '' keeps the environment's):
on a machine whose cores are shared with other jobs, OpenMP threads that spin at every op's barrier while
their partner is descheduled cost each op milliseconds, and the timings then count ops, not work (both sides
alike, but ten times slower). Threads are pinned with torch.set_num_threads(--threads).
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

import numpy as np
import torch
import torch.nn.functional as F
from bench_models import synthetic_cloud
from docs_section import replace_section

from tp_plugin.models.encoder import PillarFeatureEncoder
from tp_plugin.models.pillars import prepare_points
from tp_plugin.registries import MODELS, load_builtins

SECTION = "## Pillarize + encode"
SIZES = (25_000, 50_000, 100_000, 200_000, 400_000)


def reference_encode(enc: PillarFeatureEncoder, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """OpenPCDet-style dynamic pillars (unique + scatter), batch 1, on `enc`'s weights: (1, C, L, W)."""
    g, pz = enc.grid, enc.pillarizer
    pts = points[0]
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    valid = mask[0] & torch.isfinite(pts).all(dim=1)
    valid &= (x >= g.x_range[0]) & (x < g.x_range[1]) & (y >= g.y_range[0]) & (y < g.y_range[1])
    valid &= (z >= g.z_range[0]) & (z < g.z_range[1])
    p = pts[valid]
    ix = torch.floor((p[:, 0] - g.x_range[0]) / g.cell_size).clamp(0, g.nx - 1).long()
    iy = torch.floor((p[:, 1] - g.y_range[0]) / g.cell_size).clamp(0, g.ny - 1).long()
    unq, inv = torch.unique(ix * g.ny + iy, return_inverse=True)
    n_pillars = unq.shape[0]
    mean = p.new_zeros(n_pillars, 3).scatter_reduce(0, inv[:, None].expand(-1, 3), p[:, :3], "mean",
                                                    include_self=False)
    centre = torch.stack([g.x_range[0] + (ix + 0.5) * g.cell_size, g.y_range[0] + (iy + 0.5) * g.cell_size,
                          torch.full_like(p[:, 0], pz.z_mid)], dim=1)
    f_center = (p[:, :3] - centre)[:, : 3 if pz.center_z else 2]
    feats = torch.cat([p, f_center, p[:, :3] - mean[inv]], dim=1)
    h = F.linear(feats, enc.linear.weight[:, :, 0])
    norm = enc.norm
    h = torch.relu(F.batch_norm(h, norm.running_mean, norm.running_var, norm.weight, norm.bias, False, 0.0, norm.eps))
    pillars = h.new_zeros(n_pillars, h.shape[1]).scatter_reduce(0, inv[:, None].expand_as(h), h, "amax",
                                                                include_self=False)
    canvas = h.new_zeros(h.shape[1], pz.num_cells)
    canvas[:, unq] = pillars.T
    return canvas.view(1, h.shape[1], g.nx, g.ny)


def inputs(model: Any, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    raw = synthetic_cloud(int(1.5 * n), model.point_dims, seed=n)
    pts, mask = prepare_points(raw, model.grid, n, model.point_dims)
    return torch.from_numpy(pts)[None], torch.from_numpy(mask)[None]


def timed(fn: Any) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def onnx_encoder(enc: PillarFeatureEncoder, points: torch.Tensor, mask: torch.Tensor, threads: int) -> Any:
    """encoder.onnx of `enc` at these static shapes (as `tp export` writes it) on the runtime's onnxruntime session."""
    import tempfile

    import onnxruntime as ort

    from tp_plugin.export.graphs import ENCODER_INPUTS, ENCODER_OUTPUTS, export_graph
    from tp_plugin.runtime.session import session_options

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "encoder.onnx"
        export_graph(enc, (points, mask), path, ENCODER_INPUTS, ENCODER_OUTPUTS)
        session = ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])
    feeds = {ENCODER_INPUTS[0]: points.numpy(), ENCODER_INPUTS[1]: mask.numpy()}
    return lambda: torch.from_numpy(session.run(None, feeds)[0])


def bench_size(enc: PillarFeatureEncoder, model: Any, n: int, repeats: int, threads: int,
               with_onnx: bool) -> dict[str, Any]:
    points, mask = inputs(model, n)
    fns = {"ours": lambda: enc(points, mask), "ref": lambda: reference_encode(enc, points, mask),
           "graph": lambda: enc.forward_graph(points, mask)}
    if with_onnx:
        fns["onnx"] = onnx_encoder(enc, points, mask, threads)
    with torch.no_grad():
        want = fns["ref"]()  # also the warm-up
        errs = {}
        for name in [k for k in fns if k != "ref"]:
            errs[name] = float((fns[name]() - want).abs().max()) / max(1.0, float(want.abs().max()))
            if not errs[name] < 1e-4:
                raise AssertionError(f"N={n}: {name} and the reference differ by {errs[name]:.2e} "
                                     "(relative to the max)")
        err = errs["ours"]
        times: dict[str, list[float]] = {k: [] for k in fns}
        names = list(fns)
        for k in range(repeats):  # rotate which goes first
            for name in names[k % len(names):] + names[:k % len(names)]:
                times[name].append(timed(fns[name]))
    row = {"n": n, "valid": int(mask.sum()), "pillars": int((want.amax(dim=1) > 0).sum()), "err": err}
    row.update({f"{k}_s": statistics.median(v) for k, v in times.items()})
    row.update({f"{k}_min_s": min(v) for k, v in times.items()})
    row["ratio"] = statistics.median(r / o for o, r in zip(times["ours"], times["ref"], strict=True))
    row["graph_ratio"] = statistics.median(r / o for o, r in zip(times["graph"], times["ref"], strict=True))
    if with_onnx:
        row["onnx_ratio"] = statistics.median(r / o for o, r in zip(times["onnx"], times["ref"], strict=True))
        row["onnx_err"] = errs["onnx"]
    return row


def exponent(rows: list[dict[str, Any]], key: str) -> float:
    n = np.log([r["n"] for r in rows])
    t = np.log([r[key] for r in rows])
    return float(np.polyfit(n, t, 1)[0])


def markdown(rows: list[dict[str, Any]], args: argparse.Namespace) -> str:
    cmd = "`" + " ".join([".venv/bin/python benchmarks/bench_pillarize.py", *sys.argv[1:]]) + "`"
    lines = [
        SECTION,
        "",
        f"Command: {cmd}. Machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads (OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}), "
        f"{os.cpu_count()} visible cores shared with other jobs (load average "
        f"{os.getloadavg()[0]:.1f} at the end). `{args.model}` encoder at preset `{args.preset}`, batch 1, eval + "
        f"no_grad; median of {args.repeats} back-to-back rounds after one warm-up. `reference` = OpenPCDet-style "
        "dynamic pillars written in the script (torch.unique, scatter-mean decoration, per-point Linear + BN + "
        "ReLU, scatter_reduce amax into pillars, zero canvas); `graph path` = the encoder's static-shape form "
        "(`forward_graph`: what eval ran before the fast path, and what training and the ONNX export run); "
        "`speed-up` = median of the per-round ratios reference / ours (and reference / graph path). "
        "`best-of` = the same ratio of the fastest rounds (less exposed to other jobs' load). "
        "Max difference: |ours - reference| relative to max(1, max |reference|)."
        + (" `encoder.onnx` = the encoder exported at that N as `tp export` writes it (the graph path, static "
           "shapes), on the runtime's onnxruntime session (CPUExecutionProvider, the same thread count, "
           "worker threads that do not spin)." if args.onnx else ""),
        "",
        "| points N | pillars | ours ms | reference ms | graph path ms | speed-up vs reference | best-of | "
        "graph path vs reference | max difference |" + (" encoder.onnx ms | encoder.onnx vs reference | "
                                                          "encoder.onnx max difference |" if args.onnx else ""),
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|" + ("---:|---:|---:|" if args.onnx else ""),
    ]
    for r in rows:
        onnx = (f" {1e3 * r['onnx_s']:.1f} | {r['onnx_ratio']:.2f}x | {r['onnx_err']:.1e} |" if args.onnx else "")
        lines.append(f"| {r['n']:,} | {r['pillars']:,} | {1e3 * r['ours_s']:.1f} | {1e3 * r['ref_s']:.1f} | "
                     f"{1e3 * r['graph_s']:.1f} | {r['ratio']:.2f}x | {r['ref_min_s'] / r['ours_min_s']:.2f}x | "
                     f"{r['graph_ratio']:.2f}x | {r['err']:.1e} |" + onnx)
    if len(rows) > 1:
        lines += ["", f"Scaling exponent (slope of log time vs log N, {rows[0]['n']:,} to {rows[-1]['n']:,} points): "
                  f"ours {exponent(rows, 'ours_s'):.2f}, reference {exponent(rows, 'ref_s'):.2f}, graph path "
                  f"{exponent(rows, 'graph_s'):.2f}."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="zod-120m")
    parser.add_argument("--model", default="pointpillars")
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="sizes 25k, 100k and 200k, 3 rounds each")
    parser.add_argument("--no-onnx", dest="onnx", action="store_false",
                        help="skip the encoder.onnx column (an export per size)")
    parser.add_argument("--write-docs", type=Path, default=None, help=f"markdown file whose '{SECTION}' to set")
    parser.add_argument("--omp-wait-policy", default="PASSIVE", help="OMP_WAIT_POLICY to run under ('' = as set)")
    args = parser.parse_args(argv)
    if args.omp_wait_policy and os.environ.get("OMP_WAIT_POLICY") != args.omp_wait_policy:
        # OpenMP reads it when torch loads it, so start again with it set (see the module docstring)
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, "OMP_WAIT_POLICY": args.omp_wait_policy})
    if args.quick:
        args.sizes, args.repeats = [25_000, 100_000, 200_000], 3
    torch.set_num_threads(args.threads)
    load_builtins()
    torch.manual_seed(0)
    model = MODELS.build(MODELS.preset_config(args.model, args.preset)).eval()
    enc = model.encoder
    with torch.no_grad():  # batch-norm statistics as after training, so the fold is not an identity
        enc.norm.running_mean.uniform_(-1, 1)
        enc.norm.running_var.uniform_(0.5, 2)
        enc.norm.weight.uniform_(0.5, 1.5)
        enc.norm.bias.uniform_(-0.5, 0.5)
    rows = []
    for n in args.sizes:
        row = bench_size(enc, model, n, args.repeats, args.threads, args.onnx)
        print(f"N={n}: ours {1e3 * row['ours_s']:.1f} ms, reference {1e3 * row['ref_s']:.1f} ms, "
              f"{row['ratio']:.2f}x", file=sys.stderr, flush=True)
        rows.append(row)
    section = markdown(rows, args)
    print(section)
    if args.write_docs is not None:
        replace_section(args.write_docs, SECTION, section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
