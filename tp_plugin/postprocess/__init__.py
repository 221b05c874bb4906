"""Box post-processing: decode head maps, exact rotated BEV IoU, class-wise rotated NMS.

Submodules: decode (head maps -> Boxes, needs torch), rotated_iou and nms (numpy only),
pipeline (decode + NMS with a PostprocessConfig). Names are imported lazily so that using the
numpy-only parts does not import torch.
"""

from __future__ import annotations

from tp_plugin._lazy import lazy_exports

_EXPORTS = {
    "decode_head_maps": "decode",
    "decode_head": "decode",
    "rotated_iou_matrix": "rotated_iou",
    "rotated_iou_pairs": "rotated_iou",
    "bev_boxes": "rotated_iou",
    "rotated_nms": "nms",
    "nms_boxes": "nms",
    "PostprocessConfig": "pipeline",
    "postprocess": "pipeline",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
