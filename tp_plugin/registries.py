"""The component registries of the zoo, and nothing else: importing this module imports no torch and
no module that fills them.

Each registry names the package whose import registers its built-ins (`tp_plugin.models` for the
model components, `tp_plugin.data` for the datasets and the synthetic world's scene kinds) and imports it
itself on its first lookup or listing, so `MODELS.build(...)` works without a set-up call; `load_builtins()`
fills every registry at once. Neither imports torch: the built-in models, components and datasets are lazy entries
(tp_plugin.models.catalog, tp_plugin.data) whose first build imports their module (torch, for a model); they name
their configs, so listing them imports no config module (pydantic, numpy) either. The MODELS contract checks
are installed by tp_plugin.models.catalog (tp_plugin.models.protocol, imported when a check runs).
Third-party models come through the entry-point group `tp_plugin.models` and are imported only when built.
"""

from __future__ import annotations

from registry import Registry

MODEL_BUILTINS = ("tp_plugin.models",)
"""The package that registers the built-in models and their components (lazily: it imports no torch)."""
DATASET_BUILTINS = ("tp_plugin.data",)
"""The package that registers the built-in datasets (torch-free)."""

MODELS = Registry("model", entry_point_group="tp_plugin.models", builtins=MODEL_BUILTINS)
ENCODERS = Registry("encoder", builtins=MODEL_BUILTINS)  # pillarization + pillar feature encoder: points -> BEV
BACKBONES = Registry("backbone", builtins=MODEL_BUILTINS)  # BEV pseudo-image -> feature map
MEMORY = Registry("memory", builtins=MODEL_BUILTINS)  # recurrent units over the feature map
MOTION = Registry("motion", builtins=MODEL_BUILTINS)  # ego-motion compensation of the hidden state
HEADS = Registry("head", builtins=MODEL_BUILTINS)  # feature map -> head maps
DATASETS = Registry("dataset", builtins=DATASET_BUILTINS)  # data sources: synthetic world, ZOD, recorded drives
SCENES = Registry("scene", entry_point_group="tp_plugin.scenes",
                  builtins=DATASET_BUILTINS)  # scene kinds of the synthetic world: corridor, junction, ...

REGISTRIES = (MODELS, ENCODERS, BACKBONES, MEMORY, MOTION, HEADS, DATASETS, SCENES)


def load_builtins() -> None:
    """Fill every registry now (idempotent). Optional: each registry fills itself on first use."""
    for reg in REGISTRIES:
        reg.load_builtins()
