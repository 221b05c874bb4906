"""`tp show NAME`: the full default (or preset) config of anything `tp list --all` lists, or its JSON schema.

NAME is looked up among the models first, then in every component registry (encoders, backbones,
memory, motion, heads, datasets, scenes); `--kind` picks the registry when a name is in several. In
`--schema` a nested component field lists every registered type it accepts (`oneOf`), each with
its full schema under `$defs` as `<kind>.<name>`.
"""

from __future__ import annotations

import argparse
import difflib
import json
from typing import Any

from .errors import CLIError
from .list_cmd import registries_listed

KINDS = ("model", "encoder", "backbone", "memory", "motion", "head", "dataset", "scene")


def register(sub: Any) -> None:
    p = sub.add_parser("show", help="print the config (defaults or a preset) or the JSON schema of a model or "
                                    "component", description=__doc__.splitlines()[0].split(": ", 1)[1])
    p.add_argument("name", help="a registered model or component name (see `tp list --all`)")
    p.add_argument("--kind", choices=KINDS, default=None,
                   help="the registry to look NAME up in (default: models, then the first component registry "
                        "that has it)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--preset", default=None, help="a named preset, e.g. tiny or zod-120m (fast for synthetic)")
    which.add_argument("--schema", action="store_true", help="print the config's JSON schema instead")
    p.set_defaults(func=run)


def find_registry(name: str, kind: str | None) -> Any:
    """The registry that holds `name`: the one of `kind`, else models, else the one component registry."""
    regs = registries_listed(every=True)
    if kind is not None:
        return next(reg for reg in regs if reg.kind == kind)
    holders = [reg for reg in regs if name in reg]
    if not holders:
        known = {n: reg.kind for reg in reversed(regs) for n in reg.list()}  # a model wins a shared name
        close = difflib.get_close_matches(name, list(known), n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(f'{c!r} ({known[c]})' for c in close)}?" if close else ""
        raise CLIError(f"unknown model or component {name!r}{hint} (`tp list --all` lists them)")
    if holders[0].kind == "model":
        return holders[0]
    if len(holders) > 1:
        kinds = ", ".join(reg.kind for reg in holders)
        raise CLIError(f"{name!r} is a {kinds}: choose one with --kind")
    return holders[0]


def run(args: argparse.Namespace) -> int:
    reg = find_registry(args.name, args.kind)
    if args.schema:
        print(json.dumps(expanded_schema(reg, args.name), indent=2))
        return 0
    cfg = reg.preset_config(args.name, args.preset) if args.preset else reg.default_config(args.name)
    print(json.dumps(cfg, indent=2))
    return 0


def expanded_schema(reg: Any, name: str) -> dict[str, Any]:
    """The JSON schema of entry `name` of `reg`, its nested component fields expanded (see the module doc)."""
    defs: dict[str, Any] = {}
    schema = _entry_schema(reg, name, defs, top=True)
    if defs:
        schema["$defs"] = {**schema.get("$defs", {}), **defs}
    return schema


def _entry_schema(reg: Any, name: str, defs: dict[str, Any], top: bool = False) -> dict[str, Any]:
    """One entry's schema with its `type` key; nested components become `oneOf` references into `defs`."""
    from registry.config import component_fields

    config = reg.get(name).config
    schema = config.model_json_schema(ref_template="#/$defs/{model}")
    own = schema.pop("$defs", {})
    prefix = "" if top else f"{reg.kind}.{name}."
    if prefix:  # the entry's own pydantic $defs (LidarConfig, ...) move to the top, under its prefix
        schema = _renamed_refs(schema, own, prefix)
        defs.update({prefix + key: _renamed_refs(value, own, prefix) for key, value in own.items()})
    elif own:
        schema["$defs"] = own
    properties = schema.setdefault("properties", {})
    schema["properties"] = {"type": {"const": name, "description": f"the {reg.kind} type"}, **properties}
    schema["required"] = ["type", *schema.get("required", [])]
    for field, nested in component_fields(config).items():
        options = []
        for option in nested.list():
            key = f"{nested.kind}.{option}"
            if key not in defs:
                defs[key] = {}  # a placeholder first: a component that nests its own kind refers to itself
                try:
                    defs[key] = _entry_schema(nested, option, defs)
                except Exception:  # a plugin that does not load is left out of the choices
                    del defs[key]
                    continue
            options.append({"$ref": f"#/$defs/{key}"})
        shown = {k: v for k, v in properties.get(field, {}).items() if k in ("title", "default")}
        schema["properties"][field] = {
            **shown, "description": f"{_article(nested.kind)} {nested.kind} component config: one of the "
                                    f"registered {nested.kind} types, chosen by its 'type' key", "oneOf": options}
    return schema


def _renamed_refs(value: Any, own: dict[str, Any], prefix: str) -> Any:
    """`value` with every "$ref" to one of `own`'s definitions pointing at its prefixed name."""
    if isinstance(value, dict):
        out = {k: _renamed_refs(v, own, prefix) for k, v in value.items()}
        ref = out.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/$defs/") and ref[len("#/$defs/"):] in own:
            out["$ref"] = f"#/$defs/{prefix}{ref[len('#/$defs/'):]}"
        return out
    if isinstance(value, list):
        return [_renamed_refs(v, own, prefix) for v in value]
    return value


def _article(word: str) -> str:
    """'an' before a vowel, else 'a'."""
    return "an" if word[:1].lower() in "aeiou" else "a"
