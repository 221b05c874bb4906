"""What a detector's boxes sit on in scenes with no road users: the prop under each box (issue 22).

The world probes (bench_world_probes.py) count the boxes at score >= 0.3 on test scenes rendered without their
road users; every such box is false. This script says what is under each one: the scene's static props whose
solids have their centre inside the box's footprint grown by `--margin` metres (the world knows its props by
name: tree, pole, bin, hedge, ...), else "nothing" (ground, or a wall's face). Per class: boxes, their points,
how many of those with fewer than 3 points have 3 or more within 1 m of the box (a box beside an object), and
the props they sit on, and the height of their highest point above the local ground. It reads the model's output as
it is; nothing is filtered. `--reference` adds the true road users of the same scenes rendered with them.

    .venv/bin/python benchmarks/bench_empty_boxes.py EXPORT_DIR [--scenes 20] [--world paper | --trained-world NAME]
        [--score-threshold 0.3] [--margin 0.5] [--reference]
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np


def props_under(scene: Any, box_world: tuple[float, float, float, float, float], margin: float) -> list[str]:
    """Names of the static props with a solid whose centre lies in the (cx, cy, length, width, yaw) footprint."""
    cx, cy, length, width, yaw = box_world
    static = scene.static
    if scene.static_group is None or len(static.kind) == 0:
        return []
    d = static.center[:, :2] - np.array([cx, cy])
    c, s = np.cos(yaw), np.sin(yaw)
    along, across = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    inside = (np.abs(along) <= length / 2 + margin) & (np.abs(across) <= width / 2 + margin)
    groups = {int(g) for g in scene.static_group[inside] if g >= 0}
    return sorted({str(scene.prop_names[g]) for g in groups})


def top_heights(points: np.ndarray, boxes: Any, grow: float = 0.2, ground_radius: float = 3.0) -> np.ndarray:
    """(M,) the height of each box's highest point above the local ground: the highest z among the points in the
    BEV footprint grown by `grow` (any z), less the 5th percentile of z within `ground_radius` of the centre
    (the ground near the object, sloped or not); NaN without a point in the footprint."""
    from tp_plugin.data.types import Boxes
    from tp_plugin.eval.support import point_box_pairs

    n = len(boxes.center)
    tall = Boxes(np.column_stack([boxes.center[:, :2], np.zeros(n)]),
                 np.column_stack([boxes.size[:, :2] + 2 * grow, np.full(n, 1e4)]), boxes.yaw,
                 np.zeros(n, np.int64))
    point, box = point_box_pairs(points, tall)
    top = np.full(n, -np.inf)
    np.maximum.at(top, box, points[point, 2])
    out = np.full(n, np.nan)
    for i in np.flatnonzero(np.isfinite(top)):
        near = np.hypot(*(points[:, :2] - boxes.center[i, :2]).T) < ground_radius
        out[i] = top[i] - np.percentile(points[near, 2], 5)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("export", type=Path)
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--scans-per-frame", type=int, default=3)
    parser.add_argument("--world", default="paper")
    parser.add_argument("--trained-world", default=None, metavar="NAME", help="the world of these shipped weights")
    parser.add_argument("--score-threshold", type=float, default=0.3)
    parser.add_argument("--margin", type=float, default=0.5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--reference", action="store_true",
                        help="also the true road users of the same scenes rendered with them, at the false boxes' "
                        "ranges (25-70 m): their points and top heights, what the false boxes look like to the model")
    args = parser.parse_args(argv)

    import tp_plugin.data.synthetic  # noqa: F401  (registers the synthetic dataset)
    from tp_plugin.data.types import CLASS_NAMES
    from tp_plugin.eval.support import box_point_counts
    from tp_plugin.postprocess import PostprocessConfig
    from tp_plugin.registries import DATASETS, load_builtins
    from tp_plugin.runtime import StreamingDetector

    load_builtins()
    if args.trained_world:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_world_probes import trained_world

        cfg = trained_world([args.trained_world])
    else:
        cfg = DATASETS.preset_config("synthetic", args.world)
    cfg = {**cfg, "split": "test", "seed": 0, "num_frames": args.scenes, "road_users": False}
    dataset = DATASETS.build(cfg)
    det = StreamingDetector(args.export, postprocess=PostprocessConfig(score_threshold=args.score_threshold),
                            threads=args.threads)
    per_class: dict[str, Counter[str]] = defaultdict(Counter)
    points: dict[str, list[int]] = defaultdict(list)
    scores: dict[str, list[float]] = defaultdict(list)
    ranges: dict[str, list[float]] = defaultdict(list)
    sparse_near: dict[str, list[int]] = defaultdict(list)  # boxes with < 3 points: points within 1 m of them
    tops: dict[str, list[float]] = defaultdict(list)
    total = 0
    for index in range(args.scenes):
        scene = dataset.scene(index, args.scans_per_frame)
        scans = list(dataset.sequence(index, args.scans_per_frame).scans)
        det.reset()
        for scan in scans:
            boxes = det.step(scan)
        key = scans[-1]
        counts = box_point_counts(key.points, boxes)
        near = box_point_counts(key.points, boxes, margin=1.0)
        heights = top_heights(key.points, boxes)
        assert boxes.score is not None
        for i in range(len(boxes.center)):
            name = CLASS_NAMES[int(boxes.label[i])]
            centre = key.pose @ np.array([*boxes.center[i], 1.0])
            yaw = float(boxes.yaw[i]) + float(np.arctan2(key.pose[1, 0], key.pose[0, 0]))
            under = props_under(scene, (centre[0], centre[1], *boxes.size[i, :2], yaw), args.margin)
            per_class[name].update(under or ["nothing"])
            points[name].append(int(counts[i]))
            if counts[i] < 3:
                sparse_near[name].append(int(near[i]))
            scores[name].append(float(boxes.score[i]))
            tops[name].append(float(heights[i]))
            ranges[name].append(float(np.hypot(*boxes.center[i, :2])))
        total += len(boxes.center)
    sensors = ", ".join(str(x.get("preset", x)) for x in cfg.get("sensors") or []) or "the world's one LiDAR"
    print(f"{args.export.name}: {args.scenes} test scenes without road users (sensors {sensors}), "
          f"{total} boxes at score >= {args.score_threshold:g} ({total / args.scenes:.2f} a frame); props: solids "
          f"centred within the footprint + {args.margin:g} m\n")
    print("| class | boxes | median score | median range m | median points inside | median top m | < 3 points | "
          "of them, >= 3 points within 1 m | props under the boxes (count) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|")
    for name in CLASS_NAMES:
        if not points[name]:
            continue
        props = ", ".join(f"{p} {n}" for p, n in per_class[name].most_common(8))
        print(f"| {name} | {len(points[name])} | {np.median(scores[name]):.2f} | {np.median(ranges[name]):.0f} | "
              f"{np.median(points[name]):.0f} | {np.nanmedian(tops[name]):.2f} | {sum(p < 3 for p in points[name])} | "
              f"{sum(n >= 3 for n in sparse_near[name])} | {props} |")
    if args.reference:
        reference(dataset, {**cfg, "road_users": True}, args.scenes, args.scans_per_frame)
    return 0


def reference(dataset: Any, cfg: dict[str, Any], scenes: int, scans_per_frame: int) -> None:
    """The true road users (not ignored) of the same scenes rendered with them, centred 25-70 m from the sensor."""
    from tp_plugin.data.types import CLASS_NAMES
    from tp_plugin.eval.support import box_point_counts
    from tp_plugin.registries import DATASETS

    with_users = DATASETS.build(cfg)
    points: dict[str, list[int]] = defaultdict(list)
    tops: dict[str, list[float]] = defaultdict(list)
    for index in range(scenes):
        seq = with_users.sequence(index, scans_per_frame)
        key, boxes = seq.scans[-1], seq.boxes[-1]
        if boxes is None or len(boxes.center) == 0:
            continue
        keep = ~boxes.ignore & (np.hypot(*boxes.center[:, :2].T) >= 25) & (np.hypot(*boxes.center[:, :2].T) < 70)
        boxes = boxes.select(np.flatnonzero(keep))
        counts, heights = box_point_counts(key.points, boxes), top_heights(key.points, boxes)
        for i in range(len(boxes.center)):
            name = CLASS_NAMES[int(boxes.label[i])]
            points[name].append(int(counts[i]))
            tops[name].append(float(heights[i]))
    print(f"\nTrue road users of the same {scenes} scenes rendered with them, centred 25-70 m away:\n")
    print("| class | objects | median points inside | median top m | top m, 10th-90th percentile |")
    print("|---|---:|---:|---:|---|")
    for name in CLASS_NAMES:
        if points[name]:
            lo, hi = np.nanpercentile(tops[name], [10, 90])
            print(f"| {name} | {len(points[name])} | {np.median(points[name]):.0f} | {np.nanmedian(tops[name]):.2f} | "
                  f"{lo:.2f}-{hi:.2f} |")


if __name__ == "__main__":
    sys.exit(main())
