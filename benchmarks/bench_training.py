"""TimePillars training-step cost against the warm-up length k, truncated vs full backprop, at `lite-120m`.

Each (k, mode) runs in a fresh subprocess so its peak memory (ru_maxrss above the process's RSS just
before the first step) is its own. The steps use real paper-world scans from the render cache, the
model's own `prepare` and `assign_targets`, and the trainer's loss, exactly as `tp train` does.

    .venv/bin/python benchmarks/bench_training.py --ks 1 2 5 10 --steps 4 --write-docs docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def one(k: int, mode: str, steps: int, batch: int, cache: str, threads: int) -> dict:
    """Time `steps` training steps after one warm-up step; peak RSS growth over the steps."""
    import torch

    from tp_plugin.registries import DATASETS, MODELS, load_builtins
    from tp_plugin.train.augment import AugmentConfig
    from tp_plugin.train.batches import Collator, TrainFrames
    from tp_plugin.train.losses import LossConfig, detection_loss
    from tp_plugin.train.render_cache import RenderCache
    from tp_plugin.train.sampling import SampleRequest

    torch.set_num_threads(threads)
    load_builtins()
    torch.manual_seed(0)
    model = MODELS.build(MODELS.preset_config("timepillars", "lite-120m")).train()
    ds = DATASETS.build({"type": "synthetic", "split": "train", "num_frames": 8})
    frames = TrainFrames(RenderCache(ds, cache), model, AugmentConfig())
    collate = Collator(model)
    def batches():  # one at a time, so held inputs do not count as the step's memory
        for i in range(steps + 1):
            yield collate([frames[SampleRequest((i * batch + j) % len(ds), k, 7 * i + j)] for j in range(batch)])

    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    grad_steps = 1 if mode == "truncated" else None
    times, base = [], None
    for i, b in enumerate(batches()):
        if i == 1:
            base = rss_mb()
            resource_base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        t0 = time.perf_counter()
        out = model.forward_train(b.inputs, grad_steps=grad_steps)
        loss = detection_loss(out.heads[-1], b.targets, LossConfig()).total + model.aux_loss(out)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"k": k, "mode": mode, "batch": batch, "step_s": statistics.median(times), "peak_rss_mb": peak,
            "rss_before_mb": base, "growth_mb": max(0.0, peak - max(base or 0.0, resource_base)), "n": len(times)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ks", type=int, nargs="+", default=[1, 2, 5, 10])
    ap.add_argument("--modes", nargs="+", default=["truncated", "full"])
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", default=str(Path.home() / ".cache" / "tp-plugin" / "render"))
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--write-docs", default=None)
    args = ap.parse_args()
    if args.one:
        k, mode = args.one.split(":")
        print(json.dumps(one(int(k), mode, args.steps, args.batch, args.cache, args.threads)))
        return
    rows = []
    for mode in args.modes:
        for k in args.ks:
            cmd = [sys.executable, __file__, "--one", f"{k}:{mode}", "--steps", str(args.steps), "--batch",
                   str(args.batch), "--threads", str(args.threads), "--cache", args.cache]
            done = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT)
            rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
            print(rows[-1], file=sys.stderr)
    lines = ["| mode | k | step (s, median) | peak RSS (MB) | RSS growth over the steps (MB) |",
             "| --- | ---: | ---: | ---: | ---: |"]
    lines += [f"| {r['mode']} | {r['k']} | {r['step_s']:.3f} | {r['peak_rss_mb']:.0f} | {r['growth_mb']:.0f} |"
              for r in rows]
    trunc = {r["k"]: r for r in rows if r["mode"] == "truncated"}
    if 1 in trunc and 10 in trunc:
        ratio = trunc[10]["peak_rss_mb"] / trunc[1]["peak_rss_mb"]
        lines.append(f"\nTruncated mode: peak memory at k = 10 is {ratio:.2f}x peak memory at k = 1 (goal <= 1.1x).")
    text = "\n".join(lines)
    print(text)
    if args.write_docs:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from docs_section import replace_section

        cmd = "python benchmarks/bench_training.py " + " ".join(sys.argv[1:])
        heading = "## Training step against k (TimePillars lite-120m)"
        replace_section(Path(args.write_docs), heading,
                        f"{heading}\n\nCommand: `{cmd}` (batch {args.batch}, {args.threads} threads, each row a "
                        f"fresh process).\n\n{text}\n")


if __name__ == "__main__":
    main()
