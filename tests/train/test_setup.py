"""Run setup pieces: the schedule, freezing, the DDP batch-norm policy, the optimiser groups."""

from __future__ import annotations

import itertools
import math

import pytest
from torch import nn

from tp_plugin.models.encoder import MaskedBatchNorm1d
from tp_plugin.registries import MODELS, load_builtins
from tp_plugin.train.config import OptimConfig, ScheduleConfig
from tp_plugin.train.setup import freeze_modules, lr_factor, make_optimizer, sync_batchnorm_except_masked


def tiny(name: str = "pointpillars") -> nn.Module:
    load_builtins()
    return MODELS.build(MODELS.preset_config(name, "tiny"))


def test_cosine_schedule_warms_up_then_decays_to_the_floor() -> None:
    cfg = ScheduleConfig(type="cosine", warmup_steps=10, min_lr_ratio=0.01)
    f = [lr_factor(s, 110, cfg) for s in range(111)]
    assert f[0] == pytest.approx(1 / 11) and f[9] == pytest.approx(10 / 11)
    assert f[10] == pytest.approx(1.0) and f[60] == pytest.approx(0.01 + 0.99 * 0.5)
    assert f[110] == pytest.approx(0.01) and all(a >= b - 1e-12 for a, b in itertools.pairwise(f[10:]))
    one = [lr_factor(s, 100, ScheduleConfig(type="onecycle", warmup_steps=0, min_lr_ratio=0.0)) for s in range(101)]
    assert one[0] == pytest.approx(0.04) and max(one) == pytest.approx(1.0) and one[100] == pytest.approx(0.0)
    assert math.isclose(lr_factor(50, 100, ScheduleConfig(type="constant", warmup_steps=0)), 1.0)


def test_the_masked_encoder_norm_stays_local_where_torch_would_replace_it() -> None:
    model = tiny()
    assert isinstance(model.encoder.norm, MaskedBatchNorm1d)
    # torch's converter turns every _BatchNorm into a plain SyncBatchNorm, the masked one included (its mask lost)
    converted = nn.SyncBatchNorm.convert_sync_batchnorm(tiny())
    assert type(converted.encoder.norm) is nn.SyncBatchNorm
    ours = sync_batchnorm_except_masked(model)
    assert type(ours.encoder.norm) is MaskedBatchNorm1d
    norms = [m for m in ours.dense.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    assert norms and all(type(m) is nn.SyncBatchNorm for m in norms)


def test_freezing_by_path_and_the_optimiser_groups() -> None:
    model = tiny()
    assert freeze_modules(model, ["encoder", "dense.backbone.blocks.0"]) == ["encoder", "dense.backbone.blocks.0"]
    assert not any(p.requires_grad for p in model.encoder.parameters())
    assert all(p.requires_grad for p in model.dense.backbone.blocks[1].parameters())
    opt = make_optimizer(model, OptimConfig())
    trainable = {id(p) for p in model.parameters() if p.requires_grad}
    in_groups = [id(p) for g in opt.param_groups for p in g["params"]]
    assert sorted(in_groups) == sorted(trainable)
    assert opt.param_groups[1]["weight_decay"] == 0.0 and all(p.dim() <= 1 for p in opt.param_groups[1]["params"])
    with pytest.raises(ValueError, match=r"no module 'dense.backbone.block' .*did you mean 'dense.backbone.blocks'"):
        freeze_modules(model, ["dense.backbone.block"])
