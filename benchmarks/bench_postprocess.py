"""Benchmark of decode + rotated NMS at the evaluation score floor (0.05): before vs after, time and mAP.

    .venv/bin/python benchmarks/bench_postprocess.py [--frames 12] [--repeats 3] [--baseline-rev 8b57ac3]
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_postprocess.py --real --frames 60 --baseline-rev 7aa1680

--real times the same on trained head maps instead: the shipped TimePillars and PointPillars
lite-120m weights on the synthetic world's test frames (as `tp eval` runs them), with the candidate
count above the floor and the mAP of before and after.

Head maps are painted from the ground-truth boxes of the synthetic world's val split, as a trained
anchor-free head would output them: per object an oriented Gaussian blob of class probability
(peak drawn per class, some objects weak), a few false-positive blobs, and low-level noise scores
(0.05-0.2) on every cell, so thousands of cells pass the 0.05 floor. Each blob cell decodes to a
jittered copy of its object's box, each noise cell to a class-sized box at the cell. Rows: noise
``iid`` (independent per cell: the worst case for the local-maximum filter) or ``smooth`` (a
blurred random field, closer to a trained network's low scores); "wide blobs" (sigma 0.7 instead
of 0.4 of the object's extent: far more overlapping duplicates, the slowest case before); and
"pedestrian crowds", groups of 3-6 pedestrians 0.5-1.5 m apart, where the local-maximum filter
loses people.

"before" is the post-processing at git revision --baseline-rev (loaded from ``git show``), "after"
the working tree's ``postprocess()`` with its default PostprocessConfig (exact NMS), "+peaks" the
same with ``local_max_kernel=3``; all at the score floor 0.05, on the same maps one after the other,
with the mAP of each from tp_plugin.eval.metrics.evaluate.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import tp_plugin.data  # noqa: E402,F401  (registers the datasets; the models are not needed)
from tp_plugin.data.types import CLASS_NAMES, BevGrid, Boxes  # noqa: E402
from tp_plugin.eval.metrics import evaluate  # noqa: E402
from tp_plugin.postprocess.pipeline import PostprocessConfig, postprocess  # noqa: E402
from tp_plugin.registries import DATASETS  # noqa: E402

EXTENT = BevGrid(x_range=(0.0, 120.0), y_range=(-40.0, 40.0))
PEAK = {0: (0.45, 0.95), 1: (0.3, 0.85), 2: (0.3, 0.85)}  # per-class peak probability range
MEAN_SIZE = np.array([[4.5, 1.9, 1.6], [1.8, 0.7, 1.6], [0.7, 0.7, 1.75]])
SCORE_FLOOR = 0.05
BASELINE_MODULES = ("rotated_iou", "nms", "decode", "pipeline")

Maps = tuple[torch.Tensor, torch.Tensor]


def _object_blob(prob: np.ndarray, owner_score: np.ndarray, box_map: np.ndarray, grid: BevGrid,
                 box: np.ndarray, label: int, peak: float, rng: np.random.Generator, spread: float) -> None:
    """Paint one object's oriented Gaussian (sigma = extent * spread, at least 0.3 m) and its boxes."""
    x, y, z, length, width, height, yaw = box
    c = grid.cell_size
    s_l, s_w = max(0.3, length * spread), max(0.3, width * spread)
    reach = 3 * max(s_l, s_w) + c
    i0, i1 = max(0, int((x - reach) / c)), min(grid.nx, int((x + reach) / c) + 1)
    j0 = max(0, int((y - reach - grid.y_range[0]) / c))
    j1 = min(grid.ny, int((y + reach - grid.y_range[0]) / c) + 1)
    if i0 >= i1 or j0 >= j1:
        return
    ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
    cx, cy = grid.x_range[0] + (ii + 0.5) * c, grid.y_range[0] + (jj + 0.5) * c
    along = (cx - x) * np.cos(yaw) + (cy - y) * np.sin(yaw)
    across = -(cx - x) * np.sin(yaw) + (cy - y) * np.cos(yaw)
    d2 = (along / s_l) ** 2 + (across / s_w) ** 2
    value = peak * np.exp(-0.5 * d2)
    win = (slice(i0, i1), slice(j0, j1))
    better = value > owner_score[win]
    if not better.any():
        return
    prob[label][win] = np.maximum(prob[label][win], value)
    owner_score[win] = np.where(better, value, owner_score[win])
    n = int(better.sum())
    bi, bj = ii[better], jj[better]
    jitter = 0.08 + 0.12 * np.sqrt(d2[better])  # outer cells regress worse
    px = x + rng.normal(0, 1, n) * jitter
    py = y + rng.normal(0, 1, n) * jitter
    dims = np.array([length, width, height]) * (1 + rng.normal(0, 0.05, (n, 3)))
    pyaw = yaw + rng.normal(0, 0.05, n)
    _write_boxes(box_map, grid, bi, bj, px, py, np.full(n, z), dims, pyaw)


def _write_boxes(box_map: np.ndarray, grid: BevGrid, ii: np.ndarray, jj: np.ndarray, x: np.ndarray,
                 y: np.ndarray, z: np.ndarray, dims: np.ndarray, yaw: np.ndarray) -> None:
    c = grid.cell_size
    box_map[0, ii, jj] = x - (grid.x_range[0] + (ii + 0.5) * c)
    box_map[1, ii, jj] = y - (grid.y_range[0] + (jj + 0.5) * c)
    box_map[2, ii, jj] = z
    box_map[3:6, ii, jj] = np.abs(dims).T
    box_map[6, ii, jj] = np.sin(yaw)
    box_map[7, ii, jj] = np.cos(yaw)


def _noise(rng: np.random.Generator, shape: tuple[int, int], kind: str) -> np.ndarray:
    """Scores in [0.05, 0.2] on every cell: independent, or a blurred (spatially smooth) field."""
    field = rng.uniform(0, 1, shape)
    if kind == "smooth":
        t = torch.from_numpy(field)[None, None]
        kernel = torch.ones(1, 1, 5, 5, dtype=t.dtype) / 25
        for _ in range(2):
            t = torch.nn.functional.conv2d(torch.nn.functional.pad(t, (2, 2, 2, 2), mode="replicate"), kernel)
        field = t[0, 0].numpy()
        field = (field - field.min()) / max(field.max() - field.min(), 1e-12)
    return 0.05 + 0.15 * field


def head_maps(gt: Boxes, grid: BevGrid, rng: np.random.Generator, noise: str = "iid",
              false_positives: int = 6, spread: float = 0.4) -> Maps:
    """cls_logits (1, 4, H, W) and box (1, 8, H, W) a trained head could output for this frame.

    spread: the blobs' sigma as a fraction of the object's extent (0.4: scores above the noise
    reach a little past the box).
    """
    shape = (grid.nx, grid.ny)
    c = grid.cell_size
    prob = np.zeros((len(CLASS_NAMES), *shape))
    noise_label = rng.integers(0, len(CLASS_NAMES), shape)
    noise_score = _noise(rng, shape, noise)
    ii, jj = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    np.put_along_axis(prob, noise_label[None], noise_score[None], axis=0)
    box_map = np.zeros((8, *shape))
    dims = MEAN_SIZE[noise_label] * (1 + rng.normal(0, 0.1, (*shape, 3)))
    _write_boxes(box_map, grid, ii.ravel(), jj.ravel(),
                 (grid.x_range[0] + (ii + 0.5) * c + rng.uniform(-c, c, shape)).ravel(),
                 (grid.y_range[0] + (jj + 0.5) * c + rng.uniform(-c, c, shape)).ravel(),
                 np.full(ii.size, 0.8), dims.reshape(-1, 3), rng.uniform(-np.pi, np.pi, ii.size))
    owner = noise_score.copy()
    rows = np.column_stack([gt.center, gt.size, gt.yaw])
    for box, label in zip(rows, gt.label, strict=True):
        lo, hi = PEAK[int(label)]
        weak = rng.uniform() < 0.15  # objects the detector barely sees
        peak = rng.uniform(0.1, 0.3) if weak else rng.uniform(lo, hi)
        _object_blob(prob, owner, box_map, grid, box, int(label), peak, rng, spread)
    for _ in range(false_positives):
        label = int(rng.integers(0, len(CLASS_NAMES)))
        fake = np.array([rng.uniform(5, 115), rng.uniform(-35, 35), 0.8, *MEAN_SIZE[label],
                         rng.uniform(-np.pi, np.pi)])
        _object_blob(prob, owner, box_map, grid, fake, label, rng.uniform(0.1, 0.5), rng, spread)
    total = prob.sum(axis=0)
    scale = np.where(total > 0.98, 0.98 / np.maximum(total, 1e-12), 1.0)
    prob *= scale
    background = 1.0 - prob.sum(axis=0)
    logits = np.log(np.maximum(np.concatenate([background[None], prob]), 1e-9))
    return torch.from_numpy(logits[None].astype(np.float32)), torch.from_numpy(box_map[None].astype(np.float32))


def crowd(gt: Boxes, rng: np.random.Generator, groups: int = 4) -> Boxes:
    """gt plus groups of 3-6 pedestrians whose centres stand 0.5-1.5 m apart (a queue, a crossing)."""
    extra = []
    for _ in range(groups):
        base = np.array([rng.uniform(10, 90), rng.uniform(-25, 25)])
        heading = rng.uniform(-np.pi, np.pi)
        step = np.array([np.cos(heading), np.sin(heading)])
        pos = base.copy()
        for _ in range(int(rng.integers(3, 7))):
            extra.append([*pos, 0.9, 0.7, 0.7, 1.75, rng.uniform(-np.pi, np.pi)])
            pos = pos + step * rng.uniform(0.5, 1.5) + rng.normal(0, 0.15, 2)
    rows = np.array(extra)
    return Boxes(np.concatenate([gt.center, rows[:, :3]]), np.concatenate([gt.size, rows[:, 3:6]]),
                 np.concatenate([gt.yaw, rows[:, 6]]), np.concatenate([gt.label, np.full(len(rows), 2)]),
                 ignore=np.concatenate([gt.ignore, np.zeros(len(rows), bool)]))


def load_baseline(rev: str) -> Callable[..., list[Boxes]]:
    """postprocess() as it was at git revision rev, imported from `git show` under a private name."""
    package = f"_postprocess_{rev}"
    sys.modules[package] = types.ModuleType(package)
    for name in BASELINE_MODULES:
        source = subprocess.run(["git", "show", f"{rev}:tp_plugin/postprocess/{name}.py"], cwd=ROOT,
                                check=True, capture_output=True, text=True).stdout
        source = source.replace("tp_plugin.postprocess.", f"{package}.")
        spec = importlib.util.spec_from_loader(f"{package}.{name}", loader=None)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        exec(compile(source, f"{rev}:{name}.py", "exec"), module.__dict__)
    pipeline = sys.modules[f"{package}.pipeline"]
    config = pipeline.PostprocessConfig(score_threshold=SCORE_FLOOR)
    return lambda cls, box, grid: pipeline.postprocess(cls, box, grid, config)


def timed(fn: Callable[[], list[Boxes]], repeats: int) -> tuple[float, Boxes]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out[0]


def same_boxes(a: Boxes, b: Boxes) -> bool:
    return len(a) == len(b) and all(np.array_equal(getattr(a, k), getattr(b, k))
                                    for k in ("center", "size", "yaw", "label", "score"))


class Case(NamedTuple):
    cell: float
    noise: str = "iid"
    spread: float = 0.4
    crowds: bool = False

    def label(self, grid: BevGrid) -> str:
        extra = [f"{self.noise} noise"] + (["wide blobs"] if self.spread > 0.4 else []) + (
            ["pedestrian crowds"] if self.crowds else [])
        return f"{grid.nx} x {grid.ny} ({self.cell} m), {', '.join(extra)}"


CASES = (Case(0.8), Case(0.4), Case(0.4, "smooth"), Case(0.4, spread=0.7), Case(0.8, crowds=True),
         Case(0.4, crowds=True))


def run_case(frames: list, case: Case, before: Callable[..., list[Boxes]], repeats: int,
             seed: int) -> dict[str, float]:
    """Per-frame medians of the three timings, whether after's boxes equal before's, and the mAPs."""
    grid = BevGrid(EXTENT.x_range, EXTENT.y_range, EXTENT.z_range, case.cell)
    after = PostprocessConfig(score_threshold=SCORE_FLOOR)
    peaks = PostprocessConfig(score_threshold=SCORE_FLOOR, local_max_kernel=3)
    methods = {
        "before": before,
        "after": lambda c, b, g: postprocess(c, b, g, after),
        "peaks": lambda c, b, g: postprocess(c, b, g, peaks),
    }
    gt: dict[str, Boxes] = {}
    pred: dict[str, dict[str, Boxes]] = {name: {} for name in methods}
    times: dict[str, list[float]] = {name: [] for name in methods}
    identical = True
    for k, frame in enumerate(frames):
        rng = np.random.default_rng([seed, k])
        boxes = crowd(frame.boxes, rng) if case.crowds else frame.boxes
        cls, box = head_maps(boxes, grid, rng, case.noise, spread=case.spread)
        gt[frame.frame_id] = boxes
        for name, fn in methods.items():
            t, pred[name][frame.frame_id] = timed(lambda fn=fn, cls=cls, box=box: fn(cls, box, grid), repeats)
            times[name].append(t)
        identical &= same_boxes(pred["before"][frame.frame_id], pred["after"][frame.frame_id])
    result: dict[str, float] = {f"{name}_ms": 1e3 * float(np.median(t)) for name, t in times.items()}
    for name in methods:
        metrics = evaluate(gt, pred[name])
        result[f"map_{name}"] = metrics.map
        result[f"ped_{name}"] = metrics.classes["Pedestrian"].ap
    result["identical"] = float(identical)
    return result


REAL_WEIGHTS = ("timepillars-lite-120m-synth-v1", "pointpillars-lite-120m-synth-v1")


def real_heads(weights: str, frames: list) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], BevGrid, float]:
    """The head maps of each frame from shipped weights, as evaluation runs the model, and the forward s/frame."""
    from tp_plugin.eval.inference import keyframe_heads
    from tp_plugin.models.pretrained import build_model, get_weights

    model = build_model(get_weights(weights).model, weights=weights)
    model.eval()
    heads = []
    t0 = time.perf_counter()
    for frame in frames:  # one frame per forward; a hidden-state model streams its past scans first
        out = keyframe_heads(model, [frame])
        heads.append((out.cls_logits, out.box))
    return heads, model.head_grid, (time.perf_counter() - t0) / max(1, len(frames))


def run_real(weights: str, frames: list, before: Callable[..., list[Boxes]], repeats: int) -> dict[str, float]:
    """Decode + NMS on a trained model's head maps: before vs after, interleaved per frame, and the mAPs."""
    from tp_plugin.postprocess.decode import decode_head_maps

    heads, grid, forward_s = real_heads(weights, frames)
    config = PostprocessConfig(score_threshold=SCORE_FLOOR)
    methods = {"before": before, "after": lambda c, b, g: postprocess(c, b, g, config)}
    gt = {f.frame_id or f"{k:06d}": f.boxes for k, f in enumerate(frames)}
    pred: dict[str, dict[str, Boxes]] = {name: {} for name in methods}
    best = {name: [np.inf] * len(frames) for name in methods}
    candidates = []
    for k, ((cls, box), key) in enumerate(zip(heads, gt, strict=True)):
        candidates.append(len(decode_head_maps(cls, box, grid, SCORE_FLOOR)[0]))  # no cap
        for _ in range(repeats):  # interleaved; the minimum is the run least disturbed by other jobs
            for name, fn in methods.items():
                t0 = time.perf_counter()
                pred[name][key] = fn(cls, box, grid)[0]
                best[name][k] = min(best[name][k], time.perf_counter() - t0)
    cap = PostprocessConfig().max_candidates or 0
    result: dict[str, float] = {f"{name}_ms": 1e3 * float(np.median(t)) for name, t in best.items()}
    result.update(forward_ms=1e3 * forward_s, cand_median=float(np.median(candidates)),
                  cand_max=float(max(candidates)), cap_hits=float(sum(c > cap for c in candidates)),
                  identical=float(all(same_boxes(pred["before"][k], pred["after"][k]) for k in gt)))
    for name in methods:
        result[f"map_{name}"] = evaluate(gt, pred[name]).map
    return result


def main_real(args: argparse.Namespace) -> None:
    """--real: shipped weights on synthetic test frames (what `tp eval` scores), one markdown table."""
    ds = DATASETS.build({"type": "synthetic", "split": "test", "num_frames": args.frames})
    frames = [ds[i] for i in range(len(ds))]
    before = load_baseline(args.baseline_rev)
    rows = []
    for weights in REAL_WEIGHTS:
        r = run_real(weights, frames, before, args.repeats)
        same = "identical boxes" if r["identical"] else "DIFFERENT boxes"
        rows.append(f"| {weights} | {r['cand_median']:.0f} (max {r['cand_max']:.0f}) | {r['cap_hits']:.0f} "
                    f"| {r['forward_ms']:.0f} | {r['before_ms']:.1f} | {r['after_ms']:.1f} "
                    f"| {r['before_ms'] / r['after_ms']:.2f}x | {r['map_before']:.4f} "
                    f"| {r['map_after'] - r['map_before']:+.4f} ({same}) |")
        print(f"done: {weights}", file=sys.stderr, flush=True)
    command = ".venv/bin/python benchmarks/bench_postprocess.py " + " ".join(sys.argv[1:])
    print(f"Command: `OMP_NUM_THREADS=1 {command.strip()}`. Machine: {platform.machine()}, {os.cpu_count()} "
          f"visible cores, possibly shared with other jobs (load average {os.getloadavg()[0]:.1f} at the end), "
          f"torch {torch.__version__}, numpy {np.__version__}, 1 torch thread. Synthetic test split, "
          f"{len(frames)} frames, head maps from the shipped weights (one forward per frame, past scans "
          f"streamed as in evaluation), score floor {SCORE_FLOOR}, evaluation's PostprocessConfig. Per-frame "
          f"time = the minimum of {args.repeats} interleaved runs of decode + NMS, then the median over frames; "
          f"before = `postprocess()` at {args.baseline_rev}, after = this tree's. Candidates = cells above "
          "the floor before the 4,096 cap; cap hits = frames with more.\n")
    print("| weights | candidates / frame, median | cap hits | forward (ms/frame) | before (ms/frame) "
          "| after (ms/frame) | speed-up | mAP before | after: mAP diff |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    print("\n".join(rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=12, help="val frames per case")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per frame and method")
    parser.add_argument("--baseline-rev", default="8b57ac3", help="git revision of the 'before' code")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--real", action="store_true",
                        help="head maps of the shipped weights on synthetic test frames instead of painted ones")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.real:
        main_real(args)
        return
    ds = DATASETS.build({**DATASETS.preset_config("synthetic", "fast"), "split": "val"})
    frames = [ds[i] for i in range(args.frames)]
    before = load_baseline(args.baseline_rev)
    rows = []
    for case in CASES:
        r = run_case(frames, case, before, args.repeats, args.seed)
        name = case.label(BevGrid(EXTENT.x_range, EXTENT.y_range, EXTENT.z_range, case.cell))
        same = "identical" if r["identical"] else "DIFFERENT"
        rows.append(f"| {name} | {r['before_ms']:.0f} | {r['after_ms']:.1f} | {r['before_ms'] / r['after_ms']:.0f}x "
                    f"| {r['map_before']:.4f} | {r['map_after'] - r['map_before']:+.4f} ({same}) "
                    f"| {r['peaks_ms']:.1f} | {r['map_peaks'] - r['map_before']:+.4f} "
                    f"| {r['ped_before']:.3f} / {r['ped_after']:.3f} / {r['ped_peaks']:.3f} |")
        print(f"done: {name}", file=sys.stderr, flush=True)
    command = ".venv/bin/python benchmarks/bench_postprocess.py " + " ".join(sys.argv[1:])
    load = os.getloadavg()[0]
    print(f"Command: `{command.strip()}`. Machine: {platform.machine()}, {os.cpu_count()} visible cores "
          f"shared with other jobs (load average {load:.1f} at the end), torch {torch.__version__}, "
          f"numpy {np.__version__}, 1 torch thread. Synthetic val split, first {args.frames} frames, "
          f"score floor {SCORE_FLOOR}; per-frame time = median of {args.repeats} runs of decode + NMS, "
          "then the median over frames. before = `postprocess()` at "
          f"{args.baseline_rev}; after = this tree's default `PostprocessConfig` (exact NMS); "
          "+peaks = after with `local_max_kernel=3`. mAP diff = mAP - mAP before; identical = the same "
          "boxes and scores as before on every frame.\n")
    print("| head maps | before (ms/frame) | after (ms/frame) | speed-up | mAP before | after: mAP diff "
          "| +peaks (ms/frame) | +peaks: mAP diff | Pedestrian AP before / after / +peaks |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
