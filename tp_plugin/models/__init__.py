"""The model zoo: pillars, encoder, backbone, memory, motion, head, and the detectors built from them.

Importing this package registers every built-in component and model (tp_plugin.registries):
ENCODERS dynamic_pillars, BACKBONES pointpillars_backbone, HEADS anchor_free_head, and the
MODELS in tp_plugin.models.detectors.
"""

from . import backbone, detectors, encoder, head, memory, motion  # noqa: F401  (registration side effects)
from .head import HeadOutput

__all__ = ["HeadOutput"]
