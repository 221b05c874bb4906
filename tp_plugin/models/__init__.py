"""The model zoo: pillars, encoder, backbone, memory, motion, head, and the detectors built from them.

Importing this package registers every built-in component and model (tp_plugin.registries, whose
registries import it on their first lookup): ENCODERS dynamic_pillars, BACKBONES
pointpillars_backbone, HEADS anchor_free_head, MEMORY, MOTION and the MODELS in
tp_plugin.models.detectors. First it installs the MODELS contract checks (tp_plugin.models.protocol),
so every model, built-in or plugin, is checked from its registration on.
"""

from tp_plugin.registries import MODELS

from .protocol import check_detector, check_detector_entry

MODELS.set_checks(check_entry=check_detector_entry, check_built=check_detector)

from . import backbone, detectors, encoder, head, memory, motion  # noqa: E402, F401  (registration side effects)
from .head import HeadOutput  # noqa: E402

__all__ = ["HeadOutput"]
