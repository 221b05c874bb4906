"""Run under `torchrun --nproc_per_node=2`: train (or resume) a tiny run, then write this rank's parameters.

argv: CONFIG.json RUN_DIR OUT_PREFIX [--resume] [--stop-at N]
"""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path

import torch
import torch.distributed as dist

from tp_plugin.models.weights import save_weights
from tp_plugin.train import trainer


class Stop(Exception):
    pass


def main() -> None:
    cfg_file, run_dir, out = sys.argv[1:4]
    resume = "--resume" in sys.argv
    stop_at = int(sys.argv[sys.argv.index("--stop-at") + 1]) if "--stop-at" in sys.argv else None
    torch.set_num_threads(1)
    captured = {}
    original = trainer._Run.fit

    def fit(self):  # keep a handle on the run to write this rank's model at the end
        captured["run"] = self
        return original(self)

    trainer._Run.fit = fit

    def hook(rec):
        if stop_at is not None and rec["step"] == stop_at:
            raise Stop

    cfg = None if resume else json.loads(Path(cfg_file).read_text())
    with contextlib.suppress(Stop):
        trainer.train(cfg, run_dir, resume=resume, progress=False, on_step=hook)
    run = captured["run"]
    rank = dist.get_rank()
    save_weights(run.model, f"{out}.rank{rank}.safetensors")
    with open(f"{out}.rank{rank}.json", "w") as f:
        json.dump({"rank": rank, "world": dist.get_world_size(), "step": run.step,
                   "sampler_rank": run.sampler.rank}, f)
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
