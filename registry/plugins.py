"""Entry-point discovery: lazy, cached, refreshable; a broken plugin never breaks listing.

importlib.metadata (some 20-30 ms of imports: email, zipfile, ...) is imported by the first scan, not
with this module: a registry that is only looked up and built never pays for it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import importlib.metadata as md

from .errors import PluginLoadError, RegistryError


@dataclass
class PluginInfo:
    """One entry point of the group, as listed (loaded only on demand)."""

    name: str
    value: str
    distribution: str
    version: str
    loaded: bool = False
    error: str | None = None


class PluginIndex:
    """The entry points of one group, read on first use and cached until `refresh()`."""

    def __init__(self, group: str) -> None:
        self.group = group
        self._points: dict[str, md.EntryPoint] | None = None
        self._infos: dict[str, PluginInfo] = {}
        self._loaded: dict[str, Any] = {}

    def _scan(self) -> dict[str, md.EntryPoint]:
        if self._points is None:
            import importlib.metadata as md

            self._points, self._infos = {}, {}
            for ep in md.entry_points(group=self.group):
                dist = ep.dist
                info = PluginInfo(ep.name, ep.value, dist.name if dist else "?", dist.version if dist else "?")
                if ep.name in self._points:  # two distributions offer one name
                    other = self._infos[ep.name]
                    other.error = f"name offered twice: by {other.distribution!r} and by {info.distribution!r}"
                    continue
                self._points[ep.name] = ep
                self._infos[ep.name] = info
        return self._points

    def names(self) -> list[str]:
        return sorted(self._scan())

    def infos(self) -> list[PluginInfo]:
        self._scan()
        return [self._infos[n] for n in sorted(self._infos)]

    def info(self, name: str) -> PluginInfo | None:
        self._scan()
        return self._infos.get(name)

    def load(self, name: str, make_entry: Callable[[PluginInfo, Any], Any]) -> Any:
        """Import the plugin's object and turn it into an entry; failures name plugin and distribution."""
        if name in self._loaded:
            return self._loaded[name]
        ep = self._scan()[name]
        info = self._infos[name]
        if info.error is not None:
            raise RegistryError(f"plugin {name!r}: {info.error}")
        try:
            obj = ep.load()
            entry = make_entry(info, obj)
        except PluginLoadError as exc:
            info.error = str(exc.cause)
            raise
        except Exception as exc:  # any import-time failure of third-party code
            info.error = f"{type(exc).__name__}: {exc}"
            raise PluginLoadError(name, info.distribution, info.value, exc) from exc
        info.loaded = True
        self._loaded[name] = entry
        return entry

    def refresh(self) -> None:
        self._points = None
        self._infos = {}
        self._loaded = {}


def distribution_of(module: str) -> tuple[str | None, str | None]:
    """(distribution, version) that ships the top-level package of `module`, if installed."""
    import importlib.metadata as md

    top = module.split(".")[0]
    try:
        dists = md.packages_distributions().get(top, [])
    except Exception:  # broken metadata of unrelated packages
        dists = []
    if not dists:
        return None, None
    try:
        return dists[0], md.version(dists[0])
    except md.PackageNotFoundError:
        return dists[0], None
