"""Run a detector over annotated frames and collect ground truth and predictions for evaluate().

Any model of the detector contract (tp_plugin.models.protocol.Detector) works: its ``prepare``
gives the inputs and ``forward_train`` (under no_grad, in eval mode) the head maps, the keyframe's
last. A model with a hidden state (TimePillars) is streamed warm: each keyframe after all its
available past scans, up to ``past_scans`` (10 by default, as ZOD gives), from a reset. A model
with a window of clouds reads its own window; single-pass models their own scans.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import torch

from tp_plugin.data.types import Boxes, Frame
from tp_plugin.models.protocol import FrameBatch, SequenceBatch, missing_members
from tp_plugin.models.weights import CheckpointError, load_weights
from tp_plugin.postprocess.pipeline import PostprocessConfig, postprocess

__all__ = ["CheckpointError", "keyframe_heads", "load_checkpoint", "predict_frames", "supports_inference"]


DEFAULT_PAST_SCANS = 10
"""Past scans a recurrent model streams before each keyframe in evaluation (ZOD frames carry 10)."""


def supports_inference(model: Any) -> bool:
    """Whether predict_frames can drive this model: it implements the detector contract."""
    return not missing_members(model)


def load_checkpoint(model: torch.nn.Module, path: str | os.PathLike[str]) -> None:
    """Load a .safetensors weights file strictly (tp_plugin.models.weights.load_weights; CheckpointError)."""
    load_weights(model, path)


def predict_frames(
    model: Any,
    frames: Iterable[Frame],
    config: PostprocessConfig | None = None,
    batch_size: int = 1,
    device: str | torch.device = "cpu",
    progress: Callable[[int], None] | None = None,
    past_scans: int = DEFAULT_PAST_SCANS,
) -> tuple[dict[str, Boxes], dict[str, Boxes]]:
    """(ground truth, predictions), both {frame_id: Boxes}, in frame order.

    The model is switched to eval mode and moved to ``device``; NMS and decode run per frame.
    past_scans: how many past scans a hidden-state model streams before each keyframe.
    """
    if not supports_inference(model):
        raise TypeError(f"{type(model).__name__} lacks {', '.join(missing_members(model))}: not a tp-plugin detector")
    if past_scans < 0:
        raise ValueError(f"past_scans must be >= 0, got {past_scans}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    model.eval()
    model.to(device)
    gt: dict[str, Boxes] = {}
    pred: dict[str, Boxes] = {}
    batch: list[Frame] = []

    def flush() -> None:
        out = keyframe_heads(model, batch, device, past_scans)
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


def keyframe_heads(model: Any, frames: list[Frame], device: str | torch.device = "cpu",
                   past_scans: int = DEFAULT_PAST_SCANS) -> Any:
    """The HeadOutput of each frame's keyframe, batched (the model is used as it is: call eval() first).

    A hidden-state model runs the frames' newest `past_scans` past scans (as many as every frame of
    the batch has) from a reset, then the keyframe; other models read their own scans.
    """
    num_scans = 1 + past_scans if model.state_kind == "hidden" else None
    prepared = model.prepare(frames, num_scans=num_scans)
    dev = torch.device(device)
    if isinstance(prepared, FrameBatch):
        prepared = FrameBatch(prepared.points.to(dev), prepared.mask.to(dev))
    else:
        prepared = SequenceBatch(tuple(p.to(dev) for p in prepared.points), tuple(m.to(dev) for m in prepared.masks),
                                 prepared.transforms.to(dev))
    with torch.no_grad():
        return model.forward_train(prepared, grad_steps=1 if model.state_kind == "hidden" else None).heads[-1]


def _frame_key(frame: Frame, seen: Mapping[str, Boxes]) -> str:
    key = frame.frame_id or f"{len(seen):06d}"
    if key in seen:
        raise ValueError(f"frame id {key!r} appears twice")
    return key
