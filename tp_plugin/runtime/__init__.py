"""Streaming inference of an exported model on onnxruntime: `StreamingDetector(DIR).step(scan) -> Boxes`.

Submodules: detector (StreamingDetector, StepInfo), breaks (BreakPolicy, sequence_break),
session (GraphSession: one graph on onnxruntime), egomotion (the ego map fed to dense.onnx).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "StreamingDetector": "detector",
    "StepInfo": "detector",
    "BreakPolicy": "breaks",
    "sequence_break": "breaks",
    "GraphSession": "session",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
