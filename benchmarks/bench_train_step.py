"""PointPillars lite-120m training cost on the first world (v1) and the second (the shipped config), per step.

Two costs, measured side by side in one process, interleaved round by round so that a machine that gets
busier part-way through slows every row alike:
- the data worker's share, per sample: a cached frame through `TrainFrames` (load, min_points, the
  config's augmentation, the grid's boxes) and then `Collator` (pillar inputs and head targets);
- the trainer's share, per step: forward, loss, backward and AdamW on the collated batch, with 1 and
  with 2 torch threads.

"v1" is the first world's training config (`pointpillars-lite-120m.json` of commit acb9128: the `v1`
world preset, rotation up to 0.1 rad, scaling 5%, no mirroring, no point or ground-truth augmentation);
"v2" is today's shipped config (the paper world's sensor mix, rotation up to pi/4, mirroring, beam
subsampling and dropout, ground-truth sampling, min_points 3). Both use today's model and trainer.

    python benchmarks/bench_train_step.py --frames 12 --rounds 3 --write-docs docs/benchmarks.md

Frames come from the render cache (TP_CACHE_DIR or ~/.cache/tp-plugin/render); missing ones are
rendered first and not timed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
HEADING = "## Training step: the first world against the second (PointPillars lite-120m)"
NOTE = ("The v2 data worker's extra cost is the augmentation the second world added (ground-truth sampling with "
        "its collision tests, beam subsampling, point dropout, the min_points count); in a run it stays off the "
        "critical path (one worker, data wait under 1% of a step in metrics.jsonl). The trainer's step costs "
        "about the same on both worlds: the backbone's convolutions dominate it, not the points. In a run, "
        "though, the worker shares the 2 cores with torch: the study trains with 1 torch thread "
        "(benchmarks/study.py, STUDY_THREADS), which took the PointPillars v2 run from 1.6-1.8 s a step "
        "(2 threads) to about 0.9 s.")
V1_DATA = {"workers": 1, "augment": {"enabled": True, "flip_y_prob": 0.0, "max_yaw": 0.1, "scale_range": 0.05}}


def configs() -> dict[str, dict[str, Any]]:
    """The two training configs compared: the shipped one and the first world's."""
    from tp_plugin.registries import DATASETS, load_builtins
    from tp_plugin.train.config import resolve_config_path

    load_builtins()
    shipped = json.loads(resolve_config_path("pointpillars-lite-120m").read_text())
    v1 = json.loads(json.dumps(shipped))
    v1["train_data"] = {**DATASETS.preset_config("synthetic", "v1"), "type": "synthetic", "split": "train",
                        "num_frames": shipped["train_data"]["num_frames"]}
    v1["data"] = V1_DATA
    return {"v1": v1, "v2": shipped}


class Setup:
    """One world's model, frame source, TrainFrames and Collator (the trainer's own pieces)."""

    def __init__(self, cfg_data: dict[str, Any], frames: int, cache_dir: Path) -> None:
        import torch

        from tp_plugin.registries import DATASETS, MODELS
        from tp_plugin.train.batches import Collator, TrainFrames
        from tp_plugin.train.config import train_config_dict, validate_train_config
        from tp_plugin.train.gt_sampling import ObjectBank
        from tp_plugin.train.render_cache import RenderCache

        cfg = validate_train_config(cfg_data)
        resolved = train_config_dict(cfg)
        torch.manual_seed(0)
        self.cfg = cfg
        self.model = MODELS.build(resolved["model"]).train()
        self.cache = RenderCache(DATASETS.build({**resolved["train_data"], "num_frames": frames}), cache_dir)
        self.cache.warm(range(frames), 1)
        gt = cfg.data.augment.gt_sampling
        bank = None
        if cfg.data.augment.enabled and gt.enabled:
            bank = ObjectBank.collect((self.cache.frame(i, 1, boxes="crop").frame for i in range(frames)), gt)
        self.frames = TrainFrames(self.cache, self.model, cfg.data.augment, bank, cfg.data.min_points)
        self.collate = Collator(self.model)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=1e-4)
        self.n = frames

    def batch(self, step: int) -> tuple[Any, float]:
        """The collated batch of `step` and the seconds per sample it took (load, augment, collate)."""
        from tp_plugin.train.sampling import SampleRequest

        size = self.cfg.batch_size
        t0 = time.perf_counter()
        samples = [self.frames[SampleRequest((step * size + j) % self.n, 0, 7 * step + j)] for j in range(size)]
        batch = self.collate(samples)
        return batch, (time.perf_counter() - t0) / size

    def step(self, batch: Any, threads: int) -> float:
        """Seconds of one optimiser step on `batch` with `threads` torch threads."""
        import torch

        from tp_plugin.train.losses import detection_loss

        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        out = self.model.forward_train(batch.inputs)
        loss = detection_loss(out.heads[-1], batch.targets, self.cfg.loss).total
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return time.perf_counter() - t0


def measure(frames: int, rounds: int, threads: list[int], cache_dir: Path) -> list[dict[str, Any]]:
    setups = {name: Setup(cfg, frames, cache_dir) for name, cfg in configs().items()}
    data: dict[str, list[float]] = {name: [] for name in setups}
    steps: dict[tuple[str, int], list[float]] = {(name, t): [] for name in setups for t in threads}
    for r in range(rounds + 1):  # round 0 warms allocators and caches, untimed
        for name, s in setups.items():
            batch, per_sample = s.batch(r)
            for t in threads:
                took = s.step(batch, t)
                if r:
                    steps[(name, t)].append(took)
            if r:
                data[name].append(per_sample)
    rows = []
    for name in setups:
        row: dict[str, Any] = {"world": name, "data_s": statistics.median(data[name]), "n": rounds}
        for t in threads:
            row[f"step_{t}"] = statistics.median(steps[(name, t)])
        rows.append(row)
    return rows


def table(rows: list[dict[str, Any]], threads: list[int]) -> str:
    head = ["world", "data worker per sample (s)", *[f"step, {t} thread{'s' if t > 1 else ''} (s)" for t in threads]]
    lines = ["| " + " | ".join(head) + " |", "| --- |" + " ---: |" * (len(head) - 1)]
    for r in rows:
        lines.append(f"| {r['world']} | {r['data_s']:.3f} | " + " | ".join(f"{r[f'step_{t}']:.3f}" for t in threads)
                     + " |")
    by = {r["world"]: r for r in rows}
    if "v1" in by and "v2" in by:
        t = threads[0]
        lines.append(f"\nv2 / v1: data worker {by['v2']['data_s'] / by['v1']['data_s']:.2f}x, step with {t} "
                     f"thread{'s' if t > 1 else ''} {by['v2'][f'step_{t}'] / by['v1'][f'step_{t}']:.2f}x.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import os

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12, help="training frames per world (cycled)")
    ap.add_argument("--rounds", type=int, default=3, help="timed steps per world and thread count")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--write-docs", type=Path, default=None)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    cache = Path(os.environ.get("TP_CACHE_DIR") or Path.home() / ".cache" / "tp-plugin" / "render")
    rows = measure(args.frames, args.rounds, args.threads, cache)
    text = table(rows, args.threads)
    print(text)
    if args.write_docs:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from docs_section import replace_section

        cmd = "python benchmarks/bench_train_step.py " + " ".join(argv if argv is not None else sys.argv[1:])
        replace_section(args.write_docs, HEADING,
                        f"{HEADING}\n\nCommand: `{cmd}` (batch 2; medians over the rounds; both worlds and thread "
                        f"counts interleaved in one process on this 2-core machine).\n\n{text}\n\n{NOTE}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
