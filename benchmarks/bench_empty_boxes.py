"""What a detector's boxes sit on in scenes with no road users: the prop under each box (issue 22).

The world probes (bench_world_probes.py) count the boxes at score >= 0.3 on test scenes rendered without their
road users; every such box is false. This script says what is under each one: the scene's static props whose
solids have their centre inside the box's footprint grown by `--margin` metres (the world knows its props by
name: tree, pole, bin, hedge, ...), else "nothing" (ground, or a wall's face). Per class: boxes, their points,
how many of those with fewer than 3 points have 3 or more within 1 m of the box (a box beside an object), and
the props they sit on. It reads the model's output as it is; nothing is filtered.

    .venv/bin/python benchmarks/bench_empty_boxes.py EXPORT_DIR [--scenes 20] [--world paper | --trained-world NAME]
        [--score-threshold 0.3] [--margin 0.5]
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
            ranges[name].append(float(np.hypot(*boxes.center[i, :2])))
        total += len(boxes.center)
    sensors = ", ".join(str(x.get("preset", x)) for x in cfg.get("sensors") or []) or "the world's one LiDAR"
    print(f"{args.export.name}: {args.scenes} test scenes without road users (sensors {sensors}), "
          f"{total} boxes at score >= {args.score_threshold:g} ({total / args.scenes:.2f} a frame); props: solids "
          f"centred within the footprint + {args.margin:g} m\n")
    print("| class | boxes | median score | median range m | median points inside | < 3 points | of them, >= 3 "
          "points within 1 m | props under the boxes (count) |")
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    for name in CLASS_NAMES:
        if not points[name]:
            continue
        props = ", ".join(f"{p} {n}" for p, n in per_class[name].most_common(8))
        print(f"| {name} | {len(points[name])} | {np.median(scores[name]):.2f} | {np.median(ranges[name]):.0f} | "
              f"{np.median(points[name]):.0f} | {sum(p < 3 for p in points[name])} | "
              f"{sum(n >= 3 for n in sparse_near[name])} | {props} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
