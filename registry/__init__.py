"""A generic, torch-free component registry validated by pydantic, with entry-point plugins."""

from .config import Component, ConfigModel, deep_merge, to_dict
from .errors import (
    ConfigError,
    ContractError,
    DuplicateEntryError,
    PluginLoadError,
    RegistryError,
    UnknownEntryError,
)
from .plugins import PluginInfo
from .registry import Entry, LazyBuilder, Registry

__all__ = [
    "Component",
    "ConfigError",
    "ConfigModel",
    "ContractError",
    "DuplicateEntryError",
    "Entry",
    "LazyBuilder",
    "PluginInfo",
    "PluginLoadError",
    "Registry",
    "RegistryError",
    "UnknownEntryError",
    "deep_merge",
    "to_dict",
]
