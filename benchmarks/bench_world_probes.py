"""Do the shipped detectors find objects, or the synthetic world's layout? Four probes on the test split (issue 22).

    python benchmarks/bench_world_probes.py --world v1 --scenes 6 --depth-scenes 6     # a small run, minutes
    python benchmarks/bench_world_probes.py --weights pointpillars-lite-120m-synth-v1 --skip-depth --no-docs
    python benchmarks/bench_world_probes.py --weights pointpillars-lite-120m-synth-v2 --trained-world \
        --export runs/candidate-export --skip-depth --no-docs    # candidate weights (a `tp export` folder) beside

On test keyframes of the synthetic world (`--world`: a dataset preset of `tp show synthetic`), each
after S - 1 past scans (`--scans-per-frame`, 3 as `tp data synthetic-drive --scans-per-frame 3`):

- (a) **objects removed**: every point inside a ground-truth box of its scan deleted (each scan of the
  clip, with its own boxes; `--delete-margin` grows the boxes) -> boxes a frame at score >= 0.3 (target
  at most 1), and of them those with fewer than 3 points inside. Also, where the world has the option
  (`road_users: false`), the same scenes rendered without their road users (the `without_road_users` hook).
- (b) **turned**: every scan, pose and box of the clip turned `--turn-deg` about the sensor's vertical axis
  (train/augment's Augmentation) -> mAP and Vehicle AP against the unturned scans (target: within 0.05).
- (c) **unmodified**: boxes at score >= 0.3 per ground-truth object (target: at most 2).
- (d) **stream depth**: the recurrent models on the same keyframes reached after each of `--depths` past
  scans of one continuous stream (`sequence(i, n)`, its last d + 1 scans; only the depth changes), mAP per
  depth; the single-pass models on the same keyframes for reference.

Every model runs as `tp run --weights NAME` does: exported through the ship gate into a temporary folder
(parity checks skipped by default) and run by tp_plugin.runtime.StreamingDetector; each keyframe's head maps
are post-processed twice, at the evaluation floor (`--eval-floor`, 0.05 as the study's `tp eval`) for the
metrics and at the display threshold (0.3) for the box counts. Ground truth: the keyframe's boxes with the
dataset's ignore rule (no point in 1 + num_past scans), those centred in the model's grid region; the scenes
are rendered with an annotated region wide enough to hold every road user (for deletion and turning).
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

SECTION = "## World probes: objects or layout? (issue 22)"
WIDE = 260.0  # metres: the annotated region of the rendered scenes, beyond the LiDAR's 250 m


class Clip(NamedTuple):
    """The scans of one keyframe's clip, oldest first, the keyframe's id and its ground truth."""

    frame_id: str
    scans: list[Any]
    truth: Any  # Boxes in the model's region, ignore flags set


class Detection(NamedTuple):
    """A keyframe's boxes at the evaluation floor and at the display threshold, and the display boxes' support."""

    floor: Any
    display: Any
    unsupported: int


class Model:
    """One model, loaded from its export folder, with its two post-processing settings: shipped weights are
    exported through the ship gate into `folder` first; an `--export` folder (`tp export`'s) is read as it is."""

    def __init__(self, name: str | None, folder: Path, args: argparse.Namespace) -> None:
        from tp_plugin.export import export
        from tp_plugin.postprocess import PostprocessConfig
        from tp_plugin.runtime import StreamingDetector

        if name is not None:
            from tp_plugin.pretrained_index import get_weights

            entry = get_weights(name)
            export(entry.build(), folder, preset=entry.preset, checkpoint=entry.path, weights=entry.name,
                   parity_steps=args.parity_steps)
        self.name = name if name is not None else folder.name
        self.detector = StreamingDetector(folder, threads=args.threads)
        self.floor = PostprocessConfig(score_threshold=args.eval_floor)
        self.display = PostprocessConfig(score_threshold=args.score_threshold)

    @property
    def recurrent(self) -> bool:
        return bool(self.detector.recurrent)

    def detect(self, scans: Sequence[Any]) -> Detection:
        """Stream the clip from a reset state; the keyframe (last scan) post-processed at both thresholds."""
        from tp_plugin.eval.support import box_support
        from tp_plugin.postprocess import postprocess

        if not self.recurrent:
            scans = scans[-self.detector.input_scans:]  # what a single-pass model sees of the clip
        self.detector.reset()
        out: dict[str, np.ndarray] = {}
        for scan in scans:
            out = self.detector.infer(scan)
        grid = self.detector.head_grid
        floor = postprocess(out["cls_logits"], out["box"], grid, self.floor)[0]
        display = postprocess(out["cls_logits"], out["box"], grid, self.display)[0]
        return Detection(floor, display, box_support(scans[-1].points, display).unsupported)


def region_boxes(boxes: Any, grid: Any) -> Any:
    """The boxes centred in the grid's x/y region (the dataset's annotation rule, upper bounds open)."""
    from tp_plugin.data.types import centred_in

    return boxes.select(centred_in(boxes.center, grid.x_range, grid.y_range))


def world_config(args: argparse.Namespace, frames: int) -> dict[str, Any]:
    import tp_plugin.data.synthetic  # noqa: F401  (registers the synthetic dataset)
    from tp_plugin.registries import DATASETS, load_builtins

    load_builtins()
    cfg = args.trained_world if args.trained_world is not None else DATASETS.preset_config("synthetic", args.world)
    return {**cfg, "split": "test", "seed": args.seed, "num_frames": frames,
            "x_range": [-WIDE, WIDE], "y_range": [-WIDE, WIDE]}


def trained_world(names: Sequence[str]) -> dict[str, Any]:
    """The world of the weights (their index entry's val_data, the world their val and test splits come from;
    train_data where the config has no val_data; less split, length and region), the same for every named
    weights file, or SystemExit naming the one that differs. Weights may train on another mix of the same world
    (the study's `world` variants: more clutter, more empty scenes) and are probed where they are tested."""
    from tp_plugin.pretrained_index import get_weights

    worlds = {}
    for name in names:
        cfg = get_weights(name).train_config
        data = dict(cfg.get("val_data") or cfg.get("train_data") or {})
        if data.get("type") != "synthetic":
            raise SystemExit(f"--trained-world: {name} was not trained on the synthetic world")
        worlds[name] = {k: v for k, v in data.items() if k not in ("split", "num_frames", "x_range", "y_range")}
    first = next(iter(worlds.values()))
    odd = [n for n, w in worlds.items() if w != first]
    if odd:
        raise SystemExit(f"--trained-world: {odd[0]} was trained on another world than {names[0]}; run them apart")
    return first


def without_road_users(cfg: dict[str, Any], index: int, num_scans: int) -> list[Any] | None:
    """HOOK (issue 22): scene `index` rendered with no road users at all, its last `num_scans` scans.

    Uses the world's `road_users: false` option (the same static world, ground and ego drive, no agents).
    Returns None while the world has no such option (a config error), so the probe reports "n/a".
    """
    from registry import RegistryError
    from tp_plugin.registries import DATASETS

    try:
        dataset = DATASETS.build({**cfg, "road_users": False})
    except RegistryError:
        return None
    return list(dataset.sequence(index, num_scans).scans)


def delete_object_points(scans: Sequence[Any], boxes: Sequence[Any], margin: float) -> list[Any]:
    """Each scan without the points inside its own boxes (grown by `margin`)."""
    from tp_plugin.data.types import Scan
    from tp_plugin.eval.support import points_in_boxes

    return [Scan(s.points[~points_in_boxes(s.points, b, margin=margin)], s.timestamp, s.pose)
            for s, b in zip(scans, boxes, strict=True)]


def turn(scans: Sequence[Any], truth: Any, degrees: float) -> tuple[list[Any], Any]:
    """Scans (points and poses) and boxes turned about the sensor's vertical axis (the ego origin)."""
    from tp_plugin.train.augment import Augmentation, augment_boxes, augment_scan

    aug = Augmentation(yaw=math.radians(degrees))
    return [augment_scan(s, aug) for s in scans], augment_boxes(truth, aug)


def evaluate(truth: dict[str, Any], pred: dict[str, Any]) -> tuple[float, float | None]:
    """(mAP, Vehicle AP) of `tp eval`'s metrics."""
    from tp_plugin.eval.metrics import evaluate as run_eval

    result = run_eval(truth, pred)
    vehicle = result.classes.get("Vehicle")
    return result.map, None if vehicle is None else vehicle.ap


class Probes(NamedTuple):
    """Per model, the keyframes' detections of each probe (frame id -> Detection) and their ground truth."""

    plain: dict[str, dict[str, Detection]]
    deleted: dict[str, dict[str, Detection]]
    empty_world: dict[str, dict[str, Detection]] | None
    turned: dict[str, dict[str, Detection]]
    truth: dict[str, Any]
    truth_turned: dict[str, Any]


def run_probes(models: list[Model], args: argparse.Namespace, log: Any) -> Probes:
    from tp_plugin.registries import DATASETS

    cfg = world_config(args, args.scenes)
    dataset = DATASETS.build(cfg)
    grid = models[0].detector.grid
    window = dataset.settings.num_past + 1  # the keyframe's ignore rule sees these scans
    s = args.scans_per_frame
    plain: dict[str, dict[str, Detection]] = {m.name: {} for m in models}
    deleted: dict[str, dict[str, Detection]] = {m.name: {} for m in models}
    turned: dict[str, dict[str, Detection]] = {m.name: {} for m in models}
    empty: dict[str, dict[str, Detection]] | None = {m.name: {} for m in models}
    truth, truth_turned = {}, {}
    for index in range(args.scenes):
        seq = dataset.sequence(index, max(window, s))
        scans, boxes = seq.scans[-s:], seq.boxes[-s:]
        frame_id = seq.sequence_id
        truth[frame_id] = region_boxes(boxes[-1], grid)
        gone = delete_object_points(scans, boxes, args.delete_margin)
        turned_scans, turned_boxes = turn(scans, boxes[-1], args.turn_deg)
        truth_turned[frame_id] = region_boxes(turned_boxes, grid)
        bare = None if empty is None else without_road_users(cfg, index, s)
        if bare is None:
            empty = None
        for m in models:
            plain[m.name][frame_id] = m.detect(scans)
            deleted[m.name][frame_id] = m.detect(gone)
            turned[m.name][frame_id] = m.detect(turned_scans)
            if empty is not None and bare is not None:
                empty[m.name][frame_id] = m.detect(bare)
        log(f"probes: scene {index + 1}/{args.scenes} {frame_id}: {int((~truth[frame_id].ignore).sum())} objects")
    return Probes(plain, deleted, empty, turned, truth, truth_turned)


def run_depths(models: list[Model], args: argparse.Namespace, log: Any) -> tuple[dict[str, Any], dict[str, dict]]:
    """Ground truth and, per model and depth, the keyframes' floor boxes (single-pass models: one depth, 0)."""
    from tp_plugin.registries import DATASETS

    cfg = world_config(args, args.depth_scenes)
    dataset = DATASETS.build(cfg)
    grid = models[0].detector.grid
    depths = sorted(args.depths)
    n = max(depths[-1] + 1, dataset.settings.num_past + 1, args.scans_per_frame)
    truth: dict[str, Any] = {}
    pred: dict[str, dict[int, dict[str, Any]]] = {m.name: {} for m in models}
    for index in range(args.depth_scenes):
        seq = dataset.sequence(index, n)
        truth[seq.sequence_id] = region_boxes(seq.boxes[-1], grid)
        for m in models:
            for d in depths if m.recurrent else [0]:
                clip = seq.scans[-(d + 1):] if m.recurrent else seq.scans[-args.scans_per_frame:]
                pred[m.name].setdefault(d, {})[seq.sequence_id] = m.detect(clip).floor
        log(f"depths: scene {index + 1}/{args.depth_scenes} {seq.sequence_id} ({n} scans)")
    return truth, pred


def per_frame(dets: dict[str, Detection], field: str) -> float:
    values = [len(d.display) if field == "boxes" else d.unsupported for d in dets.values()]
    return float(np.mean(values))


def probe_table(models: list[Model], p: Probes, thr: float) -> str:
    objects = float(np.mean([int((~b.ignore).sum()) for b in p.truth.values()]))
    head = (f"| weights | boxes/frame at >= {thr:g} | objects/frame | boxes per object | objects removed: "
            f"boxes/frame (unsupported) | no road users: boxes/frame | mAP | mAP turned | Vehicle AP | "
            f"Vehicle AP turned |")
    lines = [head, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for m in models:
        plain = p.plain[m.name]
        boxes = per_frame(plain, "boxes")
        mean_ap, vehicle = evaluate(p.truth, {k: d.floor for k, d in plain.items()})
        mean_turned, vehicle_turned = evaluate(p.truth_turned, {k: d.floor for k, d in p.turned[m.name].items()})
        gone = p.deleted[m.name]
        bare = "n/a" if p.empty_world is None else f"{per_frame(p.empty_world[m.name], 'boxes'):.1f}"
        lines.append(f"| {m.name} | {boxes:.1f} | {objects:.1f} | {boxes / max(objects, 1e-9):.2f} | "
                     f"{per_frame(gone, 'boxes'):.1f} ({per_frame(gone, 'unsupported'):.1f}) | {bare} | "
                     f"{mean_ap:.3f} | {mean_turned:.3f} | {_ap(vehicle)} | {_ap(vehicle_turned)} |")
    return "\n".join(lines)


def _ap(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def depth_table(models: list[Model], truth: dict[str, Any], pred: dict[str, dict], depths: list[int]) -> str:
    recurrent = [m for m in models if m.recurrent]
    single = [m for m in models if not m.recurrent]
    reference = {m.name: evaluate(truth, pred[m.name][0])[0] for m in single}
    head = ["past scans before the keyframe", *(m.name for m in recurrent), *(m.name for m in single)]
    if recurrent and single:
        head.append(f"{recurrent[0].name} - {single[0].name}")
    lines = ["| " + " | ".join(head) + " |", "|---" + "|---:" * (len(head) - 1) + "|"]
    for d in sorted(depths):
        values = [evaluate(truth, pred[m.name][d])[0] for m in recurrent]
        cells = [f"{v:.3f}" for v in values] + [f"{reference[m.name]:.3f}" for m in single]
        if recurrent and single:
            cells.append(f"{values[0] - reference[single[0].name]:+.3f}")
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", action="append", metavar="NAME",
                        help="weights to run (repeatable; default: every entry of the weights index)")
    parser.add_argument("--export", action="append", type=Path, default=[], metavar="DIR",
                        help="also run this `tp export` folder (repeatable; e.g. candidate weights before they ship), "
                             "named by the folder's name")
    parser.add_argument("--world", default="paper", help="synthetic dataset preset (default paper; v1: the v1 world)")
    parser.add_argument("--trained-world", action="store_true",
                        help="instead of --world: the weights' own world (their val_data, test split), e.g. its "
                             "sensor mix")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    parser.add_argument("--scenes", type=int, default=6, help="test keyframes of probes a-c (default 6)")
    parser.add_argument("--scans-per-frame", type=int, default=3, help="scans per clip, keyframe last (default 3)")
    parser.add_argument("--depth-scenes", type=int, default=6, help="test keyframes of the depth probe (default 6)")
    parser.add_argument("--depths", type=lambda v: [int(x) for x in v.split(",")], default=[2, 10, 29, 59],
                        help="past scans before the keyframe (default 2,10,29,59)")
    parser.add_argument("--skip-depth", action="store_true", help="probes a-c only")
    parser.add_argument("--turn-deg", type=float, default=30.0, help="probe b's turn (default 30 degrees)")
    parser.add_argument("--delete-margin", type=float, default=0.1, help="probe a: boxes grown by this (default 0.1 m)")
    parser.add_argument("--score-threshold", type=float, default=0.3, help="display threshold (default 0.3)")
    parser.add_argument("--eval-floor", type=float, default=0.05, help="score floor of the metrics (default 0.05)")
    parser.add_argument("--parity-steps", type=int, default=0, help="the export's parity stream (default 0: skipped)")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: all cores)")
    parser.add_argument("--docs", type=Path, default=ROOT / "docs" / "benchmarks.md", help="the section goes here")
    parser.add_argument("--no-docs", dest="docs", action="store_const", const=None, help="print only")
    parser.add_argument("--note", default="", help="a sentence added to the docs section (e.g. which weights)")
    parser.add_argument("--section", default=None,
                        help=f"the docs section's title to write (e.g. {SECTION!r}, the v1 record); without it the "
                        "tables are printed only, so no run replaces a recorded section by default")
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.depth_scenes < 1 or args.scans_per_frame < 1 or min(args.depths) < 0:
        parser.error("--scenes, --depth-scenes and --scans-per-frame must be >= 1, --depths >= 0")
    return args


def main(argv: list[str] | None = None) -> int:
    from tp_plugin.pretrained_index import list_weights

    args = parse(argv)
    known = [w.name for w in list_weights()]
    names = args.weights or ([] if args.export else known)
    if any(n not in known for n in names):
        raise SystemExit(f"unknown weights in {names}; the index has {', '.join(known)}")
    if args.trained_world and not names:
        raise SystemExit("--trained-world reads the world from --weights: name the weights whose world to use")
    args.trained_world = trained_world(names) if args.trained_world else None
    import torch

    torch.set_num_threads(1)  # as `tp run`: torch only decodes
    t0 = time.perf_counter()

    def log(message: str) -> None:
        print(f"[{time.perf_counter() - t0:6.0f} s] {message}", flush=True)

    with tempfile.TemporaryDirectory(prefix="bench-world-probes-") as tmp:
        models = [Model(name, Path(tmp) / name, args) for name in names]
        for folder in args.export:
            try:
                models.append(Model(None, folder, args))
            except (OSError, ValueError) as exc:  # ManifestError is a ValueError: the folder, what is wrong
                raise SystemExit(f"--export: {exc}") from None
        log(f"exported {', '.join(names)}; loaded {', '.join(map(str, args.export)) or 'no other folder'}")
        probes = run_probes(models, args, log)
        t_probes = time.perf_counter() - t0
        text = probe_table(models, probes, args.score_threshold)
        print(text, flush=True)
        depth_text, t_depth = "", 0.0
        if not args.skip_depth:
            t1 = time.perf_counter()
            truth, pred = run_depths(models, args, log)
            depth_text = depth_table(models, truth, pred, args.depths)
            t_depth = time.perf_counter() - t1
            print(depth_text, flush=True)
    total = time.perf_counter() - t0
    if args.docs is not None and args.section is not None:
        write_docs(args, argv, text, depth_text, total, t_probes, t_depth)
    elif args.docs is not None:
        print("printed only: name the docs section to write with --section")
    return 0


def write_docs(args: argparse.Namespace, argv: list[str] | None, text: str, depth_text: str, total: float,
               t_probes: float, t_depth: float) -> None:
    from docs_section import replace_section

    cmd = "python benchmarks/bench_world_probes.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    note = f" {args.note}" if args.note else ""
    trained = args.trained_world
    world = (f"the weights' world (their val_data: sensors {', '.join(c['preset'] for c in trained['sensors'])})"
             if trained is not None and trained.get("sensors") else
             "the weights' world (their val_data)" if trained is not None else f"world preset `{args.world}`")
    depth = "" if not depth_text else (
        f"\n\n(d) Stream depth, {args.depth_scenes} test keyframes, each reached after d past scans of one "
        f"continuous stream (the last d + 1 scans of `sequence(i, n)`), mAP at score floor {args.eval_floor:g}; "
        f"the single-pass models on the same keyframes with their own input (PointPillars the keyframe, MF "
        f"PointPillars its 3 scans) ({t_depth:.0f} s):\n\n{depth_text}\n\nTarget (issue 22, TimePillars "
        f"v2): mAP after 59 within 0.01 of (or above) mAP after 2, and at least PointPillars + 0.05 at every depth.")
    section = (
        f"{args.section}\n\nCommand: `{cmd.strip()}` ({total:.0f} s on this 2-core machine, shared; {world}, "
        f"test split, seed {args.seed}). {args.scenes} test keyframes, each after "
        f"{args.scans_per_frame - 1} past scans; every model exported through the ship gate and run by "
        f"StreamingDetector; boxes counted at score >= {args.score_threshold:g}, metrics at the floor "
        f"{args.eval_floor:g}. Objects: the keyframe's ground-truth boxes in the model's region, not ignored. "
        f"Objects removed: every point inside a ground-truth box of its scan (grown by {args.delete_margin:g} m) "
        f"deleted from every scan of the clip; unsupported: of those boxes, the ones with fewer than 3 points "
        f"inside. No road users: the scenes rendered without their road users (the world's `road_users: false`; "
        f"n/a where the world has no such option). Turned: scans, poses and boxes turned {args.turn_deg:g} deg "
        f"about the sensor, scored against every road user's box turned and then kept when centred in the "
        f"model's region (objects turned into the region count, those turned out of it do not) "
        f"({t_probes:.0f} s for probes a-c and the exports).{note}\n\n{text}\n\nTargets (issue 22, the v2 "
        f"weights): at most 1 box a frame with the objects "
        f"removed or without road users; turned mAP within 0.05 of the unturned; at most 2 boxes per object."
        f"{depth}\n")
    replace_section(args.docs, args.section, section)
    print(f"wrote section {args.section!r} to {args.docs}")


if __name__ == "__main__":
    raise SystemExit(main())
