"""`tp list`: registered models (built-ins and plugins), or every component registry.

`--json` prints one list of rows for both forms, each row naming its registry (`"kind"`).
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("list", help="list registered models and components")
    p.add_argument("pattern", nargs="?", default=None, help="fnmatch pattern, e.g. 'time*'")
    p.add_argument("--all", action="store_true", help="every component registry, not only models")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


HEADINGS = {"memory": "memory", "motion": "motion"}
"""The heading of a registry kind in the text listing, where it is not the kind plus "s"."""


def heading(kind: str) -> str:
    """'backbones' for 'backbone', 'memory' for 'memory': the plural a reader expects."""
    return HEADINGS.get(kind, f"{kind}s")


def registries_listed(every: bool) -> list[Any]:
    """The registries `tp list` shows (models only, or every component registry) and `tp show` searches."""
    from tp_plugin import registries

    registries.load_builtins()
    if not every:
        return [registries.MODELS]
    return [registries.MODELS, registries.ENCODERS, registries.BACKBONES, registries.MEMORY, registries.MOTION,
            registries.HEADS, registries.DATASETS, registries.SCENES]


def _rows(reg: Any, pattern: str | None) -> list[dict[str, Any]]:
    plugins = {p.name: p for p in reg.plugins()}
    rows = []
    for name in reg.list(pattern):
        plugin = plugins.get(name)
        if plugin is not None:  # a plugin that takes a built-in's name is listed as refused, then the built-in
            rows.append({"kind": reg.kind, "name": name, "source": plugin.distribution, "version": plugin.version,
                         "summary": "", "presets": [], "plugin": True, "error": plugin.error})
            if not reg.is_builtin(name):
                continue
        entry = reg.listing(name)  # a lazy built-in's registration: no config module, no pydantic imported
        rows.append({"kind": reg.kind, "name": name, "source": "tp-plugin" if entry.source is None else entry.source,
                     "version": entry.version, "summary": entry.summary, "presets": entry.presets,
                     "plugin": False, "error": None})
    return rows


def run(args: argparse.Namespace) -> int:
    table = {reg.kind: _rows(reg, args.pattern) for reg in registries_listed(args.all)}
    if args.json:  # one shape with and without --all: a list of rows, each naming its kind
        print(json.dumps([row for rows in table.values() for row in rows], indent=2))
        return 0
    for kind, rows in table.items():
        print(f"{heading(kind)}:")
        if not rows:
            print("  (none)")
        for row in rows:
            tag = f"plugin from {row['source']} {row['version']}" if row["plugin"] else "built-in"
            presets = f" [presets: {', '.join(row['presets'])}]" if row["presets"] else ""
            line = f"  {row['name']:<24} {tag}{presets}"
            if row["summary"]:
                line += f"  {row['summary']}"
            if row["error"]:
                line += f"  ERROR: {row['error']}"
            print(line)
    return 0
