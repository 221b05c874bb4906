"""The component registries of the zoo. Torch-free: importing this registers nothing.

Built-ins register themselves when their module is imported (tp_plugin.models, tp_plugin.data);
`load_builtins()` imports those modules explicitly. Third-party models come through the
entry-point group `tp_plugin.models` and are imported only when built.
"""

from __future__ import annotations

import typing
from typing import Any

from registry import Entry, Registry


def _check_model_entry(entry: Entry) -> None:
    """Registration-time contract check on the class a model builder says it returns (if it says)."""
    try:
        returned = typing.get_type_hints(entry.builder).get("return")
    except Exception:  # unresolvable annotations: the built object is checked instead
        return
    if isinstance(returned, type):
        from tp_plugin.models.protocol import check_detector_class

        check_detector_class(returned, entry.name)


def _check_model(obj: Any, name: str) -> None:
    """Build-time contract check: every built model implements tp_plugin.models.protocol.Detector."""
    from tp_plugin.models.protocol import check_detector

    check_detector(obj, name)


MODELS = Registry("model", entry_point_group="tp_plugin.models", check_entry=_check_model_entry,
                  check_built=_check_model)
ENCODERS = Registry("encoder")  # pillarization + pillar feature encoder: points -> BEV pseudo-image
BACKBONES = Registry("backbone")  # BEV pseudo-image -> feature map
MEMORY = Registry("memory")  # recurrent units over the feature map
MOTION = Registry("motion")  # ego-motion compensation of the hidden state
HEADS = Registry("head")  # feature map -> head maps
DATASETS = Registry("dataset")  # data sources: synthetic world, ZOD, recorded drives

_LOADED = False


def load_builtins() -> None:
    """Import the modules that register the built-in components (idempotent)."""
    global _LOADED
    if _LOADED:
        return
    import tp_plugin.data
    import tp_plugin.models  # noqa: F401  (encoders, backbones, memory, motion, heads, models)

    _LOADED = True
