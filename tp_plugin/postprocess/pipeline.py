"""Head maps -> final boxes: decode with per-class score thresholds, then class-wise rotated NMS."""

from __future__ import annotations

from typing import Any

from pydantic import Field, field_validator

from registry import ConfigModel
from tp_plugin.data.types import CLASS_NAMES, BevGrid, Boxes
from tp_plugin.postprocess.decode import decode_head_maps, score_thresholds
from tp_plugin.postprocess.nms import nms_boxes


class PostprocessConfig(ConfigModel):
    """Settings of the box post-processing (paper, section 3.4: score filtering, then NMS)."""

    score_threshold: float | tuple[float, ...] = Field(
        0.3, description=f"minimum class probability, one value or one per class ({', '.join(CLASS_NAMES)})")
    iou_threshold: float = Field(0.2, ge=0.0, le=1.0, description="NMS suppresses BEV IoU strictly above this")
    max_candidates: int | None = Field(4096, ge=1, description="highest-scoring cells kept per frame before NMS")
    top_k: int | None = Field(500, ge=1, description="boxes kept per frame after NMS, over all classes")

    @field_validator("score_threshold")
    @classmethod
    def _check_thresholds(cls, value: float | tuple[float, ...]) -> float | tuple[float, ...]:
        score_thresholds(value)  # raises a ValueError naming the problem
        return value


def postprocess(cls_logits: Any, box: Any, grid: BevGrid,
                config: PostprocessConfig | None = None) -> list[Boxes]:
    """Final scored boxes per batch item, sorted by descending score.

    grid is the head-output grid (pillar grid downsampled by the backbone stride).
    """
    cfg = config or PostprocessConfig()
    decoded = decode_head_maps(cls_logits, box, grid, cfg.score_threshold, cfg.max_candidates)
    # Candidates are already capped per frame, so NMS needs no separate per-class cap.
    return [nms_boxes(b, cfg.iou_threshold, top_k=cfg.top_k, pre_top_k=None) for b in decoded]
