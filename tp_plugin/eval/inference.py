"""Run a detector over annotated frames and collect ground truth and predictions for evaluate().

Works with detectors that expose ``prepare(frames)`` and ``head_grid``: single-pass ones whose
``prepare`` gives ``(points, mask)`` and ``forward(points, mask) -> HeadOutput`` (PointPillars,
MF PointPillars), and recurrent ones (``recurrent = True``, TimePillars) whose ``prepare`` gives
``(points_seq, mask_seq, transforms)`` and ``forward`` one HeadOutput per scan, oldest first: each
frame's past scans run from a reset and the keyframe's (last) head maps are decoded.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

from tp_plugin.data.types import Boxes, Frame
from tp_plugin.postprocess.pipeline import PostprocessConfig, postprocess


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the model; one-line message."""


def supports_inference(model: Any) -> bool:
    """Whether predict_frames can drive this model (see the module docstring)."""
    return all(hasattr(model, name) for name in ("prepare", "head_grid")) and callable(model)


def load_checkpoint(model: torch.nn.Module, path: str | os.PathLike[str]) -> None:
    """Load weights saved with torch.save: a state dict, or a dict holding one under 'model' or 'state_dict'.

    The load is strict: missing or unexpected parameters raise CheckpointError naming a few of them.
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a directory, not a file saved with torch.save")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt or foreign file
        raise CheckpointError(f"checkpoint {path} cannot be read by torch.load ({type(exc).__name__})") from None
    state = _state_dict(data)
    if state is None:
        raise CheckpointError(f"checkpoint {path} holds no state dict (expected a mapping of tensors, or one "
                              "under 'model' or 'state_dict')")
    try:
        result = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shape mismatches
        detail = next((line.strip() for line in str(exc).splitlines() if "size mismatch" in line), "shape mismatch")
        raise CheckpointError(f"checkpoint {path} does not fit the model: {detail}") from None
    problems = []
    if result.missing_keys:
        problems.append(f"missing {_few(result.missing_keys)}")
    if result.unexpected_keys:
        problems.append(f"unexpected {_few(result.unexpected_keys)}")
    if problems:
        raise CheckpointError(f"checkpoint {path} does not fit the model: {'; '.join(problems)}")


def predict_frames(
    model: Any,
    frames: Iterable[Frame],
    config: PostprocessConfig | None = None,
    batch_size: int = 1,
    device: str | torch.device = "cpu",
    progress: Callable[[int], None] | None = None,
) -> tuple[dict[str, Boxes], dict[str, Boxes]]:
    """(ground truth, predictions), both {frame_id: Boxes}, in frame order.

    The model is switched to eval mode and moved to ``device``; NMS and decode run per frame.
    """
    if not supports_inference(model):
        raise TypeError(f"{type(model).__name__} has no prepare()/head_grid: not a pillar detector")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    model.eval()
    model.to(device)
    gt: dict[str, Boxes] = {}
    pred: dict[str, Boxes] = {}
    batch: list[Frame] = []

    def flush() -> None:
        out = keyframe_heads(model, batch, device)
        for frame, boxes in zip(batch, postprocess(out.cls_logits, out.box, model.head_grid, config), strict=True):
            key = _frame_key(frame, gt)
            gt[key], pred[key] = frame.boxes, boxes
        if progress is not None:
            progress(len(gt))
        batch.clear()

    for frame in frames:
        batch.append(frame)
        if len(batch) == batch_size:
            flush()
    if batch:
        flush()
    return gt, pred


def keyframe_heads(model: Any, frames: list[Frame], device: str | torch.device = "cpu") -> Any:
    """The HeadOutput of each frame's keyframe, batched (the model is used as it is: call eval() first)."""
    prepared = model.prepare(frames)
    with torch.no_grad():
        if getattr(model, "recurrent", False):
            points, masks, transforms = prepared
            heads = model([p.to(device) for p in points], [m.to(device) for m in masks], transforms.to(device))
            return heads[-1]
        points, mask = prepared
        return model(points.to(device), mask.to(device))


def _frame_key(frame: Frame, seen: Mapping[str, Boxes]) -> str:
    key = frame.frame_id or f"{len(seen):06d}"
    if key in seen:
        raise ValueError(f"frame id {key!r} appears twice")
    return key


def _state_dict(data: Any) -> Mapping[str, torch.Tensor] | None:
    if isinstance(data, Mapping):
        for key in ("model", "state_dict"):
            if isinstance(data.get(key), Mapping):
                data = data[key]
                break
        if data and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in data.items()):
            return data
    return None


def _few(keys: list[str], n: int = 3) -> str:
    shown = ", ".join(keys[:n])
    return f"{shown} (+{len(keys) - n} more)" if len(keys) > n else shown
