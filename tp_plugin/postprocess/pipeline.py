"""Head maps -> final boxes: decode with per-class score thresholds, then class-wise rotated NMS.

The default is the exact greedy NMS over every cell above the score floor. ``local_max_kernel``
(off by default) keeps a cell only where its class score peaks in the k x k cells around it,
before NMS. It is per class (a pedestrian next to a car is kept) but two objects of one class
whose peaks fall in neighbouring cells give one peak: the lesser object is lost even where NMS
would keep both, e.g. pedestrians in a group on a 0.8 m head grid. On the painted maps of
benchmarks/bench_postprocess.py it moved mAP by -0.09 (pedestrian crowds) to +0.11 (wide blobs,
whose off-peak duplicates NMS at IoU 0.2 keeps) and saved no time over the exact NMS, so
evaluation numbers stay comparable only with it off.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field, field_validator

from registry import ConfigModel
from tp_plugin.data.types import CLASS_NAMES, BevGrid, Boxes
from tp_plugin.postprocess.decode import check_local_max_kernel, decode_head_maps, score_thresholds
from tp_plugin.postprocess.nms import nms_boxes


class PostprocessConfig(ConfigModel):
    """Settings of the box post-processing (paper, section 3.4: score filtering, then NMS)."""

    score_threshold: float | tuple[float, ...] = Field(
        0.3, description=f"minimum class probability, one value or one per class ({', '.join(CLASS_NAMES)})")
    iou_threshold: float = Field(0.2, ge=0.0, le=1.0, description="NMS suppresses BEV IoU strictly above this")
    max_candidates: int | None = Field(4096, ge=1, description="highest-scoring cells kept per frame before NMS")
    top_k: int | None = Field(500, ge=1, description="boxes kept per frame after NMS, over all classes")
    local_max_kernel: int | None = Field(
        None, description="keep a cell only where its class score is the max of the k x k cells around it "
        "(odd k; 1 or None: every cell), before max_candidates and NMS")

    @field_validator("score_threshold")
    @classmethod
    def _check_thresholds(cls, value: float | tuple[float, ...]) -> float | tuple[float, ...]:
        score_thresholds(value)  # raises a ValueError naming the problem
        return value

    @field_validator("local_max_kernel")
    @classmethod
    def _check_kernel(cls, value: int | None) -> int | None:
        return check_local_max_kernel(value)


def postprocess(cls_logits: Any, box: Any, grid: BevGrid,
                config: PostprocessConfig | None = None) -> list[Boxes]:
    """Final scored boxes per batch item, sorted by descending score.

    grid is the head-output grid (pillar grid downsampled by the backbone stride).
    """
    cfg = config or PostprocessConfig()
    decoded = decode_head_maps(cls_logits, box, grid, cfg.score_threshold, cfg.max_candidates,
                               local_max_kernel=cfg.local_max_kernel)
    # Candidates are already capped per frame, so NMS needs no separate per-class cap.
    return [nms_boxes(b, cfg.iou_threshold, top_k=cfg.top_k, pre_top_k=None) for b in decoded]
