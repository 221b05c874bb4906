"""One exception hierarchy for everything the registry can refuse."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class RegistryError(Exception):
    """Base class of every registry error."""


class UnknownEntryError(RegistryError, LookupError):
    """A `type` (or name) that no entry of the registry has."""

    def __init__(
        self, registry: str, name: str, available: Iterable[str], path: str = "", what: str = "type"
    ) -> None:
        self.registry, self.name, self.available = registry, name, sorted(available)
        close = difflib.get_close_matches(name, self.available, n=3, cutoff=0.5)
        where = f"{path}: " if path else ""
        hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else "."
        names = ", ".join(self.available) or "(none)"
        super().__init__(f"{where}unknown {registry} {what} {name!r}{hint} Available: {names}")


class DuplicateEntryError(RegistryError):
    """A second, different object registered under a name that is taken."""


class ConfigError(RegistryError, ValueError):
    """A config that does not validate. `issues` holds (path, message) pairs, all of them."""

    def __init__(self, issues: list[tuple[str, str]]) -> None:
        self.issues = issues
        text = "; ".join(f"{path}: {msg}" if path else msg for path, msg in issues)
        super().__init__(f"invalid config: {text}")


class ContractError(RegistryError, TypeError):
    """An entry or a built object that lacks what its registry's contract requires (the message names it)."""


class PluginLoadError(RegistryError):
    """An entry-point plugin that could not be imported or does not name an entry."""

    def __init__(self, name: str, distribution: str, value: str, cause: BaseException) -> None:
        self.name, self.distribution, self.value, self.cause = name, distribution, value, cause
        super().__init__(
            f"plugin {name!r} from distribution {distribution!r} ({value}) failed to load: "
            f"{type(cause).__name__}: {cause}"
        )


def suggest(word: str, options: Iterable[str]) -> str:
    """' (did you mean 'x'?)' for the closest option, or an empty string."""
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def first_error(exc: BaseException) -> str:
    """A one-line message for any error: pydantic's validation errors (many lines) give their first issue."""
    errors = getattr(exc, "errors", None)
    if callable(errors):
        try:
            first = errors()[0]
            where = ".".join(str(p) for p in first.get("loc", ()))
            msg = str(first["msg"]).removeprefix("Value error, ")
            return f"{where}: {msg}" if where else msg
        except (KeyError, IndexError, TypeError):  # fall back to the text
            pass
    return " ".join(str(exc).split())
