"""What a run builds before its first step: the model with transfer and freezing, the optimiser and
schedule, the class statistics, and the process group under torchrun."""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np
import torch
from torch import nn

from registry.errors import suggest

from .config import OptimConfig, ScheduleConfig
from .targets import assign_targets, class_cell_counts


# ---------------------------------------------------------------------------------------------
# distributed
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DistInfo:
    """This process's place in a torchrun job (rank 0 of 1 without torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str) -> DistInfo:
    """Join the torchrun process group (nccl on CUDA, gloo on CPU) when WORLD_SIZE > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    backend = "nccl" if device.startswith("cuda") else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        # rank 0 alone renders the cache and evaluates while the others wait: a generous timeout
        dist.init_process_group(backend=backend, timeout=timedelta(hours=2))
    return DistInfo(rank, world, local)


def sync_batchnorm_except_masked(model: nn.Module) -> nn.Module:
    """SyncBatchNorm for the 2-D batch norms (CUDA only); the encoder's masked norm stays local.

    `SyncBatchNorm.convert_sync_batchnorm` would replace the encoder's MaskedBatchNorm1d (a BatchNorm1d
    subclass) by a plain SyncBatchNorm and lose its validity mask, so statistics would include padding.
    Each rank therefore keeps its own masked statistics over its valid points (documented choice).
    torch's SyncBatchNorm runs on GPUs only, so on CPU (gloo) every batch norm stays local.
    """
    for name, child in list(model.named_children()):
        if type(child) is nn.BatchNorm2d:
            sync = nn.SyncBatchNorm(child.num_features, child.eps, child.momentum, child.affine,
                                    child.track_running_stats)
            sync.load_state_dict(child.state_dict())
            setattr(model, name, sync)
        else:
            sync_batchnorm_except_masked(child)
    return model


# ---------------------------------------------------------------------------------------------
# freezing
# ---------------------------------------------------------------------------------------------
def freeze_modules(model: nn.Module, paths: Sequence[str]) -> list[str]:
    """Freeze the parameters under each module path; ValueError with the close match for an unknown path."""
    modules = dict(model.named_modules())
    frozen = []
    for path in paths:
        if path not in modules or path == "":
            hint = suggest(path, [n for n in modules if n])
            raise ValueError(f"transfer.freeze: no module {path!r} in {type(model).__name__}{hint}")
        for p in modules[path].parameters():
            p.requires_grad_(False)
        frozen.append(path)
    return frozen


def frozen_norms(model: nn.Module, paths: Sequence[str]) -> list[nn.Module]:
    """The batch norms under frozen paths: they stay in eval mode (running statistics fixed)."""
    modules = dict(model.named_modules())
    out: list[nn.Module] = []
    for path in paths:
        out += [m for m in modules[path].modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    return out


def set_train_mode(model: nn.Module, frozen: Iterable[nn.Module]) -> None:
    """model.train(), then the frozen batch norms back to eval."""
    model.train()
    for m in frozen:
        m.eval()


# ---------------------------------------------------------------------------------------------
# optimiser and schedule
# ---------------------------------------------------------------------------------------------
def make_optimizer(model: nn.Module, cfg: OptimConfig) -> torch.optim.AdamW:
    """AdamW over the trainable parameters; no weight decay on biases and norm weights (1-D tensors)."""
    decay: list[nn.Parameter] = []
    plain: list[nn.Parameter] = []
    for p in model.parameters():
        if p.requires_grad:
            (plain if p.dim() <= 1 else decay).append(p)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": plain, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas)


def lr_factor(step: int, total: int, cfg: ScheduleConfig) -> float:
    """The learning-rate multiplier at `step`: linear warm-up, then cosine / one-cycle decay / constant."""
    warm = min(cfg.warmup_steps, max(total - 1, 0))
    if cfg.type == "onecycle":
        warm = max(warm, int(0.3 * total))
        if step < warm:
            return 0.04 + 0.96 * step / max(warm, 1)  # from lr / 25, as torch's OneCycleLR
    elif step < warm:
        return (step + 1) / (warm + 1)
    if cfg.type == "constant":
        return 1.0
    progress = min(1.0, (step - warm) / max(total - warm, 1))
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def make_scheduler(optimizer: torch.optim.Optimizer, total: int,
                   cfg: ScheduleConfig) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, total, cfg))


# ---------------------------------------------------------------------------------------------
# class statistics
# ---------------------------------------------------------------------------------------------
def class_frequencies(frames: Iterable[Any], head_grid: Any) -> np.ndarray:
    """Share of valid head cells per label (background first) over the targets of `frames`."""
    counts = None
    for frame in frames:
        c = class_cell_counts(assign_targets([frame.boxes], head_grid))
        counts = c if counts is None else counts + c
    if counts is None:
        raise ValueError("class statistics need at least one training frame")
    counts = counts.astype(np.float64) + 1.0  # a class never seen still gets a finite weight and prior
    return counts / counts.sum()
