"""The model zoo: pillars, encoder, backbone, memory, motion, head, and the detectors built from them.

Importing this package registers every built-in component and model (tp_plugin.registries, whose
registries import it on their first lookup): ENCODERS dynamic_pillars, BACKBONES
pointpillars_backbone, HEADS anchor_free_head, MEMORY, MOTION and the MODELS in
tp_plugin.models.detectors. It imports no torch, and no config module: the entries are lazy
(tp_plugin.models.catalog) and name their torch-free configs and presets in the `*_config` modules, so
listing them imports neither pydantic nor numpy; an entry's first lookup (showing, validating it) imports
its config module, its first build its torch module. The catalog installs the MODELS contract checks
(tp_plugin.models.protocol) first, so every model, built-in or plugin, is checked from its registration on.
"""

from tp_plugin._lazy import lazy_exports

from . import catalog  # noqa: F401  (registration side effects)

__getattr__, __all__ = lazy_exports(__name__, {"HeadOutput": "head"})
