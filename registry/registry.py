"""A registry of named, config-validated builders, with lazy entry-point plugins."""

from __future__ import annotations

import builtins
import contextlib
import copy
import fnmatch
import importlib
import inspect
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from .errors import (
    ConfigError,
    ContractError,
    DuplicateEntryError,
    PluginLoadError,
    RegistryError,
    UnknownEntryError,
    suggest,
)
from .plugins import PluginIndex, PluginInfo

if TYPE_CHECKING:
    from .config import ConfigModel

# registry.config (pydantic) is imported by the methods that need a config model, not by this module:
# listing names, summaries and preset names (`Registry.list`, `Registry.listing`) imports no pydantic.


@dataclass
class Entry:
    """A registered builder: `builder(config_instance) -> object`, its config model and metadata."""

    name: str
    builder: Callable[[Any], Any]
    config: type[ConfigModel]
    summary: str = ""
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)
    source: str | None = None  # distribution name; resolved lazily for built-ins
    version: str | None = None

    def __post_init__(self) -> None:
        from .config import ConfigModel

        if not (isinstance(self.config, type) and issubclass(self.config, ConfigModel)):
            raise RegistryError(f"entry {self.name!r}: config must be a ConfigModel subclass, got {self.config!r}")
        if not self.summary:
            doc = inspect.getdoc(self.builder) or ""
            self.summary = doc.splitlines()[0] if doc else ""

    @property
    def origin(self) -> str:
        """module:qualname of the builder, to name it in errors."""
        return f"{self.builder.__module__}:{getattr(self.builder, '__qualname__', self.builder)}"

    @classmethod
    def from_builder(cls, name: str, builder: Callable[..., Any], **meta: Any) -> Entry:
        """An entry whose config model is the annotation of the builder's first parameter."""
        from .config import ConfigModel

        params = list(inspect.signature(builder).parameters.values())
        hints = typing.get_type_hints(builder) if params else {}
        config = hints.get(params[0].name) if params else None
        if not (isinstance(config, type) and issubclass(config, ConfigModel)):
            raise RegistryError(
                f"builder {name!r} must take one parameter annotated with a ConfigModel subclass"
            )
        return cls(name=name, builder=builder, config=config, **meta)


class LazyBuilder:
    """A builder named by "module:qualname", imported on its first call (a built-in's torch module).

    It answers to the builder's `__module__` and `__qualname__`, so an entry that holds it names the
    same origin and source as the real builder; when the module is imported it registers the real
    builder, which takes the entry's place (`Registry.add`).
    """

    def __init__(self, target: str, doc: str = "") -> None:
        module, _, qualname = target.partition(":")
        if not module or not qualname:
            raise RegistryError(f"a lazy builder needs 'module:qualname', got {target!r}")
        self.target = target
        self.__module__ = module
        self.__qualname__ = qualname
        self.__name__ = qualname.rsplit(".", 1)[-1]
        self.__doc__ = doc

    def resolve(self) -> Callable[..., Any]:
        """The real builder (imports its module); a RegistryError naming it if it cannot be imported."""
        return typing.cast(Callable[..., Any], import_target(self.target, "the builder"))

    def __call__(self, cfg: Any) -> Any:
        return self.resolve()(cfg)

    def __repr__(self) -> str:
        return f"LazyBuilder({self.target!r})"


def import_target(target: str, what: str) -> Any:
    """The object "module:qualname" names (imports the module); a RegistryError naming `what` and the target."""
    module, _, qualname = target.partition(":")
    try:
        if not module or not qualname:
            raise ImportError(f"{target!r} is not 'module:qualname'")
        obj: Any = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise RegistryError(f"{what} {target!r} cannot be loaded: {type(exc).__name__}: {exc}") from exc
    return obj


def _stands_for(lazy: Entry, real: Entry) -> bool:
    """Whether the lazy entry `lazy` is a placeholder of `real`: the same builder origin and config."""
    return isinstance(lazy.builder, LazyBuilder) and lazy.origin == real.origin and lazy.config is real.config


def _qualified(obj: Any) -> str:
    """"module:qualname" of a class or function."""
    return f"{obj.__module__}:{obj.__qualname__}"


@dataclass
class _Pending:
    """A lazy entry registered with its config named, not imported (`Registry.register_lazy(config="m:Class")`).

    Listing reads these fields; the first `Registry.get` imports the config (and the presets, when named)
    and turns the record into an `Entry` whose builder is still `builder` (the `LazyBuilder`).
    """

    name: str
    builder: LazyBuilder
    config: str
    summary: str
    presets: Mapping[str, Mapping[str, Any]] | str | None
    preset_names: tuple[str, ...]

    def config_matches(self, config: Any) -> bool:
        """Whether `config` is the class this record names (by name; else by importing the named one)."""
        if _qualified(config) == self.config:
            return True
        try:
            return bool(import_target(self.config, "the config") is config)
        except RegistryError:
            return False


@dataclass(frozen=True)
class Listed:
    """What `tp list` shows of an entry, read without importing its config, builder or presets."""

    name: str
    summary: str
    presets: list[str]
    origin: str
    source: str | None = None
    version: str | None = None


class Registry:
    """Named entries of one kind (models, backbones, ...). Nothing is imported from config strings.

    `builtins` names the modules whose import registers the built-in entries; the registry imports
    them itself, once, on its first lookup or listing (`load_builtins`), so no caller has to.
    """

    def __init__(self, kind: str, entry_point_group: str | None = None, *, builtins: Sequence[str] = (),
                 check_entry: Callable[[Entry], None] | None = None,
                 check_built: Callable[[Any, str], None] | None = None) -> None:
        """`check_entry(entry)` runs when an entry is added or a plugin is loaded, `check_built(obj, name)` on
        every built object; either raises (any exception, its message naming what is missing) to refuse."""
        self.kind = kind
        self._entries: dict[str, Entry] = {}
        self._pending: dict[str, _Pending] = {}  # lazy entries whose config is not imported yet (never in _entries)
        self._plugins = PluginIndex(entry_point_group) if entry_point_group else None
        self._check_entry = check_entry
        self._check_built = check_built
        self._builtins = tuple(builtins)
        self._builtins_state = "pending" if self._builtins else "loaded"  # pending -> loading -> loaded

    def load_builtins(self) -> None:
        """Import the `builtins` modules once (idempotent; a lookup made while they import does not recurse).

        A module that fails to import is a RegistryError naming it, and the next lookup tries again.
        """
        if self._builtins_state != "pending":
            return
        self._builtins_state = "loading"
        for module in self._builtins:
            try:
                importlib.import_module(module)
            except RegistryError:  # e.g. a clash raised while registering: already in the project's words
                self._builtins_state = "pending"
                raise
            except Exception as exc:
                self._builtins_state = "pending"
                raise RegistryError(f"the built-in {self.kind} entries cannot be loaded: importing "
                                    f"{module!r} failed: {type(exc).__name__}: {exc}") from exc
            except BaseException:  # KeyboardInterrupt: unchanged, and the next lookup tries again
                self._builtins_state = "pending"
                raise
        self._builtins_state = "loaded"

    def set_checks(self, check_entry: Callable[[Entry], None] | None = None,
                   check_built: Callable[[Any, str], None] | None = None) -> None:
        """Install the contract checks (see __init__) from the module that defines the contract.

        The entry check also runs on the entries already added, so none escapes it (and on a lazy entry
        registered with a named config when its config is imported, at its first `get`).
        """
        if check_entry is not None:
            self._check_entry = check_entry
            for entry in list(self._entries.values()):
                self._run_entry_check(entry)
        if check_built is not None:
            self._check_built = check_built

    # -- registration -------------------------------------------------------------------------
    def register(
        self,
        name: str,
        *,
        config: type[ConfigModel],
        summary: str = "",
        presets: Mapping[str, Mapping[str, Any]] | None = None,
        override: bool = False,
    ) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        """Decorator: register `builder(config) -> object` under `name`."""

        def decorator(builder: Callable[..., Any]) -> Callable[..., Any]:
            entry = Entry(name, builder, config, summary, {k: dict(v) for k, v in (presets or {}).items()})
            self.add(entry, override=override)
            return builder

        return decorator

    def register_lazy(
        self,
        name: str,
        target: str,
        *,
        config: type[ConfigModel] | str,
        summary: str = "",
        presets: Mapping[str, Mapping[str, Any]] | str | None = None,
        preset_names: Sequence[str] | None = None,
    ) -> None:
        """Register the builder "module:qualname" without importing it (`LazyBuilder`): listing, showing
        and validating need only `config`; the first build imports the module, whose registration of
        the real builder (same origin and config) replaces this entry.

        `config` may be named, "module:qualname", and `presets` too (a mapping of that module, say):
        then nothing is imported until the entry's first `get` (showing, validating, building), so
        listing needs neither the config module nor pydantic. Named presets need `preset_names`, the
        names `tp list` shows; the first `get` checks them against the imported mapping.
        """
        if not isinstance(config, str):
            if isinstance(presets, str):
                presets = typing.cast(Mapping[str, Mapping[str, Any]], import_target(presets, "the presets"))
            self.add(Entry(name, LazyBuilder(target), config, summary,
                           {k: dict(v) for k, v in (presets or {}).items()}))
            return
        if isinstance(presets, str) and preset_names is None:
            raise RegistryError(f"{self.kind} {name!r}: presets named by {presets!r} need preset_names to be listed")
        names = tuple(sorted(preset_names if preset_names is not None else (presets or {})))
        if not isinstance(presets, str) and presets is not None and names != tuple(sorted(presets)):
            raise RegistryError(f"{self.kind} {name!r}: preset_names {list(names)} are not the presets' names "
                                f"{sorted(presets)}")
        pending = _Pending(name, LazyBuilder(target), config, summary, presets, names)
        old = self._entries.get(name)
        if old is not None:  # registered already (the real builder, say): the same builder and config is a no-op
            if old.origin == target and pending.config_matches(old.config):
                return
            raise DuplicateEntryError(f"{self.kind} {name!r} is already registered by {old.origin}; "
                                      f"{target} cannot take the name")
        other = self._pending.get(name)
        if other is not None:
            if other.builder.target == target and other.config == config:
                return
            raise DuplicateEntryError(f"{self.kind} {name!r} is already registered by {other.builder.target}; "
                                      f"{target} cannot take the name")
        self._pending[name] = pending

    def _materialize(self, name: str) -> Entry:
        """The entry of the lazy record `name`: imports its config (and named presets), checks the entry."""
        pending = self._pending[name]
        config = import_target(pending.config, f"the config of {self.kind} {name!r}")
        presets = pending.presets
        if isinstance(presets, str):
            presets = typing.cast(Mapping[str, Mapping[str, Any]],
                                  import_target(presets, f"the presets of {self.kind} {name!r}"))
        if name not in self._pending:  # importing the config registered the real builder, which took its place
            return self._entries[name]
        if tuple(sorted(presets or {})) != pending.preset_names:
            raise RegistryError(f"{self.kind} {name!r}: the presets are {sorted(presets or {})}, but it was "
                                f"registered (and is listed) with {list(pending.preset_names)}")
        entry = Entry(name, pending.builder, config, pending.summary, {k: dict(v) for k, v in (presets or {}).items()})
        self._run_entry_check(entry)
        del self._pending[name]
        self._entries[name] = entry
        return entry

    def add(self, entry: Entry, override: bool = False) -> None:
        """Add an entry. The same builder and config again is a no-op; another object needs override.

        A real builder replaces the lazy entry that stands for it (`register_lazy`), and a lazy entry
        for a builder already registered is a no-op.
        """
        pending = self._pending.get(entry.name)
        if pending is not None and not override:
            if entry.origin != pending.builder.target or not pending.config_matches(entry.config):
                raise DuplicateEntryError(
                    f"{self.kind} {entry.name!r} is already registered by {pending.builder.target}; "
                    f"{entry.origin} cannot take the name (pass override=True to replace it)"
                )
            if isinstance(entry.builder, LazyBuilder):  # another lazy entry for it: the first one stays
                return
        old = self._entries.get(entry.name)
        if old is not None and not override:
            if old.builder is entry.builder and old.config is entry.config:
                return
            if _stands_for(entry, old):
                return
            if not _stands_for(old, entry):
                raise DuplicateEntryError(
                    f"{self.kind} {entry.name!r} is already registered by {old.origin}; "
                    f"{entry.origin} cannot take the name (pass override=True to replace it)"
                )
        self._run_entry_check(entry)
        self._pending.pop(entry.name, None)
        self._entries[entry.name] = entry

    def _run_entry_check(self, entry: Entry) -> None:
        if self._check_entry is None:
            return
        try:
            self._check_entry(entry)
        except RegistryError:
            raise
        except Exception as exc:  # the contract's own message names the missing member
            raise ContractError(f"{self.kind} {entry.name!r} ({entry.origin}) is refused: {exc}") from None

    # -- lookup -------------------------------------------------------------------------------
    def list(self, pattern: str | None = None) -> list[str]:
        """Sorted names (built-ins and plugins, plugins not imported), filtered by an fnmatch pattern."""
        self.load_builtins()
        names = set(self._entries) | set(self._pending)
        if self._plugins is not None:
            names |= set(self._plugins.names())
        ordered = sorted(names)
        return [n for n in ordered if fnmatch.fnmatchcase(n, pattern)] if pattern else ordered

    def is_builtin(self, name: str) -> bool:
        """Whether `name` is registered in-process (a built-in), not offered by an entry-point plugin."""
        self.load_builtins()
        return name in self._entries or name in self._pending

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self.list()

    def get(self, name: str, path: str = "") -> Entry:
        """The entry called `name`, loading its plugin on first use.

        A built-in always wins: a plugin that offers a built-in's name is refused (never imported)
        and reported by `plugins()`, so a third-party package can never break a built-in.
        """
        self.load_builtins()
        if name in self._entries:
            return self._entries[name]
        if name in self._pending:
            return self._materialize(name)
        if self._plugins is not None and self._plugins.info(name) is not None:
            return self._plugins.load(name, self._entry_from_plugin)
        raise UnknownEntryError(self.kind, name, self.list(), path)

    def _entry_from_plugin(self, info: PluginInfo, obj: Any) -> Entry:
        if isinstance(obj, Entry):
            entry = copy.copy(obj)
            entry.name = info.name
        elif callable(obj):
            entry = Entry.from_builder(info.name, obj)
        else:
            raise PluginLoadError(info.name, info.distribution, info.value,
                                  TypeError(f"entry point must name an Entry or a builder, got {type(obj).__name__}"))
        entry.source, entry.version = info.distribution, info.version
        if self._check_entry is not None:
            self._check_entry(entry)  # an exception here is reported as the plugin's load error
        return entry

    def plugins(self) -> builtins.list[PluginInfo]:  # `list` in this class body is the method above
        """What the entry-point group offers, with load errors and clashes, without importing anything new."""
        if self._plugins is None:
            return []
        self.load_builtins()  # a clash with a built-in is only seen once the built-ins are in
        infos = self._plugins.infos()
        for info in infos:
            if self.is_builtin(info.name) and info.error is None:
                info.error = (f"refused: the name clashes with the built-in {self.kind} {info.name!r} "
                              f"({self._origin(info.name)}), which is used instead; rename the entry point")
        return infos

    def _origin(self, name: str) -> str:
        """module:qualname of a built-in's builder (a lazy one's target: nothing is imported)."""
        pending = self._pending.get(name)
        return pending.builder.target if pending is not None else self._entries[name].origin

    def listing(self, name: str) -> Listed:
        """Summary, preset names, origin, source and version of entry `name`, as `tp list` shows them.

        A lazy entry registered with a named config is read from its registration (nothing imported);
        any other entry is looked up with `get` (a plugin is loaded).
        """
        self.load_builtins()
        pending = self._pending.get(name)
        if pending is not None:
            return Listed(name, pending.summary, list(pending.preset_names), pending.builder.target)
        entry = self.get(name)
        return Listed(name, entry.summary, sorted(entry.presets), entry.origin, entry.source, entry.version)

    def refresh(self) -> None:
        """Forget the cached entry points (tests install plugins at run time)."""
        if self._plugins is not None:
            self._plugins.refresh()

    def describe(self, name: str) -> dict[str, Any]:
        """Summary, source distribution and version, presets and the config's JSON schema."""
        entry = self.get(name)
        source, version = entry.source, entry.version
        if source is None:
            from .plugins import distribution_of

            source, version = distribution_of(entry.builder.__module__)
        return {
            "name": entry.name,
            "kind": self.kind,
            "summary": entry.summary,
            "source": source,
            "version": version,
            "builder": entry.origin,
            "presets": sorted(entry.presets),
            "schema": entry.config.model_json_schema(),
        }

    # -- configs and building -----------------------------------------------------------------
    def validate(self, cfg: Mapping[str, Any] | ConfigModel, path: str | None = None) -> ConfigModel:
        """Validate a config dict naming its entry with `type`; the caller's dict is never mutated."""
        from .config import ConfigModel, validate_entry_config

        path = self.kind if path is None else path
        if isinstance(cfg, ConfigModel):
            if cfg.type_name is None or cfg.type_name not in self.list():
                raise ConfigError([(path, f"config object is not a validated {self.kind} config")])
            return cfg
        if not isinstance(cfg, Mapping):
            raise ConfigError([(path, f"expected a mapping with a 'type' key, got {type(cfg).__name__}")])
        data = dict(cfg)
        if "type" in data and not isinstance(data["type"], str):
            got = type(data["type"]).__name__
            what = f"{_article(self.kind)} {self.kind}"
            raise ConfigError([(f"{path}.type", f"must be a string naming {what}, got {got}")])
        type_name = data.pop("type", None)
        if type_name is None:
            typo = next((k for k in data if isinstance(k, str) and suggest(k, ["type"])), None)
            hint = f" (found {typo!r}: a typo of 'type'?)" if typo else ""
            raise ConfigError([(path, f"missing the 'type' key naming {_article(self.kind)} {self.kind}{hint}")])
        entry = self.get(type_name, path=f"{path}.type")
        return validate_entry_config(entry.config, copy.deepcopy(data), path, type_name)

    def build(self, cfg: Mapping[str, Any] | ConfigModel) -> Any:
        """Validate, then build. The object gets `.config`, the full config with defaults filled in.

        A ValueError the builder raises becomes a ConfigError naming the entry.
        """
        from .config import to_dict

        validated = self.validate(cfg)
        type_name = validated.type_name
        assert type_name is not None  # for mypy: validate() returns configs tagged with their entry
        try:
            obj = self.get(type_name).builder(validated)
        except RegistryError:
            raise
        except ValueError as exc:  # a constructor refusing a value the config model let through
            raise ConfigError([(self.kind, f"{type_name} cannot be built: {exc}")]) from exc
        if self._check_built is not None:
            try:
                self._check_built(obj, type_name)
            except Exception as exc:  # the contract's own message names the missing member
                raise ContractError(f"{self.kind} {type_name!r} is refused: {exc}") from None
        with contextlib.suppress(AttributeError):  # objects that refuse attributes keep no config
            obj.config = to_dict(validated)
        return obj

    def default_config(self, name: str) -> dict[str, Any]:
        """The full default config of an entry as a plain dict."""
        from .config import to_dict

        return to_dict(self.validate({"type": name}))

    def preset_config(self, name: str, preset: str) -> dict[str, Any]:
        """The full config of a named preset: its overrides on top of the defaults, validated."""
        from .config import deep_merge, to_dict

        entry = self.get(name)
        if preset not in entry.presets:
            raise UnknownEntryError(name, preset, entry.presets, what="preset")
        merged = deep_merge(self.default_config(name), entry.presets[preset])
        return to_dict(self.validate(merged))

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {len(self._entries) + len(self._pending)} built-in entries)"


def _article(word: str) -> str:
    """'an' before a vowel, else 'a'."""
    return "an" if word[:1].lower() in "aeiou" else "a"
