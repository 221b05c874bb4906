"""Export to ONNX (encoder.onnx + dense.onnx), the ship gate with its manifest, and ORT parity.

`export(model, out, target="orin-dla-trt10")` writes a directory only when dense.onnx passes the
target's lint (else raises constraints.LintError carrying the findings). Submodules: graphs
(torch.onnx export, I/O names), gate (lint + manifest + atomic publish), manifest, staging,
parity (onnxruntime against torch eager).
"""

from __future__ import annotations

from tp_plugin._lazy import lazy_exports

_EXPORTS = {
    "export": "gate",
    "ExportResult": "gate",
    "DEFAULT_TARGET": "gate",
    "export_graphs": "graphs",
    "ExportFailure": "graphs",
    "OPSET": "graphs",
    "ENCODER_FILE": "graphs",
    "DENSE_FILE": "graphs",
    "read_manifest": "manifest",
    "load_manifest": "manifest",
    "ExportManifest": "manifest",
    "ManifestError": "manifest",
    "MANIFEST_NAME": "manifest",
    "DestinationError": "staging",
    "check_parity": "parity",
    "ParityReport": "parity",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
