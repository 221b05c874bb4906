"""`tp train CONFIG [--set k=v ...] [--out RUN] [--resume RUN]`: train a detector (also under torchrun)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from .errors import CLIError


def register(sub: Any) -> None:
    p = sub.add_parser(
        "train", help="train a detector: targets, losses, the recurrent cycle, checkpoints, periodic eval",
        description="Trains a model from a training config (a JSON file, or the name of a shipped config such "
                    "as pointpillars-lite-120m; see --list-configs). Writes the run folder: config.json, "
                    "metrics.jsonl, checkpoints/, best.safetensors, last.safetensors, loss_curve.png. "
                    "Runs unchanged under `torchrun --nproc_per_node=N` (DDP).")
    p.add_argument("config", nargs="?", help="training config file or shipped config name")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value by its dotted path (value read as JSON), e.g. --set steps=100")
    p.add_argument("--out", type=Path, metavar="RUN_DIR", help="run folder of a new run (default runs/<config>)")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR", help="continue the run in RUN_DIR exactly")
    p.add_argument("--list-configs", action="store_true", help="list the shipped configs and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (logs still go to metrics.jsonl)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from registry import ConfigError
    from tp_plugin.train.config import apply_overrides, resolve_config_path, shipped_configs

    if args.list_configs:
        for name in shipped_configs():
            print(name)
        return 0
    if args.resume is not None and args.out is not None:
        raise CLIError("give --out for a new run or --resume for an existing one, not both")
    if args.config is None and args.resume is None:
        raise CLIError("give a training config (or --resume RUN_DIR); shipped configs: tp train --list-configs")
    data = None
    try:
        if args.config is not None:
            path = resolve_config_path(args.config)
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
            except json.JSONDecodeError as exc:
                raise CLIError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
            if not isinstance(data, dict):
                raise CLIError(f"{path}: a training config must be a JSON object")
            data = apply_overrides(data, args.overrides)
        elif args.overrides:
            raise CLIError("--set applies to a config; a resumed run keeps its own config.json")
    except ConfigError as exc:
        raise CLIError(" ".join(str(exc).split())) from None
    run_dir = args.resume or args.out or Path("runs") / Path(str(args.config)).stem
    from tp_plugin.train.trainer import TrainError, train

    try:
        result = train(data, run_dir, resume=args.resume is not None, progress=not args.no_progress)
    except (TrainError, ConfigError, ValueError) as exc:
        raise CLIError(" ".join(str(exc).split())) from None
    best = result["best"]
    print(f"trained {result['step']} steps in {run_dir}: best val NDS {best['nds']:.3f} at step {best['step']} "
          f"({run_dir / 'best.safetensors'})")
    return 0
