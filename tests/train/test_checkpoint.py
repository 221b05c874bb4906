"""tp_plugin.train.checkpoint: exact resume (losses and RNG draws), pruning, weights_only state files."""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from tp_plugin.models.weights import CheckpointError, read_weights
from tp_plugin.train.checkpoint import (
    checkpoint_paths,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
    state_path,
)

CONFIG = {"type": "tiny_mlp", "hidden": 8, "dropout": 0.2}


def make(seed: int) -> tuple[nn.Module, torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler]:
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(4, 8), nn.BatchNorm1d(8), nn.ReLU(), nn.Dropout(0.2), nn.Linear(8, 1))
    model.config = dict(CONFIG)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.9 ** s)
    return model, opt, sched


def train(model: nn.Module, opt: torch.optim.Optimizer, sched: object, steps: int) -> list[float]:
    """Steps that draw from all three global RNGs (data, dropout, numpy noise, python jitter)."""
    losses = []
    model.train()
    for _ in range(steps):
        x = torch.randn(16, 4)
        noise = torch.from_numpy(np.random.rand(16, 1).astype(np.float32)) * random.random()
        loss = nn.functional.mse_loss(model(x), x.sum(1, keepdim=True) + noise)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    return losses


def draws() -> tuple[torch.Tensor, np.ndarray, float]:
    return torch.rand(5), np.random.rand(5), random.random()


def seed_all(seed: int) -> None:
    torch.manual_seed(seed), np.random.seed(seed), random.seed(seed)


def test_resume_gives_identical_losses_and_rng_draws(tmp_path: Path) -> None:
    seed_all(0)
    model, opt, sched = make(0)
    train(model, opt, sched, 3)
    sampler_rng = np.random.default_rng(4)
    sampler_rng.random(7)
    train_state = {"epoch": 1, "sampler": {"position": 7, "rng": sampler_rng.bit_generator.state},
                   "config": {"lr": 1e-2, "out": tmp_path}, "seen": np.arange(3), "best": np.float32(0.5)}
    path = save_checkpoint(tmp_path, 3, model, opt, sched, train_state)
    assert path == tmp_path / "checkpoints" / "step_00000003.safetensors" and state_path(path).is_file()
    want_losses, want_draws = train(model, opt, sched, 4), draws()

    seed_all(123)
    fresh, fresh_opt, fresh_sched = make(99)
    restored = load_checkpoint(latest_checkpoint(tmp_path), fresh, fresh_opt, fresh_sched)
    got_losses, got_draws = train(fresh, fresh_opt, fresh_sched, 4), draws()
    np.testing.assert_allclose(got_losses, want_losses, rtol=0, atol=1e-7)
    assert torch.equal(got_draws[0], want_draws[0]) and np.array_equal(got_draws[1], want_draws[1])
    assert got_draws[2] == want_draws[2]
    assert restored["step"] == 3 and restored["epoch"] == 1 and restored["config"] == {"lr": 1e-2, "out": str(tmp_path)}
    assert torch.equal(restored["seen"], torch.arange(3)) and restored["best"] == 0.5  # numpy -> tensor / number
    again = np.random.default_rng()
    again.bit_generator.state = restored["sampler"]["rng"]
    assert again.random() == sampler_rng.random()  # a numpy Generator's state travels in train_state


def test_state_file_is_weights_only_and_weights_are_safetensors(tmp_path: Path) -> None:
    model, opt, sched = make(0)
    train(model, opt, sched, 1)
    weights = save_checkpoint(tmp_path, 1, model, opt, sched, {"epoch": 0})
    state = state_path(weights)
    assert torch.serialization.get_unsafe_globals_in_checkpoint(state) == []
    payload = torch.load(state, weights_only=True)
    assert payload["step"] == 1 and set(payload["rng"]) == {"torch", "cuda", "numpy", "python"}
    assert isinstance(payload["rng"]["python"]["internal"], list)
    file = read_weights(weights)
    assert file.config == CONFIG and set(file.state) == set(model.state_dict())  # BatchNorm buffers too
    with pytest.raises(TypeError, match=r"^train_state\.hook: a function cannot be stored"):
        save_checkpoint(tmp_path, 2, model, opt, sched, {"hook": lambda: None})
    assert not checkpoint_paths(tmp_path, 2)[1].exists()


def test_keep_last_deletes_old_pairs_but_not_the_best(tmp_path: Path) -> None:
    model, opt, sched = make(0)
    folder = tmp_path / "checkpoints"
    for step in (1, 2, 3):
        save_checkpoint(tmp_path, step, model, opt, sched, {}, keep_last=2)
    assert sorted(p.name for p in folder.iterdir()) == [
        "step_00000002.safetensors", "step_00000002.state.pt", "step_00000003.safetensors", "step_00000003.state.pt"]
    (tmp_path / "best.json").write_text(json.dumps({"checkpoint": "checkpoints/step_00000003.safetensors"}))
    for step in (4, 5):
        save_checkpoint(tmp_path, step, model, opt, sched, {}, keep_last=1)
    assert sorted(p.name for p in folder.glob("*.safetensors")) == ["step_00000003.safetensors",
                                                                     "step_00000005.safetensors"]
    checkpoint_paths(tmp_path, 6)[1].write_bytes(b"")  # a state file whose weights were never written
    assert latest_checkpoint(tmp_path) == checkpoint_paths(tmp_path, 5)[0]
    assert latest_checkpoint(tmp_path / "nowhere") is None


def test_truncated_or_missing_state_is_a_one_line_error(tmp_path: Path) -> None:
    model, opt, sched = make(0)
    weights = save_checkpoint(tmp_path, 7, model, opt, sched, {"epoch": 2})
    state = state_path(weights)
    data = state.read_bytes()
    state.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError) as exc:
        load_checkpoint(weights, *make(1))
    assert "\n" not in str(exc.value) and str(exc.value).startswith(f"training state {state} is corrupt or truncated")
    state.unlink()
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(weights, *make(1))
    other, other_opt, other_sched = make(1)
    other.config = dict(CONFIG, hidden=16)
    save_checkpoint(tmp_path, 8, model, opt, sched, {})
    with pytest.raises(CheckpointError, match=r"model config differs .*: hidden 16 vs 8$"):
        load_checkpoint(checkpoint_paths(tmp_path, 8)[0], other, other_opt, other_sched)


def test_ddp_model_is_unwrapped(tmp_path: Path) -> None:
    """Names in the file carry no "module." prefix, and a DDP model loads them back."""
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1)
    try:
        model, opt, sched = make(0)
        ddp = nn.parallel.DistributedDataParallel(model)
        weights = save_checkpoint(tmp_path, 1, ddp, opt, sched, {})
        assert set(read_weights(weights).state) == set(model.state_dict())
        fresh, fresh_opt, fresh_sched = make(5)
        load_checkpoint(weights, nn.parallel.DistributedDataParallel(fresh), fresh_opt, fresh_sched)
        want = model.state_dict()
        assert all(torch.equal(v, want[k]) for k, v in fresh.state_dict().items())
    finally:
        dist.destroy_process_group()
