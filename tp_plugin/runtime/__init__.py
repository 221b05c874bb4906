"""Streaming inference of an exported model on onnxruntime: `StreamingDetector(DIR).step(scan) -> Boxes`.

Submodules: detector (StreamingDetector, StepInfo), breaks (BreakPolicy, sequence_break),
session (GraphSession: one graph on onnxruntime), egomotion (the motion input fed to dense.onnx: the
gate maps or the ego map), stream (`tp run` as a library: `run_stream(detector, items)` -> FrameResult
per scan with the support of its boxes, RunSummary).
"""

from __future__ import annotations

from tp_plugin._lazy import lazy_exports

_EXPORTS = {
    "StreamingDetector": "detector",
    "StepInfo": "detector",
    "BreakPolicy": "breaks",
    "sequence_break": "breaks",
    "GraphSession": "session",
    "StreamItem": "stream",
    "FrameResult": "stream",
    "RunSummary": "stream",
    "run_stream": "stream",
    "drive_items": "stream",
    "synthetic_items": "stream",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
