"""`tp build CONFIG.json`: validate a model config, build it, print its parameter count."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from .errors import CLIError


def register(sub: Any) -> None:
    p = sub.add_parser("build", help="validate and build a model from a JSON config file")
    p.add_argument("config", help="JSON file with a model config ({'type': NAME, ...})")
    p.set_defaults(func=run)


def read_json(path: str) -> Any:
    """A JSON file's content, or a one-line CLIError naming the file and the problem."""
    file = Path(path)
    if file.is_dir():
        raise CLIError(f"{path}: is a directory, not a JSON file")
    try:
        return json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CLIError(f"{path}: no such file") from None
    except OSError as exc:
        raise CLIError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CLIError(f"{path}: not valid JSON ({exc})") from None


def run(args: argparse.Namespace) -> int:
    from tp_plugin import registries

    registries.load_builtins()
    cfg = read_json(args.config)
    model = registries.MODELS.build(cfg)
    params = sum(p.numel() for p in model.parameters()) if hasattr(model, "parameters") else 0
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad) if params else 0
    print(f"built {cfg['type']}: {params:,} parameters ({trainable:,} trainable)")
    return 0
