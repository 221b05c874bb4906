"""Every shipped model on the real Ouster drive: boxes per frame, and how many hold no points (issue 22).

    python benchmarks/bench_real_scans.py                       # every weights file of the index, written to docs
    python benchmarks/bench_real_scans.py --weights pointpillars-lite-120m-synth-v1 --no-docs

Each model goes the way of `tp run --weights NAME --scans DRIVE --sensor-height 1.97`: its weights
are exported into a temporary folder through the ship gate (tp_plugin.export.export, as `tp run`'s
cached export does; the parity checks are skipped with --parity-steps 0, they do not change the
graphs), then streamed by tp_plugin.runtime.run_stream over the drive read by RecordedDrive (sensor
frame lifted into the ego frame). Per frame: the model's own boxes (decode + NMS) at score >=
--score-threshold, those with fewer than 3 points of that frame's scan inside (tp_plugin.eval.support)
and those with none; the table gives min-max over the frames. A BEV picture of each model's boxes on
the last frame goes to --img-dir, and the section "Real scans" of docs/benchmarks.md is rewritten.
Models come from the weights index (`tp weights`), so a later index reruns it unchanged.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

SECTION = "## Real scans: boxes without points (issue 22)"
DRIVE = ROOT / "tests" / "assets" / "real_lidar" / "os1_drive"


class ModelRow(NamedTuple):
    weights: str
    model: str
    boxes: list[int]  # per frame
    unsupported: list[int]
    empty: list[int]
    support_ms: float  # the point-in-box count per frame: best of 5, median over frames
    picture: Path | None
    seconds: float  # export + run


def span(values: list[int]) -> str:
    return f"{min(values)}" if min(values) == max(values) else f"{min(values)}-{max(values)}"


def run_model(name: str, args: argparse.Namespace, tmp: Path) -> ModelRow:
    from tp_plugin.data.drive import RecordedDrive
    from tp_plugin.eval.support import box_support
    from tp_plugin.export import export
    from tp_plugin.postprocess import PostprocessConfig
    from tp_plugin.pretrained_index import get_weights
    from tp_plugin.runtime import StreamingDetector, drive_items, run_stream

    t0 = time.perf_counter()
    entry = get_weights(name)
    folder = tmp / name
    export(entry.build(), folder, preset=entry.preset, checkpoint=entry.path, weights=entry.name,
           parity_steps=args.parity_steps)
    detector = StreamingDetector(folder, postprocess=PostprocessConfig(score_threshold=args.score_threshold),
                                 threads=args.threads)
    drive = RecordedDrive(args.drive, sensor_height=args.sensor_height)
    items = list(drive_items(drive, lambda issue: print(f"warning: {issue}", file=sys.stderr)))
    if not items:
        raise SystemExit(f"{args.drive}: no usable scans")
    results = list(run_stream(detector, items))
    times = []
    for r, item in zip(results, items, strict=True):  # the support count alone on the same inputs, best of 5
        once = []
        for _ in range(5):
            t = time.perf_counter()
            box_support(item.scan.points, r.boxes)
            once.append((time.perf_counter() - t) * 1000.0)
        times.append(min(once))
    picture = None
    if args.img_dir is not None:
        from tp_plugin.viz import render_bev

        last = results[-1]
        Path(args.img_dir).mkdir(parents=True, exist_ok=True)
        picture = render_bev(Path(args.img_dir) / f"real_scans_{name}.png", items[-1].scan, pred=last.boxes,
                             title=f"{name} on the Ouster drive, frame {last.frame_id}: {last.support.boxes} boxes at "
                                   f"score >= {args.score_threshold:g}, {last.support.unsupported} with fewer than 3 "
                                   f"points inside, {last.support.empty} with none")
    times.sort()
    return ModelRow(name, entry.model, [r.support.boxes for r in results], [r.support.unsupported for r in results],
                    [r.support.empty for r in results], times[len(times) // 2], picture, time.perf_counter() - t0)


def table(rows: list[ModelRow], docs: Path | None, threshold: float) -> str:
    head = (f"| weights | model | frames | boxes per frame at score >= {threshold:g} | with fewer than 3 points "
            "inside | with none | BEV (last frame) |")
    lines = [head, "|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        link = "-"
        if r.picture is not None:
            rel = Path(r.picture).resolve().relative_to(docs.resolve().parent) if docs else r.picture
            link = f"[png]({rel.as_posix()})"
        lines.append(f"| {r.weights} | {r.model} | {len(r.boxes)} | {span(r.boxes)} | {span(r.unsupported)} | "
                     f"{span(r.empty)} | {link} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from tp_plugin.pretrained_index import list_weights

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", action="append", metavar="NAME",
                        help="weights to run (repeatable; default: every entry of the weights index)")
    parser.add_argument("--drive", type=Path, default=DRIVE, help="a recorded drive (default: the Ouster drive)")
    parser.add_argument("--sensor-height", type=float, default=1.97, help="as `tp run --sensor-height` (default 1.97)")
    parser.add_argument("--score-threshold", type=float, default=0.3, help="display threshold (default 0.3)")
    parser.add_argument("--parity-steps", type=int, default=0, help="the export's parity stream (default 0: skipped)")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: all cores)")
    parser.add_argument("--img-dir", type=Path, default=ROOT / "docs" / "img", help="BEV pictures (default docs/img)")
    parser.add_argument("--no-img", dest="img_dir", action="store_const", const=None, help="draw no pictures")
    parser.add_argument("--docs", type=Path, default=ROOT / "docs" / "benchmarks.md", help="the section goes here")
    parser.add_argument("--no-docs", dest="docs", action="store_const", const=None, help="print only")
    args = parser.parse_args(argv)
    names = args.weights or [w.name for w in list_weights()]
    known = {w.name for w in list_weights()}
    unknown = [n for n in names if n not in known]
    if unknown:
        parser.error(f"unknown weights {', '.join(unknown)}; the index has {', '.join(sorted(known))}")
    import torch

    torch.set_num_threads(1)  # as `tp run`: torch only decodes
    t0 = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-real-scans-") as tmp:
        for name in names:
            row = run_model(name, args, Path(tmp))
            print(f"{name}: boxes {row.boxes}, unsupported {row.unsupported}, empty {row.empty} "
                  f"({row.seconds:.0f} s; support count {row.support_ms:.1f} ms/frame)", flush=True)
            rows.append(row)
    total = time.perf_counter() - t0
    text = table(rows, args.docs, args.score_threshold)
    print(text)
    if args.docs is not None:
        from docs_section import replace_section

        cmd = "python benchmarks/bench_real_scans.py " + shlex.join(argv if argv is not None else sys.argv[1:])
        drive = args.drive.resolve().relative_to(ROOT) if args.drive.resolve().is_relative_to(ROOT) else args.drive
        section = (
            f"{SECTION}\n\nCommand: `{cmd.strip()}` ({total:.0f} s on this 2-core machine). Each model as "
            f"`tp run --weights NAME --scans {drive} --sensor-height {args.sensor_height:g}` runs it: exported "
            f"through the ship gate into a temporary folder, streamed by `tp_plugin.runtime.run_stream` (the state "
            f"carried over the drive). Counted on the model's own output (decode + NMS, no other filter): boxes "
            f"at score >= {args.score_threshold:g} per frame, and of them those with fewer than 3 points of that "
            f"frame's scan inside (rotated BEV footprint and z extent, ego frame; `tp_plugin.eval.support`) and "
            f"those with none; min-max over the frames. `tp run` prints the same counts per frame and in its "
            f"summary. The point-in-box count costs "
            f"{min(r.support_ms for r in rows):.1f}-{max(r.support_ms for r in rows):.1f} ms a frame (best of 5, "
            f"median over the frames), against 150-350 ms for the frame itself.\n\n"
            f"{text}\n\nTarget (issue 22, the v2 weights): at most 5 unsupported boxes and at most 40 boxes a frame.\n")
        replace_section(args.docs, SECTION, section)
        print(f"wrote section {SECTION!r} to {args.docs}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
