"""Benchmark of the synthetic world: one paper-like scan on one core, points per scan, frames, fast preset,
and every sensor preset on the same scenes (scan time, points per scan, ground-return rate vs range).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_synthetic.py [--scenes 12] [--repeats 3]
        [--update docs/benchmarks.md]

Prints a markdown section; --update writes it into the file as the "## Synthetic world" section
(replacing only that section, appending it when absent; other sections are left alone).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, before numpy is imported

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from docs_section import replace_section  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tp_plugin.data.synthetic import LidarConfig, SpinningLidar, SyntheticDataset  # noqa: E402
from tp_plugin.data.synthetic.ground import FLAT  # noqa: E402
from tp_plugin.data.synthetic.lidar import GROUND  # noqa: E402
from tp_plugin.data.synthetic.sensors import SENSOR_PRESETS  # noqa: E402
from tp_plugin.registries import DATASETS  # noqa: E402

HEADING = "## Synthetic world"


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def measure(ds: SyntheticDataset, scenes: int, repeats: int) -> dict[str, np.ndarray]:
    """Per scene: median keyframe-scan time over repeats, scene generation time, point count, the rays
    and preset of the scene's sensor."""
    scan_s, gen_s, points, rays, presets = [], [], [], [], []
    for i in range(scenes):
        t_gen, scene = _timed(lambda i=i: ds.scene(i))
        times = []
        for _ in range(repeats):
            t, (scan, _) = _timed(lambda scene=scene: ds.scan(scene, 0))
            times.append(t)
        scan_s.append(np.median(times))
        gen_s.append(t_gen)
        points.append(len(scan.points))
        rays.append(ds.sensor(scene.scene_id).num_rays)
        presets.append(ds.sensor_config(scene.scene_id).preset)
    return {"scan": np.array(scan_s), "gen": np.array(gen_s), "points": np.array(points), "rays": np.array(rays),
            "presets": np.array(presets)}


def _row(label: str, m: dict[str, np.ndarray], digits: int = 3) -> str:
    drawn = ", ".join(f"{name} {int((m['presets'] == name).sum())}" for name in dict.fromkeys(m["presets"]))
    return (f"| {label} | {int(np.median(m['rays']))} ({drawn}) | {np.median(m['scan']):.{digits}f} | "
            f"{np.percentile(m['scan'], 90):.{digits}f} | {int(np.median(m['points']))} "
            f"({m['points'].min()}-{m['points'].max()}) |")


def measure_presets(ds: SyntheticDataset, scenes: int, repeats: int) -> list[str]:
    """Table rows: each sensor preset cast on the keyframes of the same scenes (the scene's ground, or
    for a physical preset on the v1 world's flat plane the asphalt `FLAT`)."""
    rows = []
    keyframes = []
    for i in range(scenes):
        scene = ds.scene(i)
        keyframes.append((scene.ego_primitives(0.0), scene.ego_ground(0.0)))
    for name, preset in SENSOR_PRESETS.items():
        lidar = SpinningLidar(LidarConfig(preset=name))
        times, points, near, far = [], [], [], []
        for k, (prims, ground) in enumerate(keyframes):
            if ground is None and preset.returns != "v1":
                ground = FLAT
            t = []
            for r in range(repeats):
                t0 = time.perf_counter()
                ret = lidar.cast(prims, np.random.default_rng([k, r]), ground=ground)
                t.append(time.perf_counter() - t0)
            times.append(np.median(t))
            points.append(len(ret.points))
            g = ret.primitive == GROUND
            dist = np.hypot(ret.points[g, 0], ret.points[g, 1])
            near.append(((dist > 15) & (dist < 25)).sum())
            far.append(((dist > 90) & (dist < 110)).sum())
        rows.append(f"| `{name}` | {lidar.num_rays} ({len(lidar.elevation)} x {lidar.columns}) | "
                    f"{preset.returns} | {np.median(times):.3f} | {int(np.median(points))} | "
                    f"{int(np.median(near))} / {int(np.median(far))} |")
    return rows


def section(args: argparse.Namespace) -> str:
    def build(preset: str) -> SyntheticDataset:
        return DATASETS.build({**DATASETS.preset_config("synthetic", preset), "split": "val",
                               "num_frames": args.scenes})

    paper, v1, fast = build("paper"), build("v1"), build("fast")
    p = measure(paper, args.scenes, args.repeats)
    w = measure(v1, args.scenes, args.repeats)
    f = measure(fast, args.scenes, args.repeats)
    frame_s = [np.median([_timed(lambda i=i: paper[i])[0] for _ in range(max(1, args.repeats // 2))])
               for i in range(min(3, args.scenes))]
    lines = [
        HEADING,
        "",
        f"Command: `OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_synthetic.py --scenes {args.scenes} "
        f"--repeats {args.repeats}` (val split, seed 0; every number is a median over scenes of the median "
        f"of {args.repeats} repeats, one thread). Machine: {platform.machine()}, "
        f"{os.cpu_count()} CPUs shared with other jobs, Python {platform.python_version()}, "
        f"numpy {np.__version__}.",
        "",
        "| world (dataset preset) | rays per scan (sensors drawn) | scan time (s) | p90 scan time (s) | "
        "points per scan (median, min-max) |",
        "| --- | --- | --- | --- | --- |",
        _row("`paper`: the default world, a sensor drawn per scene", p),
        _row("`v1`: the v1 world (corridor scenes, v1 LiDAR)", w),
        _row("`fast`: the cheap LiDAR for tests", f, digits=4),
        "",
        f"- Target: one paper-like scan in under 1 s on one core: median {np.median(p['scan']):.2f} s, "
        f"slowest scene {p['scan'].max():.2f} s.",
        f"- Scene generation (road, road users, clutter): median {np.median(p['gen']) * 1e3:.0f} ms.",
        f"- A whole paper-like frame (keyframe + 10 past scans, boxes, ignore flags): median "
        f"{np.median(frame_s):.2f} s.",
        "",
        "Every sensor preset (sensors.py) on the keyframes of the same scenes, at its datasheet azimuth "
        "step and its default mounting height, one thread (scan time: median over scenes of the median "
        f"of {args.repeats} casts):",
        "",
        "| preset | rays per scan | returns | scan time (s) | points per scan | ground points 15-25 m / 90-110 m |",
        "| --- | --- | --- | --- | --- | --- |",
        *measure_presets(paper, args.scenes, args.repeats),
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--update", type=Path, default=None, help="markdown file to write the section into")
    args = parser.parse_args()
    text = section(args)
    print(text)
    if args.update is not None:
        replace_section(args.update, HEADING, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
