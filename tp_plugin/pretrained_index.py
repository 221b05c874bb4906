"""The index of shipped pretrained weights: read, validate, list, verify. Torch-free, for `tp weights`.

The index is ``index.json`` in ``DEFAULT_DIR`` (package data ``tp_plugin/pretrained/``), next to the
weights files it lists: ``{"format": 1, "weights": [entry, ...]}``. An entry names the registered
model and preset the weights are for, the file, its sha256 and size, how the weights were trained
(``command``, the resolved ``train_config``) and how good they are (``metrics``: the `tp eval` JSON
of the test split; ``evaluation``: how those metrics were made). No index file: no weights shipped.

`PretrainedWeights.build()` imports torch only when called; the public API, with `build_model`,
is `tp_plugin.models.pretrained`. Tests point ``DEFAULT_DIR`` (of this module) at a folder of theirs.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import Field, PrivateAttr, ValidationError, field_validator, model_validator

from registry.config import ConfigModel, pydantic_issues
from registry.errors import suggest

if TYPE_CHECKING:
    from torch import nn

DEFAULT_DIR = Path(__file__).resolve().parent / "pretrained"
INDEX_NAME = "index.json"
INDEX_FORMAT = 1
EVALUATION_KEYS = ("split", "frames", "past_scans", "score_floor", "command")
METRIC_KEYS = ("NDS", "mAP")

PathLike = str | os.PathLike[str]


class PretrainedError(ValueError):
    """Unknown or unfit weights names, a bad index, a weights file that is missing or changed; one line."""


class PretrainedWeights(ConfigModel):
    """One entry of the index: a named weights file for one registered model and preset."""

    name: str = Field(pattern=r"^[a-z0-9][a-z0-9._-]*$", description="the name `--weights NAME` takes")
    model: str = Field(min_length=1, description="registered model name (see `tp list`)")
    preset: str = Field(min_length=1, description="the model preset the weights are for")
    file: str = Field(description="the .safetensors file, in the index's folder")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="hex sha256 of the file, checked at every load")
    bytes: int = Field(ge=1, description="size of the file")
    summary: str = Field(min_length=1, description="one line")
    command: str = Field(min_length=1, description="the training command")
    train_config: dict[str, Any] = Field(description="the resolved `tp train` config")
    metrics: dict[str, Any] = Field(description="the `tp eval` JSON of the test split (NDS, mAP, ...)")
    evaluation: dict[str, Any] = Field(description="how the metrics were made: " + ", ".join(EVALUATION_KEYS))
    _directory: Path | None = PrivateAttr(default=None)

    @field_validator("file")
    @classmethod
    def _plain_file_name(cls, value: str) -> str:
        if not value.endswith(".safetensors") or value.startswith(".") or re.search(r"[/\\]", value):
            raise ValueError("must be a .safetensors file name inside the index's folder (no path)")
        return value

    @field_validator("summary")
    @classmethod
    def _one_line(cls, value: str) -> str:
        if "\n" in value or "\r" in value:
            raise ValueError("must be one line")
        return value

    @field_validator("metrics")
    @classmethod
    def _has_headline_metrics(cls, value: dict[str, Any]) -> dict[str, Any]:
        for key in METRIC_KEYS:
            number = value.get(key)
            if isinstance(number, bool) or not isinstance(number, (int, float)) or not math.isfinite(number):
                raise ValueError(f"needs {key!r} as a finite number (got {number!r})")
        return value

    @field_validator("evaluation")
    @classmethod
    def _says_how(cls, value: dict[str, Any]) -> dict[str, Any]:
        missing = [key for key in EVALUATION_KEYS if key not in value]
        if missing:
            raise ValueError(f"missing {', '.join(repr(k) for k in missing)}")
        return value

    @property
    def path(self) -> Path:
        """The weights file (in the folder of the index it was read from)."""
        return (self._directory or DEFAULT_DIR) / self.file

    def describe(self) -> str:
        """'model preset', e.g. 'timepillars lite-120m'."""
        return f"{self.model} {self.preset}"

    def fits(self, model: str, preset: str | None = None) -> bool:
        """Whether these weights are for `model` (and `preset`, when given)."""
        return self.model == model and (preset is None or self.preset == preset)

    def verify(self) -> Path:
        """The file's path if it exists and its sha256 is the entry's; PretrainedError otherwise."""
        from tp_plugin.export.manifest import sha256_file

        path = self.path
        if not path.is_file():
            raise PretrainedError(f"weights {self.name!r}: file {path} is missing "
                                  f"(listed in {path.parent / INDEX_NAME})")
        digest = sha256_file(path)
        if digest != self.sha256:
            raise PretrainedError(f"weights {self.name!r}: {path} has sha256 {digest[:12]}..., the index says "
                                  f"{self.sha256[:12]}...: the file is corrupt or was changed; refusing to load it")
        return path

    def build(self) -> nn.Module:
        """The model of `model`/`preset` with these weights loaded strictly after verify(), in eval mode."""
        from tp_plugin.models.pretrained import build_entry

        return build_entry(self)

    def to_json(self) -> dict[str, Any]:
        """Every field as plain JSON data, plus the file's absolute path."""
        return {**self.model_dump(mode="json"), "path": str(self.path.absolute())}


class WeightsIndex(ConfigModel):
    """index.json: the format version and the entries, names unique."""

    format: int
    weights: list[PretrainedWeights] = Field(default_factory=list)

    @field_validator("format")
    @classmethod
    def _known_format(cls, value: int) -> int:
        if value != INDEX_FORMAT:
            raise ValueError(f"format {value} is not supported (this tp-plugin reads {INDEX_FORMAT})")
        return value

    @model_validator(mode="after")
    def _unique_names(self) -> WeightsIndex:
        names = [entry.name for entry in self.weights]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"names listed twice: {', '.join(twice)}")
        return self


def _folder(directory: PathLike | None) -> Path:
    return Path(DEFAULT_DIR if directory is None else directory)


def index_path(directory: PathLike | None = None) -> Path:
    """Where the index is read from."""
    return _folder(directory) / INDEX_NAME


def _issues(exc: ValidationError, model: type[ConfigModel], data: Any) -> str:
    """'; '-joined issues, an entry named by its index and name: 'weights[1] (name): sha256: ...'."""
    raw = data.get("weights") if isinstance(data, Mapping) else None

    def where(match: re.Match[str]) -> str:
        i = int(match.group(1))
        name = raw[i].get("name") if isinstance(raw, list) and i < len(raw) and isinstance(raw[i], Mapping) else None
        return f"weights[{i}]" + (f" ({name!r})" if isinstance(name, str) else "") + (": " if match.group(2) else "")

    out = []
    for path, message in pydantic_issues(exc, model, ""):
        unknown = re.fullmatch(r"unknown key '(.+)'", message)
        if unknown and path.startswith("weights."):  # pydantic_issues cannot look inside the list
            message += suggest(unknown.group(1), PretrainedWeights.model_fields)
        path = re.sub(r"^weights\.(\d+)(\.?)", where, path)
        out.append(f"{path}: {message}" if path else message)
    return "; ".join(out)


def read_index(directory: PathLike | None = None) -> list[PretrainedWeights]:
    """Every entry of the index, validated; [] when there is no index file."""
    folder = _folder(directory)
    path = folder / INDEX_NAME
    if not path.exists():
        return []
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PretrainedError(f"{path}: pretrained-weights index cannot be read ({exc})") from None
    if not isinstance(data, dict):
        raise PretrainedError(f"{path}: pretrained-weights index must be a JSON object "
                              f'{{"format": {INDEX_FORMAT}, "weights": [...]}}')
    try:
        index = WeightsIndex.model_validate(data)
    except ValidationError as exc:
        raise PretrainedError(f"{path}: invalid pretrained-weights index: {_issues(exc, WeightsIndex, data)}") from None
    for entry in index.weights:
        entry._directory = folder
    return list(index.weights)


def list_weights(model: str | None = None, preset: str | None = None, *,
                 directory: PathLike | None = None) -> list[PretrainedWeights]:
    """The shipped weights, in index order; only those for `model` and/or `preset` when given."""
    return [e for e in read_index(directory)
            if (model is None or e.model == model) and (preset is None or e.preset == preset)]


def get_weights(name: str, *, directory: PathLike | None = None) -> PretrainedWeights:
    """The entry called `name`; PretrainedError with the close match and every name if there is none."""
    entries = read_index(directory)
    for entry in entries:
        if entry.name == name:
            return entry
    names = [e.name for e in entries]
    if not names:
        raise PretrainedError(f"unknown weights {name!r}: no pretrained weights are shipped with this tp-plugin "
                              f"(no entries in {index_path(directory)})")
    raise PretrainedError(f"unknown weights {name!r}{suggest(name, names)}; shipped: {', '.join(names)}")


def check_fits(name: str, model: str, preset: str | None = None, *,
               directory: PathLike | None = None) -> PretrainedWeights:
    """The entry `name` if it is for `model` (and `preset`); PretrainedError naming the weights that fit."""
    entry = get_weights(name, directory=directory)
    if entry.fits(model, preset):
        return entry
    wanted = model if preset is None else f"{model} {preset}"
    fitting = [e.name for e in list_weights(model, preset, directory=directory)]
    others = f"weights that fit {wanted}: {', '.join(fitting)}" if fitting else f"none are shipped for {wanted}"
    raise PretrainedError(f"weights {name!r} are for {entry.describe()}, not {wanted}; {others}")


def entry_for_file(name: str, model: str, preset: str, path: PathLike, **fields: Any) -> PretrainedWeights:
    """An entry for the weights file at `path`, its sha256 and size filled in; PretrainedError if invalid."""
    from tp_plugin.export.manifest import sha256_file

    path = Path(path)
    if not path.is_file():
        raise PretrainedError(f"weights {name!r}: file {path} does not exist")
    data = {"name": name, "model": model, "preset": preset, "file": path.name, "sha256": sha256_file(path),
            "bytes": path.stat().st_size, **fields}
    try:
        entry = PretrainedWeights.model_validate(data)
    except ValidationError as exc:
        raise PretrainedError(f"weights {name!r}: {_issues(exc, PretrainedWeights, data)}") from None
    entry._directory = path.parent
    return entry


def write_index(directory: PathLike, entries: Iterable[PretrainedWeights]) -> Path:
    """Write ``index.json`` of `directory` atomically, after checking every listed file is there and matches."""
    from tp_plugin.atomic import write_text_atomic

    folder = Path(directory)
    entries = list(entries)
    try:
        WeightsIndex(format=INDEX_FORMAT, weights=entries)
    except ValidationError as exc:
        raise PretrainedError(f"{folder / INDEX_NAME}: {_issues(exc, WeightsIndex, {})}") from None
    for entry in entries:
        placed = entry.model_copy()
        placed._directory = folder
        placed.verify()
    data = {"format": INDEX_FORMAT, "weights": [entry.model_dump(mode="json") for entry in entries]}
    return write_text_atomic(folder / INDEX_NAME, json.dumps(data, indent=2) + "\n")
