"""`tp weights`: the pretrained weights shipped with tp-plugin, and the `--weights NAME` helpers of the CLI.

`tp export`, `tp eval` and `tp run` take `--weights NAME` through `resolve` and `build`; `tp run
--weights NAME` without DIR runs `cached_export`. Listing never imports torch.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from .errors import CLIError


def register(sub: Any) -> None:
    p = sub.add_parser(
        "weights", help="list the pretrained weights shipped with tp-plugin (model, preset, test metrics)",
        description="Lists the named weights files shipped in the package, each for one model and preset, "
                    "with its test-split NDS and mAP. Use a name with `tp export/eval/run --weights NAME` or "
                    "tp_plugin.models.pretrained.build_model(MODEL, weights=NAME); --json adds the training "
                    "command and config and how the metrics were made.")
    p.add_argument("--model", default=None, metavar="NAME", help="only weights for this registered model")
    p.add_argument("--preset", default=None, metavar="NAME", help="only weights for this preset")
    p.add_argument("--json", action="store_true", help="machine-readable output: a JSON list of entries")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tp_plugin.pretrained_index import PretrainedError, index_path, list_weights, read_index

    try:
        entries = list_weights(args.model, args.preset)
        shipped = entries if args.model is None and args.preset is None else read_index()
    except PretrainedError as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        print(json.dumps([entry.to_json() for entry in entries], indent=2))
        return 0
    if not shipped:
        print(f"no pretrained weights are shipped with this tp-plugin (no entries in {index_path()})")
    elif not entries:
        wanted = " ".join(v for v in (args.model, args.preset) if v is not None)
        print(f"no shipped weights fit {wanted}; shipped: "
              + ", ".join(f"{e.name} ({e.describe()})" for e in shipped))
    else:
        print(format_table(entries))
    return 0


def format_table(entries: list[Any]) -> str:
    """One row per entry: name, model, preset, MB, test NDS and mAP, sha256[:12], summary."""
    head = ("name", "model", "preset", "MB", "test NDS", "mAP", "sha256", "summary")
    rows = [head] + [(e.name, e.model, e.preset, f"{e.bytes / 1e6:.1f}", f"{e.metrics['NDS']:.3f}",
                      f"{e.metrics['mAP']:.3f}", e.sha256[:12], e.summary) for e in entries]
    widths = [max(len(row[i]) for row in rows) for i in range(len(head) - 1)]
    right = {3, 4, 5}
    lines = ["  ".join([*(cell.rjust(w) if i in right else cell.ljust(w)
                          for i, (cell, w) in enumerate(zip(row, widths, strict=False))), row[-1]]).rstrip()
             for row in rows]
    return "\n".join(lines)


def resolve(name: str, model: str | None = None, preset: str | None = None) -> Any:
    """The index entry `name`, checked to fit `model` (and `preset`) when given; CLIError otherwise."""
    from tp_plugin.pretrained_index import PretrainedError, check_fits, get_weights

    try:
        if model is not None:
            return check_fits(name, model, preset)
        entry = get_weights(name)
    except PretrainedError as exc:
        raise CLIError(str(exc)) from None
    if preset is not None and entry.preset != preset:
        raise CLIError(f"weights {name!r} are for {entry.describe()}, not preset {preset}; omit --preset to use "
                       f"theirs")
    return entry


def build(entry: Any) -> Any:
    """The entry's model with its weights (sha256-verified, strictly loaded), eval mode; CLIError on failure."""
    from tp_plugin.pretrained_index import PretrainedError

    try:
        return entry.build()
    except PretrainedError as exc:
        raise CLIError(str(exc)) from None


def export_cache_dir() -> Path:
    """Where `tp run --weights NAME` keeps its exports: $XDG_CACHE_HOME (or ~/.cache)/tp-plugin/exports."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tp-plugin" / "exports"


def exported_sha256(manifest: Any) -> str | None:
    """The sha256 of the checkpoint an export manifest (`ExportManifest`) records, or None (no checkpoint)."""
    return None if manifest.checkpoint is None else str(manifest.checkpoint.sha256)


def check_exported_from(directory: str | os.PathLike[str], entry: Any) -> None:
    """CLIError unless the export in `directory` was made from the weights of `entry` (manifest sha256)."""
    from tp_plugin.export.manifest import ManifestError, load_manifest

    try:
        manifest = load_manifest(directory, verify=False)  # the runtime verifies the graphs when it loads them
    except ManifestError as exc:
        raise CLIError(str(exc)) from None
    sha = exported_sha256(manifest)
    if sha != entry.sha256:
        checkpoint = manifest.checkpoint  # None exactly when sha is None
        source = "no checkpoint" if checkpoint is None else f"checkpoint {checkpoint.file} (sha256 {str(sha)[:12]})"
        raise CLIError(f"{directory} was exported from {source}, not from weights {entry.name!r} "
                       f"(sha256 {entry.sha256[:12]}); omit DIR to run the weights themselves")


def cached_export(entry: Any) -> Path:
    """The export of `entry` in the cache, made once through the ship gate; reused while it verifies.

    A lock file beside the folder serialises concurrent `tp run --weights` processes: the first exports,
    the others wait and reuse its folder. An export made by another tp-plugin, torch, onnx or
    onnxruntime version is made again.
    """
    import fcntl

    folder = export_cache_dir() / f"{entry.name}-{entry.sha256[:12]}"
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        lock = open(folder.with_name(folder.name + ".lock"), "w")  # noqa: SIM115 (held until the end)
    except OSError as exc:
        raise CLIError(f"export cache {folder.parent}: cannot write ({exc.strerror or exc})") from None
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if _reusable(folder, entry):
            return folder
        from .export_cmd import ship

        print(f"exporting weights {entry.name} to {folder} (once; later runs reuse it) ...", file=sys.stderr)
        ship(build(entry), folder, preset=entry.preset, checkpoint=entry.path, weights=entry.name)
    return folder


def _reusable(folder: Path, entry: Any) -> bool:
    """Whether the cached export verifies, records these weights and was made by the running versions."""
    from tp_plugin.export.gate import versions
    from tp_plugin.export.manifest import ManifestError, load_manifest

    if not folder.is_dir():
        return False
    try:
        manifest = load_manifest(folder)
    except (ManifestError, OSError):
        return False  # an incomplete or changed export: made again (the gate replaces it atomically)
    return exported_sha256(manifest) == entry.sha256 and manifest.versions == versions()
