"""Small training configs on the cheap synthetic world: a few frames, a few steps, no workers."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tp_plugin.registries import MODELS, load_builtins

FAST_LIDAR = {"beams": 32, "azimuth_resolution": 0.8, "focus_fraction": 0.4}


def small_config(model: str, cache: Path, steps: int = 4, **extra: Any) -> dict[str, Any]:
    """A tp train config for `model` at the tiny preset with N_t 4096 on 8 fast-world frames."""
    load_builtins()
    mcfg = MODELS.preset_config(model, "tiny")
    mcfg["n_points"] = 4096
    g = mcfg["encoder"]
    world = {"x_range": g["x_range"], "y_range": g["y_range"], "lidar": FAST_LIDAR, "num_past": 2}
    cfg: dict[str, Any] = {
        "model": mcfg,
        "train_data": {"type": "synthetic", "split": "train", "num_frames": 8, **world},
        "val_data": {"type": "synthetic", "split": "val", "num_frames": 2, **world},
        "steps": steps, "batch_size": 2, "seed": 3, "log_every": 1,
        "schedule": {"type": "cosine", "warmup_steps": 1},
        "eval": {"every": 1000, "frames": 2, "past_scans": 2, "batch_size": 2},
        "checkpoint": {"every": 2, "keep_last": 5},
        "cycle": {"k_min": 1, "k_max": 2},
        "data": {"cache_dir": str(cache), "workers": 0},
        "prior_frames": 4,
    }
    cfg.update(extra)
    return cfg


@pytest.fixture(scope="session")
def train_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One render cache for the whole session (the frames are rendered once)."""
    return tmp_path_factory.mktemp("render_cache")


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
