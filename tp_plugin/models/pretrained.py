"""Named, shipped pretrained weights, like torchvision's weights enums, and the one-call `build_model`.

    from tp_plugin.models.pretrained import build_model, list_weights

    [w.name for w in list_weights("timepillars")]      # what `tp weights --model timepillars` lists
    model = build_model("timepillars", weights="timepillars-lite-120m-skip-synth-v3")  # eval mode

Every load checks the file's sha256 against the index first, then loads strictly (load_weights).
The index itself (reading, validation, listing, fit checks) is torch-free and lives in
`tp_plugin.pretrained_index`, re-exported here; its folder is `tp_plugin.pretrained_index.DEFAULT_DIR`.
"""

from __future__ import annotations

import os

from torch import nn

from tp_plugin.pretrained_index import (
    INDEX_NAME,
    PretrainedError,
    PretrainedWeights,
    check_fits,
    entry_for_file,
    get_weights,
    index_path,
    list_weights,
    read_index,
    write_index,
)

__all__ = [
    "INDEX_NAME",
    "PretrainedError",
    "PretrainedWeights",
    "build_entry",
    "build_model",
    "check_fits",
    "entry_for_file",
    "get_weights",
    "index_path",
    "list_weights",
    "read_index",
    "write_index",
]


def build_entry(entry: PretrainedWeights) -> nn.Module:
    """The entry's model from `MODELS.preset_config(model, preset)`, weights loaded strictly after verify()."""
    from registry import RegistryError
    from tp_plugin.models.weights import CheckpointError, load_weights
    from tp_plugin.registries import MODELS, load_builtins

    path = entry.verify()
    load_builtins()
    try:
        model = MODELS.build(MODELS.preset_config(entry.model, entry.preset))
    except RegistryError as exc:
        raise PretrainedError(f"weights {entry.name!r} are for {entry.describe()}, which cannot be built "
                              f"here: {exc}") from None
    try:
        load_weights(model, path)
    except CheckpointError as exc:
        raise PretrainedError(f"weights {entry.name!r}: {exc}") from None
    return model.eval()


def build_model(model: str, preset: str | None = None, weights: str | None = None, *,
                directory: str | os.PathLike[str] | None = None) -> nn.Module:
    """Model `model` in eval mode: untrained from `preset` (or its defaults), or with shipped `weights`.

    With `weights`, the entry must fit `model` (and `preset` when given; None takes the entry's);
    PretrainedError names the weights that fit otherwise.
    """
    if weights is not None:
        return build_entry(check_fits(weights, model, preset, directory=directory))
    from tp_plugin.registries import MODELS, load_builtins

    load_builtins()
    cfg = MODELS.preset_config(model, preset) if preset is not None else MODELS.default_config(model)
    return MODELS.build(cfg).eval()
