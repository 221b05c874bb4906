"""Streaming inference of an exported model on onnxruntime: `StreamingDetector(DIR).step(scan) -> Boxes`.

Submodules: detector (StreamingDetector, StepInfo), breaks (BreakPolicy, sequence_break),
session (GraphSession: one graph on onnxruntime), egomotion (the ego map fed to dense.onnx).
"""

from __future__ import annotations

from tp_plugin._lazy import lazy_exports

_EXPORTS = {
    "StreamingDetector": "detector",
    "StepInfo": "detector",
    "BreakPolicy": "breaks",
    "sequence_break": "breaks",
    "GraphSession": "session",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
