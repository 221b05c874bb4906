"""The training loop end to end on tiny configs: files, exact resume, transfer and freezing, the bias prior."""

from __future__ import annotations

import contextlib
import json

import pytest
import torch

from tp_plugin.models.weights import read_weights
from tp_plugin.registries import MODELS
from tp_plugin.train.trainer import TrainError, train

from .conftest import read_jsonl, small_config


class Interrupt(Exception):
    pass


def losses_of(cfg, run, resume=False, stop_at=None) -> dict[int, float]:
    seen: dict[int, float] = {}

    def hook(rec):
        seen[rec["step"]] = rec["loss"]
        if stop_at is not None and rec["step"] == stop_at:
            raise Interrupt

    with contextlib.suppress(Interrupt):
        train(None if resume else cfg, run, resume=resume, progress=False, on_step=hook)
    return seen


@pytest.mark.parametrize("model", ["pointpillars", "timepillars"])
def test_resume_continues_exactly(model, tmp_path, train_cache) -> None:
    cfg = small_config(model, train_cache, steps=8)
    whole = losses_of(cfg, tmp_path / "whole")
    assert sorted(whole) == list(range(1, 9))
    # interrupted during step 5 (after the checkpoint of step 4), then resumed
    part = losses_of(cfg, tmp_path / "cut", stop_at=5)
    assert max(part) == 5
    rest = losses_of(cfg, tmp_path / "cut", resume=True)
    assert sorted(rest) == [5, 6, 7, 8]
    for step in rest:
        assert rest[step] == pytest.approx(whole[step], rel=1e-6, abs=1e-6), step
    a = read_weights(tmp_path / "whole" / "last.safetensors").state
    b = read_weights(tmp_path / "cut" / "last.safetensors").state
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=1e-6) for k in a)


def test_a_resume_keeps_one_record_per_step(tmp_path, train_cache) -> None:
    cfg = small_config("pointpillars", train_cache, steps=8, checkpoint={"every": 4, "keep_last": 2})
    run = tmp_path / "cut"
    losses_of(cfg, run, stop_at=7)  # steps 5 and 6 were logged after the step-4 checkpoint
    assert [r["step"] for r in read_jsonl(run / "metrics.jsonl")] == [1, 2, 3, 4, 5, 6]
    rest = losses_of(cfg, run, resume=True)
    records = read_jsonl(run / "metrics.jsonl")
    assert [r["step"] for r in records if r["kind"] == "train"] == list(range(1, 9))
    assert {r["step"]: r["loss"] for r in records if r["kind"] == "train" and r["step"] > 4} == rest
    # elapsed_s counts the run's training time over the resume (max_minutes still bounds each process)
    elapsed = [r["elapsed_s"] for r in records if r["kind"] == "train"]
    assert elapsed == sorted(elapsed) and elapsed[4] > elapsed[3] > 0, elapsed


def test_a_run_writes_its_folder_and_learns(tmp_path, train_cache) -> None:
    cfg = small_config("pointpillars", train_cache, steps=30, eval={"every": 15, "frames": 2, "past_scans": 2})
    cfg["optim"] = {"lr": 0.003}
    run = tmp_path / "run"
    result = train(cfg, run, progress=False)
    assert result["step"] == 30
    for name in ("config.json", "class_stats.json", "metrics.jsonl", "best.safetensors", "best.json",
                 "last.safetensors", "loss_curve.png"):
        assert (run / name).is_file(), name
    records = read_jsonl(run / "metrics.jsonl")
    train_recs = [r for r in records if r["kind"] == "train"]
    evals = [r for r in records if r["kind"] == "eval"]
    assert [r["step"] for r in evals] == [15, 30] and {"NDS", "mAP", "classes", "bins"} <= set(evals[0])
    first, last = train_recs[0]["loss"], sum(r["loss"] for r in train_recs[-5:]) / 5
    assert last < first  # the loss goes down on a tiny problem
    assert all(0 <= r["data_wait"] <= 1 and r["samples_per_s"] > 0 for r in train_recs)
    # the weights file carries its model config, so tp eval / tp export can rebuild it
    assert read_weights(run / "best.safetensors").config == json.loads((run / "config.json").read_text())["model"]
    # a second run in the same folder is refused, a resume of a finished run does nothing more
    with pytest.raises(TrainError, match="already holds a run"):
        train(cfg, run, progress=False)
    with pytest.raises(TrainError, match="differs from the run's in steps"):
        train({**cfg, "steps": 31}, run, resume=True, progress=False)


def test_the_classifier_bias_starts_at_the_class_priors(tmp_path, train_cache) -> None:
    cfg = small_config("pointpillars", train_cache, steps=1, optim={"lr": 1e-12})
    run = tmp_path / "run"
    train(cfg, run, progress=False)
    stats = json.loads((run / "class_stats.json").read_text())
    freq = torch.tensor(stats["frequencies"], dtype=torch.float64)
    assert stats["bias_initialised"] and freq.shape == (4,) and abs(float(freq.sum()) - 1) < 1e-9
    assert freq[0] > 0.9 and (freq[1:] > 0).all()
    model = MODELS.build(cfg["model"])
    model.load_state_dict(read_weights(run / "checkpoints" / "step_00000001.safetensors").state)
    head = model.dense.head
    probs = torch.softmax(head(torch.rand(1, head.in_channels, 4, 4)).cls_logits, dim=1)
    assert torch.allclose(probs, freq.float()[None, :, None, None].expand_as(probs), atol=1e-4)


def test_transfer_pointpillars_to_timepillars_with_freezing(tmp_path, train_cache) -> None:
    pp = tmp_path / "pp"
    train(small_config("pointpillars", train_cache, steps=2), pp, progress=False)
    freeze = ["encoder", "dense.backbone.blocks"]
    cfg = small_config("timepillars", train_cache, steps=3,
                       transfer={"init_from": str(pp / "last.safetensors"), "freeze": freeze})
    tp = tmp_path / "tp"
    train(cfg, tp, progress=False)
    report = json.loads((tp / "transfer.json").read_text())
    assert any(n.startswith("encoder.") for n in report["transferred"])
    assert any(n.startswith("dense.backbone.blocks.") for n in report["transferred"])
    assert any(n.startswith("dense.memory.") for n in report["missing"])
    source = read_weights(pp / "last.safetensors").state
    after = read_weights(tp / "last.safetensors").state
    for name in (n for n in after if n.startswith(("encoder.", "dense.backbone.blocks."))):
        # frozen: weights and batch-norm statistics exactly as transferred
        assert torch.equal(after[name], source[name]), name
    moved = [n for n in after if n.startswith("dense.backbone.deblocks.") and n.endswith("weight")]
    assert any(not torch.equal(after[n], source[n]) for n in moved)  # the upsampling blocks still learn
    with pytest.raises(ValueError, match=r"no module 'encodr'.*did you mean 'encoder'"):
        train({**cfg, "transfer": {"freeze": ["encodr"]}}, tmp_path / "typo", progress=False)
