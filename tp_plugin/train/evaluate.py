"""The trainer's periodic evaluation: val keyframes from the render cache, scored with tp eval's metrics.

Ground truth carries the dataset's ignore rule (no point in any of the keyframe's 1 + num_past
scans), the same for all three models: every val frame is read with all its scans, and each model
reads the ones it uses (TimePillars streams up to `past_scans` of them before the keyframe).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from tp_plugin.data.types import Frame
from tp_plugin.eval.inference import predict_frames
from tp_plugin.eval.metrics import EvalSettings, evaluate
from tp_plugin.eval.report import result_to_json
from tp_plugin.postprocess.pipeline import PostprocessConfig

from .frames import FrameSource


def evaluate_model(model: Any, cache: FrameSource, frames: int, score_floor: float, past_scans: int,
                   batch_size: int, device: torch.device | str) -> dict[str, Any]:
    """tp eval's JSON contract (NDS, mAP, classes, bins, ...) of `model` on the first `frames` val frames.

    The model runs in eval mode and gets its training/eval mode back afterwards.
    """
    n = min(frames, len(cache.dataset))
    scans = 1 + cache.dataset.settings.num_past
    post = PostprocessConfig(score_threshold=score_floor)
    was_training = model.training
    gt, pred = predict_frames(model, _distinct_frames(cache, n, scans), post, batch_size, device,
                              past_scans=past_scans)
    model.train(was_training)
    return result_to_json(evaluate(gt, pred, EvalSettings()))


def _distinct_frames(cache: FrameSource, n: int, scans: int) -> Iterator[Frame]:
    """The first n frames, each once: a source that replaced an unreadable frame by a later one does not
    score that later frame twice."""
    seen: set[str] = set()
    for i in range(n):
        frame = cache.frame(i, scans).frame
        if frame.frame_id not in seen:
            seen.add(frame.frame_id)
            yield frame


def val_frames(config: dict[str, Any], count: int, workers: int = 0) -> list[Frame]:
    """The first `count` val keyframes of a training config (a run's config.json), each with its 1 + num_past
    scans, read as the trainer's periodic evaluation reads them: through the render cache (the config's
    `data.cache_dir`, else TP_CACHE_DIR or ~/.cache), which a finished run has already filled."""
    from tp_plugin.registries import DATASETS, load_builtins

    from .config import train_config_dict, validate_train_config
    from .frames import frame_source
    from .trainer import default_cache_dir

    load_builtins()
    cfg = validate_train_config(config)
    data = train_config_dict(cfg)["val_data"]
    dataset = DATASETS.build({**data, "num_frames": max(count, int(data.get("num_frames") or 0))})
    source = frame_source(dataset, Path(cfg.data.cache_dir) if cfg.data.cache_dir else default_cache_dir(),
                          cfg.data.cache_margin)
    scans = 1 + dataset.settings.num_past
    source.warm(range(count), scans, workers=workers)
    return list(_distinct_frames(source, count, scans))
