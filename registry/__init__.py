"""A generic, torch-free component registry validated by pydantic, with entry-point plugins.

The config names (`ConfigModel`, `Component`, `deep_merge`, `to_dict`) are imported from registry.config,
and with it pydantic, on first access: listing a registry's names and summaries imports no pydantic.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .errors import (
    ConfigError,
    ContractError,
    DuplicateEntryError,
    PluginLoadError,
    RegistryError,
    UnknownEntryError,
    first_error,
)
from .plugins import PluginInfo
from .registry import Entry, LazyBuilder, Listed, Registry

if TYPE_CHECKING:
    from .config import Component, ConfigModel, deep_merge, to_dict

_CONFIG_NAMES = ("Component", "ConfigModel", "deep_merge", "to_dict")

__all__ = [
    "Component",
    "ConfigError",
    "ConfigModel",
    "ContractError",
    "DuplicateEntryError",
    "Entry",
    "LazyBuilder",
    "Listed",
    "PluginInfo",
    "PluginLoadError",
    "Registry",
    "RegistryError",
    "UnknownEntryError",
    "deep_merge",
    "first_error",
    "to_dict",
]


def __getattr__(name: str) -> Any:
    """registry.config's names (pydantic), imported on first access (PEP 562)."""
    if name in _CONFIG_NAMES:
        from . import config

        value = getattr(config, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
