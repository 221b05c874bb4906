"""`tp show NAME`: a model's full default (or preset) config as JSON, or its JSON schema."""

from __future__ import annotations

import argparse
import json
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("show", help="print a model's config (defaults or a preset) or its JSON schema")
    p.add_argument("name", help="registered model name (see `tp list`)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--preset", default=None, help="a named preset, e.g. tiny or zod-120m")
    which.add_argument("--schema", action="store_true", help="print the config's JSON schema instead")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tp_plugin import registries

    registries.load_builtins()
    reg = registries.MODELS
    if args.schema:
        info = reg.describe(args.name)
        print(json.dumps(info["schema"], indent=2))
        return 0
    cfg = reg.preset_config(args.name, args.preset) if args.preset else reg.default_config(args.name)
    print(json.dumps(cfg, indent=2))
    return 0
