"""The training config: model, data, optimiser, schedule, cycle, transfer, eval and checkpointing, as data.

Validated like the model configs (`extra="forbid"` everywhere, dotted paths and close matches in
errors); `apply_overrides` gives `tp train --set dotted.key=value` the same checks. The model and the
two datasets are registry components (`Component[ConfigModel, MODELS]`, `Component[ConfigModel, DATASETS]`),
so their configs are validated by their own registries.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from registry import Component, ConfigError, ConfigModel, to_dict
from registry.config import validate_entry_config
from registry.errors import suggest
from tp_plugin.registries import DATASETS, MODELS

from .augment import AugmentConfig
from .losses import LossConfig

CONFIG_DIR = Path(__file__).with_name("configs")
"""The ready configs shipped with the package (`tp train pointpillars-lite-120m`)."""


class OptimConfig(ConfigModel):
    """AdamW (the paper's optimiser) and gradient-norm clipping."""

    lr: float = Field(2e-3, gt=0, description="peak learning rate")
    weight_decay: float = Field(0.01, ge=0)
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float | None = Field(10.0, gt=0, description="max global gradient norm; None: no clipping")


class ScheduleConfig(ConfigModel):
    """Learning-rate schedule over `steps`: linear warm-up, then cosine to min_lr_ratio * lr, or one-cycle."""

    type: Literal["cosine", "onecycle", "constant"] = "cosine"
    warmup_steps: int = Field(100, ge=0)
    min_lr_ratio: float = Field(0.01, ge=0, le=1)


class CycleConfig(ConfigModel):
    """The recurrent training cycle (paper section 4.2): k past scans warm the memory up, then the keyframe."""

    k_min: int = Field(0, ge=0, le=100, description="fewest past scans drawn per step (0: some keyframes meet a "
                       "cold state, as the first scan after a reset does in `tp run`)")
    k_max: int = Field(10, ge=0, le=100, description="most past scans drawn per step (ZOD has 10)")
    grad_steps: int | None = Field(1, ge=1, description="scans backpropagated through (the last m); None: all "
                                   "(full BPTT); 1: the graph is cut at the warm-up, memory does not grow with k")

    @model_validator(mode="after")
    def _check(self) -> CycleConfig:
        if self.k_min > self.k_max:
            raise ValueError(f"k_min ({self.k_min}) must be <= k_max ({self.k_max})")
        return self


class TransferConfig(ConfigModel):
    """Transfer learning: start from matching weights of another run and freeze modules by path."""

    init_from: str | None = Field(None, description="a .safetensors file; tensors whose names and shapes match load")
    freeze: tuple[str, ...] = Field((), description="module paths to freeze, e.g. encoder, dense.backbone.blocks.0")
    widen: tuple[str, ...] = Field((), description="tensors (names, module prefixes or globs) whose input width "
                                   "grew, e.g. dense.head for a TimePillars head_skip from a PointPillars: the "
                                   "file's weights fill the leading input channels, the new ones start at zero; "
                                   "PATTERN@N inserts the new ones at input column N, e.g. encoder.linear@4 for "
                                   "an MF PointPillars (time lag after x, y, z, intensity) from a PointPillars")

    @model_validator(mode="after")
    def _check_widen(self) -> TransferConfig:
        from tp_plugin.models.weights import parse_widen

        for entry in self.widen:
            parse_widen(entry)
        return self


class EvalConfig(ConfigModel):
    """The periodic evaluation on the val split, with the project's own metrics."""

    every: int = Field(500, ge=1, description="evaluate every N steps (and at the end)")
    frames: int = Field(60, ge=1, description="val keyframes evaluated")
    score_floor: float = Field(0.05, ge=0, le=1, description="detections above this score are scored (AP "
                               "integrates over scores); the runtime's display threshold is separate")
    past_scans: int = Field(10, ge=0, le=100, description="past scans TimePillars streams before each keyframe")
    batch_size: int = Field(4, ge=1)


class CheckpointConfig(ConfigModel):
    """When checkpoints are written and how many are kept (the best by NDS is always kept)."""

    every: int = Field(250, ge=1, description="write a checkpoint every N steps (and at the end)")
    keep_last: int = Field(3, ge=1)


class DataConfig(ConfigModel):
    """Loading: the render cache, workers, augmentation."""

    cache_dir: str | None = Field(None, description="render cache folder; None: $TP_CACHE_DIR or "
                                  "~/.cache/tp-plugin/render")
    cache_margin: float = Field(40.0, ge=0, description="metres kept around the annotated region in cached scans")
    prewarm: bool = Field(True, description="render the training frames into the cache before the first step")
    workers: int = Field(1, ge=0, le=64, description="DataLoader worker processes")
    min_points: int = Field(1, ge=1, le=1000, description="a box is a positive only with at least this many points "
                            "in the scans the model reads; with fewer it is ignored (masked out of both losses). "
                            "1: every box with a point, the dataset's own rule")
    sparse_boxes: Literal["ignore", "background"] = Field(
        "ignore", description="what a box with fewer than min_points points (and one with none) becomes in "
        "training: 'ignore' masks its cells out of both losses; 'background' drops it, so its cells are "
        "negatives and the detector learns that no points is no object (mmdetection3d's "
        "ObjectMinPointsFilter, OpenPCDet's min-points filters)")
    augment: AugmentConfig = Field(default_factory=AugmentConfig)


class TrainConfig(ConfigModel):
    """Everything one `tp train` run needs; `config.json` in the run folder is this, resolved."""

    # any registered model or dataset (plugins included), so their configs are only known as ConfigModels
    model: Component[ConfigModel, MODELS] = Field(default={"type": "pointpillars"}, validate_default=True)
    train_data: Component[ConfigModel, DATASETS] = Field(
        default={"type": "synthetic", "split": "train", "num_frames": 2000}, validate_default=True)
    val_data: Component[ConfigModel, DATASETS] = Field(
        default={"type": "synthetic", "split": "val", "num_frames": 60}, validate_default=True)
    steps: int = Field(2000, ge=1, description="optimiser steps")
    batch_size: int = Field(2, ge=1, description="samples per step (per process under DDP)")
    seed: int = Field(0, ge=0)
    device: str = Field("cpu", description="torch device; under torchrun each rank takes cuda:LOCAL_RANK")
    amp: bool = Field(False, description="torch.autocast mixed precision (GPUs)")
    threads: int | None = Field(None, ge=1, description="torch intra-op threads; None: torch's default")
    max_minutes: float | None = Field(None, gt=0, description="stop cleanly (checkpoint + eval) after this long")
    log_every: int = Field(10, ge=1)
    prior_frames: int = Field(64, ge=1, description="training frames whose targets give the class frequencies")
    optim: OptimConfig = Field(default_factory=OptimConfig)
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    cycle: CycleConfig = Field(default_factory=CycleConfig)
    transfer: TransferConfig = Field(default_factory=TransferConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)
    checkpoint: CheckpointConfig = Field(default_factory=CheckpointConfig)
    data: DataConfig = Field(default_factory=DataConfig)


def validate_train_config(data: Mapping[str, Any]) -> TrainConfig:
    """A TrainConfig from plain data; ConfigError with every issue's dotted path (`train.` prefix)."""
    if not isinstance(data, Mapping):
        raise ConfigError([("train", f"a training config must be a JSON object, got {type(data).__name__}")])
    data = {k: v for k, v in data.items() if not (k == "type" and v == "train")}  # to_dict's own tag
    cfg = validate_entry_config(TrainConfig, copy.deepcopy(data), "train", "train")
    assert isinstance(cfg, TrainConfig)
    return cfg


def train_config_dict(cfg: TrainConfig) -> dict[str, Any]:
    """The resolved config as plain JSON-able data (what `config.json` holds)."""
    data = to_dict(cfg)
    data.pop("type", None)
    return data


def parse_override(item: str) -> tuple[list[str], Any]:
    """`dotted.key=value` -> (path, value): the value is read as JSON, else kept as a string."""
    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError([("--set", f"expected dotted.key=value, got {item!r}")])
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return [p for p in key.strip().split(".")], value


def apply_overrides(data: Mapping[str, Any], items: Sequence[str]) -> dict[str, Any]:
    """The config with each `--set dotted.key=value` applied; an unknown key is refused with its close match."""
    out = copy.deepcopy(dict(data))
    resolved = train_config_dict(validate_train_config(out)) if items else out  # defaults, to know the keys
    for item in items:
        path, value = parse_override(item)
        node, known = out, resolved
        for depth, part in enumerate(path):
            if not isinstance(known, Mapping) or part not in known:
                options = list(known) if isinstance(known, Mapping) else []
                hint = suggest(part, options)
                where = ".".join(["train", *path[: depth + 1]])
                raise ConfigError([(f"--set {where}", f"unknown key {part!r}{hint}")])
            if depth == len(path) - 1:
                node[part] = value
            else:
                if not isinstance(node.get(part), dict):
                    node[part] = copy.deepcopy(known[part]) if isinstance(known[part], Mapping) else {}
                node, known = node[part], known[part]
    return out


def shipped_configs() -> list[str]:
    """Names of the ready configs shipped in tp_plugin/train/configs."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json"))


def resolve_config_path(name_or_path: str) -> Path:
    """A config file path, or the shipped config of that name."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = CONFIG_DIR / f"{name_or_path}.json"
    if shipped.is_file():
        return shipped
    hint = suggest(name_or_path, shipped_configs())
    raise ConfigError([("config", f"{name_or_path}: no such file and no shipped config of that name{hint} "
                                  f"(shipped: {', '.join(shipped_configs())})")])
