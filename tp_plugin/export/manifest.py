"""The export directory's manifest.json: what was exported, how, the lint verdict, file checksums.

A shipped directory holds ``encoder.onnx``, ``dense.onnx`` and ``manifest.json``. The manifest is the
contract between `tp export` and the runtime: the runtime rebuilds its pre- and post-processing
from the recorded config and refuses a directory whose files do not match their sha256.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

MANIFEST_NAME = "manifest.json"
FORMAT = "tp-plugin-export"
FORMAT_VERSION = 1
GRAPH_FILES = ("encoder.onnx", "dense.onnx")


class ManifestError(ValueError):
    """An export directory that cannot be used: missing files, a bad manifest or a checksum mismatch."""


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def file_entries(folder: Path, names: tuple[str, ...] = GRAPH_FILES) -> dict[str, dict[str, Any]]:
    """{name: {"sha256", "bytes"}} for the named files of a folder."""
    return {name: {"sha256": sha256_file(folder / name), "bytes": (folder / name).stat().st_size}
            for name in names}


def write_json_atomic(path: Path, data: Mapping[str, Any]) -> None:
    """Write JSON through a temp file in the same folder and os.replace (tp_plugin.atomic)."""
    from tp_plugin.atomic import write_text_atomic

    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def read_manifest(folder: str | os.PathLike[str], verify: bool = True) -> dict[str, Any]:
    """The manifest of an export directory, checked for format, files and (optionally) sha256."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ManifestError(f"{folder}: not a directory (expected the output of `tp export`)")
    path = folder / MANIFEST_NAME
    if not path.is_file():
        raise ManifestError(f"{folder}: no {MANIFEST_NAME} (not a `tp export` directory)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ManifestError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ManifestError(f"{path}: not a {FORMAT} manifest")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ManifestError(f"{path}: format_version {manifest.get('format_version')!r} is not supported "
                            f"(this tp-plugin reads {FORMAT_VERSION})")
    for key in ("model", "config", "files", "graphs", "runtime"):
        if key not in manifest:
            raise ManifestError(f"{path}: missing key {key!r}")
    files = manifest["files"]
    for name in GRAPH_FILES:
        if name not in files:
            raise ManifestError(f"{path}: lists no {name}")
        file = folder / name
        if not file.is_file():
            raise ManifestError(f"{folder}: {name} is missing")
        if verify and sha256_file(file) != files[name].get("sha256"):
            raise ManifestError(f"{file}: sha256 does not match the manifest (file changed after export)")
    return manifest
