"""`tp demo [--out DIR]`: the main job end to end on embedded defaults, on a CPU, in about a minute.

1. build TimePillars (tiny preset; a committed checkpoint in tp_plugin/assets/ when there is one);
2. stream a synthetic sequence through it in torch (eager), carrying the hidden state;
3. export encoder.onnx + dense.onnx through the ship gate (lint for orin-dla-trt10, manifest);
4. check onnxruntime against torch on fresh random inputs and on the sequence;
5. stream the sequence again through the exported graphs (StreamingDetector), write detections and
   ground truth as JSONL, a BEV PNG of the last frame and a summary (JSON + Markdown).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

from .errors import CLIError

MODEL = "timepillars"
PRESET = "tiny"
TARGET = "orin-dla-trt10"
CHECKPOINT = Path(__file__).resolve().parents[1] / "assets" / "timepillars_tiny.safetensors"
OUTPUTS = ("export", "bev.png", "predictions.jsonl", "ground_truth.jsonl", "lint_dense.txt", "summary.json",
           "summary.md")


def register(sub: Any) -> None:
    p = sub.add_parser(
        "demo", help="build TimePillars tiny, stream a synthetic sequence, export, lint, check parity, draw BEV",
        description="The main job on embedded defaults: no download, CPU only. Writes DIR/export (the shipped "
                    "graphs + manifest), DIR/bev.png, DIR/predictions.jsonl, DIR/ground_truth.jsonl, "
                    "DIR/lint_dense.txt and DIR/summary.{json,md}.")
    p.add_argument("--out", default="tp-demo", metavar="DIR", help="output folder (default ./tp-demo)")
    p.add_argument("--frames", type=int, default=12, help="scans in the synthetic sequence (>= 10, default 12)")
    p.add_argument("--seed", type=int, default=0, help="synthetic world seed (default 0)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: all cores)")
    p.set_defaults(func=run)


def _check_out(out: Path) -> None:
    """DIR must be absent, empty or an earlier demo's output (only the demo's own files are replaced)."""
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out}: exists and is not a directory")
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir() if p.name not in OUTPUTS)
        if foreign:
            raise CLIError(f"--out {out}: holds files that are not the demo's ({', '.join(foreign[:3])}); "
                           "choose an empty or new folder")


def build_model() -> tuple[Any, str]:
    """TimePillars tiny with the committed checkpoint if there is one, else seed-0 initial weights."""
    import torch

    from tp_plugin import registries

    registries.load_builtins()
    torch.manual_seed(0)
    model = registries.MODELS.build(registries.MODELS.preset_config(MODEL, PRESET)).eval()
    if CHECKPOINT.is_file():
        from .export_cmd import load_checkpoint

        load_checkpoint(model, str(CHECKPOINT))
        return model, f"checkpoint {CHECKPOINT.name}"
    return model, "untrained (seed-0 initial weights; no checkpoint is committed yet)"


def eager_stream(model: Any, scans: list[Any]) -> tuple[list[Any], list[float]]:
    """Boxes and per-frame latency (ms) of torch eager over the scans, carrying the hidden state.

    A recurrent model runs its own streaming step, ``model.step(points, mask, transform6, state)``,
    with T(t-1 -> t) from the poses; a single-pass model its forward on the aggregated cloud.
    """
    import torch

    from tp_plugin.data.transforms import reduce_to_2d, relative_transform
    from tp_plugin.data.types import Frame
    from tp_plugin.export.graphs import is_recurrent
    from tp_plugin.models.inputs import frame_points
    from tp_plugin.models.pillars import prepare_points
    from tp_plugin.postprocess import postprocess

    recurrent = is_recurrent(model)
    window = 1 if recurrent else model.num_scans
    boxes, latency, state = [], [], None
    for k, scan in enumerate(scans):
        t0 = time.perf_counter()
        past = list(reversed(scans[max(0, k - window + 1):k]))
        cloud = frame_points(Frame(key=scan, past=past), window, model.point_dims == 5)
        points, mask = (torch.from_numpy(a[None]) for a in
                        prepare_points(cloud, model.grid, model.n_points, model.point_dims))
        with torch.no_grad():
            if recurrent:
                t6 = None if k == 0 else torch.from_numpy(reduce_to_2d(relative_transform(scan.pose,
                                                                                           scans[k - 1].pose))[None])
                head, state = model.step(points, mask, t6, state)
            else:
                head = model(points, mask)
        boxes.append(postprocess(head.cls_logits, head.box, model.head_grid)[0])
        latency.append((time.perf_counter() - t0) * 1000.0)
    return boxes, latency


def run(args: argparse.Namespace) -> int:
    from constraints.errors import LintError
    from tp_plugin.eval.jsonl import write_boxes_jsonl
    from tp_plugin.export import check_parity, export
    from tp_plugin.export.manifest import write_json_atomic
    from tp_plugin.runtime import StreamingDetector
    from tp_plugin.runtime.sources import synthetic_sequence
    from tp_plugin.viz import render_bev

    if args.frames < 10 or args.frames > 200:
        raise CLIError(f"--frames must be in [10, 200] (parity needs >= 10 steps), got {args.frames}")
    if args.threads is not None and args.threads < 1:
        raise CLIError(f"--threads must be >= 1, got {args.threads}")
    out = Path(args.out)
    _check_out(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"--out {out}: cannot create the folder ({exc.strerror or exc})") from None
    import torch

    # torch only builds, traces and checks here; its spinning OpenMP pool would fight onnxruntime's
    # threads for the cores (measured: 1.5 s instead of 18 ms per eager frame on a busy 2-core machine)
    torch.set_num_threads(1)
    start = time.perf_counter()
    steps: dict[str, float] = {}

    def step(name: str, t0: float) -> None:
        steps[name] = time.perf_counter() - t0
        print(f"      done in {steps[name]:.1f} s", flush=True)

    t0 = time.perf_counter()
    print(f"[1/6] building {MODEL} ({PRESET} preset)", flush=True)
    model, weights = build_model()
    params = sum(p.numel() for p in model.parameters())
    print(f"      {params:,} parameters, {weights}; pillar grid {model.grid.nx} x {model.grid.ny} at "
          f"{model.grid.cell_size} m, N_t = {model.n_points:,}")
    seq = synthetic_sequence(args.frames, seed=args.seed, grid=model.grid)
    step("build", t0)

    t0 = time.perf_counter()
    print(f"[2/6] streaming {len(seq.scans)} synthetic scans (10 Hz) through torch, carrying the hidden state",
          flush=True)
    eager_boxes, eager_ms = eager_stream(model, seq.scans)
    print(f"      median {statistics.median(eager_ms[1:]):.0f} ms per frame, "
          f"{sum(len(b) for b in eager_boxes)} boxes in all")
    step("eager", t0)

    t0 = time.perf_counter()
    print(f"[3/6] exporting encoder.onnx + dense.onnx and linting dense.onnx for {TARGET}", flush=True)
    try:
        result = export(model, out / "export", target=TARGET, preset=PRESET,
                        checkpoint=CHECKPOINT if CHECKPOINT.is_file() else None)
    except LintError as exc:
        print(exc.report.to_text())
        raise CLIError(f"the ship gate refused {MODEL}: dense.onnx fails {TARGET}", code=1) from None
    lint_text = result.report.to_text()
    _write_text(out / "lint_dense.txt", lint_text + "\n")
    print("      " + lint_text.splitlines()[0])
    step("export", t0)

    t0 = time.perf_counter()
    print("[4/6] checking onnxruntime against torch (fresh random inputs + the sequence, state carried)",
          flush=True)
    parity = check_parity(model, result.directory, scans=seq.scans, threads=args.threads)
    print("      " + parity.to_text())
    step("parity", t0)

    t0 = time.perf_counter()
    print("[5/6] streaming the sequence through the exported graphs (onnxruntime StreamingDetector)", flush=True)
    detector = StreamingDetector(result.directory, threads=args.threads)
    names = [f"{seq.sequence_id}-{k:04d}" for k in range(len(seq.scans))]
    predictions, runtime_ms = {}, []
    for name, scan in zip(names, seq.scans, strict=True):
        predictions[name] = detector.step(scan)
        runtime_ms.append(detector.last.latency_ms["total"])
    n_pred = write_boxes_jsonl(out / "predictions.jsonl", predictions)
    n_gt = write_boxes_jsonl(out / "ground_truth.jsonl", dict(zip(names, seq.boxes, strict=True)))
    same = [len(a) == len(b) for a, b in zip(eager_boxes, predictions.values(), strict=True)]
    print(f"      median {statistics.median(runtime_ms[1:]):.0f} ms per frame (first frame "
          f"{runtime_ms[0]:.0f} ms), {n_pred} boxes; box counts equal to torch's in {sum(same)}/{len(same)} frames")
    step("runtime", t0)

    t0 = time.perf_counter()
    print("[6/6] drawing the last frame in bird's-eye view", flush=True)
    key, past = seq.scans[-1], list(reversed(seq.scans[-4:-1]))
    g = model.grid
    png = render_bev(out / "bev.png", key, past, gt=seq.boxes[-1], pred=predictions[names[-1]],
                     x_range=(g.x_range[0] - 2.0, g.x_range[1]), y_range=g.y_range, resolution=0.1,
                     ring_step=5.0, title=f"tp demo: {MODEL} {PRESET}, {names[-1]} ({weights.split(' (')[0]})")
    step("png", t0)

    total = time.perf_counter() - start
    summary = {
        "model": MODEL, "preset": PRESET, "weights": weights, "parameters": params,
        "sequence": {"id": seq.sequence_id, "scans": len(seq.scans),
                     "points_per_scan": int(statistics.median(len(s.points) for s in seq.scans))},
        "eager": {"median_ms": statistics.median(eager_ms[1:]), "boxes": sum(len(b) for b in eager_boxes)},
        "export": {"directory": str(result.directory), "target": TARGET, "verdict": result.report.verdict,
                   "counts": result.report.counts(), "dla_share": result.report.summary.get("dla_share"),
                   "files": result.manifest["files"]},
        "parity": {"passed": parity.passed, "tolerance": parity.tolerance, "steps": parity.steps,
                   "worst_relative": parity.worst.relative, "worst_at": f"{parity.worst.case} / {parity.worst.output}",
                   "outputs_compared": len(parity.checks)},
        "runtime": {"median_ms": statistics.median(runtime_ms[1:]), "first_frame_ms": runtime_ms[0],
                    "boxes": n_pred, "ground_truth_boxes": n_gt},
        "files": {name: str(out / name) for name in OUTPUTS},
        "seconds": {**steps, "total": total},
    }
    write_json_atomic(out / "summary.json", summary)
    _write_text(out / "summary.md", summary_markdown(summary, lint_text, parity.to_text()))
    print(f"\nTimePillars {PRESET}: dense.onnx passes {TARGET} lint "
          f"({result.report.counts()['error']} errors), onnxruntime parity "
          f"{'ok' if parity.passed else 'FAILED'} (worst {parity.worst.relative:.1e} relative), "
          f"{statistics.median(runtime_ms[1:]):.0f} ms per frame on onnxruntime; {total:.0f} s in all.")
    print(f"wrote to {out}/:")
    for name, what in (("export/", "encoder.onnx, dense.onnx, manifest.json (the shipped model)"),
                       ("bev.png", "BEV picture of the last frame: points, ground truth, predictions"),
                       ("predictions.jsonl", "detections of every frame (tp eval format)"),
                       ("ground_truth.jsonl", "the synthetic ground truth (tp eval --gt ... --pred ...)"),
                       ("lint_dense.txt", "the linter's report of dense.onnx"),
                       ("summary.md", "this summary (also summary.json)")):
        print(f"  {name:<19} {what}")
    print(f"  (picture: {png})")
    if not parity.passed:
        raise CLIError(f"onnxruntime and torch disagree: {parity.to_text()}", code=1)
    return 0


def summary_markdown(s: dict[str, Any], lint_text: str, parity_text: str) -> str:
    sec = s["seconds"]
    return "\n".join([
        f"# tp demo: {s['model']} ({s['preset']})",
        "",
        f"- weights: {s['weights']}; {s['parameters']:,} parameters",
        f"- sequence: {s['sequence']['id']}, {s['sequence']['scans']} scans at 10 Hz, "
        f"~{s['sequence']['points_per_scan']:,} points per scan (synthetic 32-beam LiDAR)",
        f"- torch eager streaming: {s['eager']['median_ms']:.0f} ms per frame, {s['eager']['boxes']} boxes",
        f"- export: `{s['export']['directory']}`; lint {s['export']['target']}: {lint_text.splitlines()[0]}",
        f"- parity: {parity_text}",
        f"- onnxruntime streaming: {s['runtime']['median_ms']:.0f} ms per frame (first frame "
        f"{s['runtime']['first_frame_ms']:.0f} ms), {s['runtime']['boxes']} boxes "
        f"({s['runtime']['ground_truth_boxes']} ground-truth boxes)",
        f"- time: {sec['total']:.0f} s (build {sec['build']:.1f}, eager {sec['eager']:.1f}, export "
        f"{sec['export']:.1f}, parity {sec['parity']:.1f}, runtime {sec['runtime']:.1f}, png {sec['png']:.1f})",
        "",
        "Files: " + ", ".join(f"`{Path(p).name}`" for p in s["files"].values()),
        "",
        "Next: `tp eval --gt ground_truth.jsonl --pred predictions.jsonl`, "
        "`tp run export --data synthetic`, `tp-lint export/dense.onnx`.",
        "",
    ])


def _write_text(path: Path, text: str) -> None:
    from tp_plugin.atomic import write_text_atomic

    write_text_atomic(path, text)
