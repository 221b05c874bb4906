"""`tp train` under torchrun: 2 CPU processes (gloo), identical parameters across ranks, resume under DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from tp_plugin.models.weights import read_weights

from .conftest import small_config

WORKER = Path(__file__).with_name("ddp_worker.py")
BUFFERS = ("running_mean", "running_var", "num_batches_tracked")


def torchrun(tmp_path: Path, *args: str) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[2]),
                                                                           os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(WORKER), *args]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]


def test_two_processes_keep_identical_parameters_and_resume(tmp_path, train_cache) -> None:
    cfg = small_config("pointpillars", train_cache, steps=4)
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps(cfg))
    run = tmp_path / "run"
    torchrun(tmp_path, str(cfg_file), str(run), str(tmp_path / "a"), "--stop-at", "3")
    info = [json.loads((tmp_path / f"a.rank{r}.json").read_text()) for r in (0, 1)]
    assert [i["world"] for i in info] == [2, 2] and [i["sampler_rank"] for i in info] == [0, 1]
    ranks = [read_weights(tmp_path / f"a.rank{r}.safetensors").state for r in (0, 1)]
    start = read_weights(run / "checkpoints" / "step_00000002.safetensors").state
    assert ranks[0].keys() == ranks[1].keys()
    params = [n for n in ranks[0] if not n.endswith(BUFFERS)]  # batch-norm statistics stay per rank on CPU
    assert len(params) > 20
    for name in params:
        assert torch.equal(ranks[0][name], ranks[1][name]), name
    assert any(not torch.equal(ranks[0][n], start[n]) for n in start)  # step 3 moved them on
    # logs and checkpoints come from rank 0 only; resume under DDP from the step-2 checkpoint
    assert sorted(p.name for p in (run / "checkpoints").glob("*.safetensors")) == ["step_00000002.safetensors"]
    torchrun(tmp_path, str(cfg_file), str(run), str(tmp_path / "b"), "--resume")
    resumed = [read_weights(tmp_path / f"b.rank{r}.safetensors").state for r in (0, 1)]
    assert all(torch.equal(resumed[0][n], resumed[1][n]) for n in params)
    assert json.loads((tmp_path / "b.rank1.json").read_text())["step"] == 4
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()
             if json.loads(line)["kind"] == "train"]
    assert steps == [1, 2, 3, 4]  # one log line per step, written by rank 0 only (step 3 again after resume)
