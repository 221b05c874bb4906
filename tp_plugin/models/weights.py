"""The one model-weights format of tp-plugin: a .safetensors file with the model config in its metadata.

Loading weights never runs pickle code. A file holds the model's full state dict (parameters and
buffers, e.g. BatchNorm running stats) as contiguous CPU tensors, and string metadata:

- ``tp_plugin.format_version``: the format version (``FORMAT_VERSION``);
- ``tp_plugin.config``: the model config as canonical JSON (sorted keys), when the model has one;
- any extra string metadata the writer gave (keys must not start with ``tp_plugin.``).

``load_weights`` is strict (same names, shapes, config; no NaN/inf) and is what ``tp eval``,
``tp export``, ``tp demo`` and training resume use; ``transfer_weights`` loads what fits (``init_from``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import nn

from tp_plugin.atomic import write_bytes_atomic

FORMAT_VERSION = 1
RESERVED_PREFIX = "tp_plugin."
CONFIG_KEY = "tp_plugin.config"
VERSION_KEY = "tp_plugin.format_version"
NOT_SAFETENSORS = "not a safetensors file; tp-plugin weights are .safetensors written by tp train or save_weights"

PathLike = str | os.PathLike[str]


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the model; one-line message."""


class WeightsFile(NamedTuple):
    """What a weights file holds: tensors by name, the model config (or None) and the extra metadata."""

    state: dict[str, torch.Tensor]
    config: dict[str, Any] | None
    metadata: dict[str, str]


@dataclass
class TransferReport:
    """What transfer_weights did: names loaded, model names the file lacks, file names the model lacks,
    names whose shapes differ (name, file shape, model shape), file names left out by `skip`, and the
    transferred names loaded into a wider input (`widen`: the file's tensor in the leading input channels)."""

    transferred: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    shape_mismatch: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    widened: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line: the count of each group and a few of its names."""
        parts = [f"transferred {len(self.transferred)}", f"missing {len(self.missing)}",
                 f"unexpected {len(self.unexpected)}"]
        names = [self.transferred, self.missing, self.unexpected]
        parts = [f"{p} ({few(n)})" if n else p for p, n in zip(parts, names, strict=True)]
        shapes = [f"{n} {list(f)} vs {list(m)}" for n, f, m in self.shape_mismatch]
        parts.append(f"shape mismatch {len(shapes)}" + (f" ({few(shapes, sep='; ')}; file vs model)" if shapes else ""))
        if self.skipped:
            parts.append(f"skipped {len(self.skipped)} ({few(self.skipped)})")
        if self.widened:
            parts.append(f"widened {len(self.widened)} ({few(self.widened)})")
        return "; ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able data (shapes as lists)."""
        return {"transferred": list(self.transferred), "missing": list(self.missing),
                "unexpected": list(self.unexpected), "skipped": list(self.skipped), "widened": list(self.widened),
                "shape_mismatch": [{"name": n, "file_shape": list(f), "model_shape": list(m)}
                                   for n, f, m in self.shape_mismatch]}


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside a DistributedDataParallel / DataParallel wrapper, else the model itself."""
    wrappers = (nn.parallel.DistributedDataParallel, nn.DataParallel)
    return model.module if isinstance(model, wrappers) else model


def save_weights(model: nn.Module, path: PathLike, *, config: Mapping[str, Any] | None = None,
                 metadata: Mapping[str, str] | None = None) -> Path:
    """Write the model's state dict (buffers included) to `path` atomically; the config defaults to model.config."""
    from safetensors.torch import save

    model = unwrap(model)
    config = getattr(model, "config", None) if config is None else config
    meta = {VERSION_KEY: str(FORMAT_VERSION)}
    for key, value in (metadata or {}).items():
        if not (isinstance(key, str) and isinstance(value, str)):
            raise TypeError(f"metadata must map str to str, got {key!r}: {type(value).__name__}")
        if key.startswith(RESERVED_PREFIX):
            raise ValueError(f"metadata key {key!r} is reserved (keys starting with {RESERVED_PREFIX!r})")
        meta[key] = value
    if config is not None:
        meta[CONFIG_KEY] = canonical_json(config)
    state = {}
    for name, value in model.state_dict().items():
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"state dict entry {name!r} is a {type(value).__name__}, not a tensor")
        state[name] = value.detach().to("cpu", copy=True).contiguous()  # copies: tied weights share storage
    return write_bytes_atomic(path, save(state, metadata=meta))


def read_weights(path: PathLike) -> WeightsFile:
    """Read a weights file without loading it into a model; CheckpointError if it is not a readable one."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    _check_file(path)
    try:
        with path.open("rb") as f:
            head = f.read(9)
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} cannot be read ({exc.strerror or exc})") from None
    if len(head) < 9 or head[8:9] != b"{":  # 8-byte header length, then the JSON header
        hint = " (it looks like a torch.save pickle)" if head[:4] == b"PK\x03\x04" or head[:1] == b"\x80" else ""
        raise CheckpointError(f"checkpoint {path} is {NOT_SAFETENSORS}{hint}")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = dict(f.metadata() or {})
            state = {name: f.get_tensor(name) for name in f.keys()}  # noqa: SIM118  (safe_open is no Mapping)
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        reason = str(exc).split(":")[-1].strip() or type(exc).__name__
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated ({reason})") from None
    return WeightsFile(state, _read_config(path, meta),
                       {k: v for k, v in meta.items() if not k.startswith(RESERVED_PREFIX)})


def saved_model_config(path: PathLike | None, model: str) -> dict[str, Any] | None:
    """The model config a weights file carries when it is one for the registered model `model`, else None.

    An unreadable file also gives None: the load that follows reports it with its own message.
    """
    if path is None:
        return None
    try:
        saved = read_weights(path).config
    except CheckpointError:
        return None
    return saved if isinstance(saved, dict) and saved.get("type") == model else None


def load_weights(model: nn.Module, path: PathLike, *, expected_config: Mapping[str, Any] | None = None,
                 strict: bool = True) -> WeightsFile:
    """Load a weights file into `model`, refusing NaN/inf, other names or shapes and a differing config.

    The config is checked when both the file and `expected_config` (default: model.config) have one.
    With strict=False missing and unexpected names are allowed (shapes and config are still checked).
    """
    target = unwrap(model)
    weights = read_weights(path)
    where = f"checkpoint {path}"
    check_finite(weights.state, where)
    expected = getattr(target, "config", None) if expected_config is None else expected_config
    if expected is not None and weights.config is not None:
        diffs = config_diff(current_form(json.loads(canonical_json(expected))), current_form(weights.config))
        if diffs:
            raise CheckpointError(f"{where}: model config differs from the checkpoint's (model vs file): "
                                  f"{few(diffs, sep='; ')}")
    own = target.state_dict()
    missing = [k for k in own if k not in weights.state]
    unexpected = [k for k in weights.state if k not in own]
    if strict and (missing or unexpected):
        problems = [f"{len(names)} {what} ({few(names)})"
                    for what, names in (("missing", missing), ("unexpected", unexpected)) if names]
        raise CheckpointError(f"{where} does not fit the model: {'; '.join(problems)}")
    wrong = [k for k, v in weights.state.items() if k in own and v.shape != own[k].shape]
    if wrong:
        k = wrong[0]
        raise CheckpointError(f"{where} does not fit the model: {len(wrong)} tensor(s) of the wrong shape, e.g. "
                              f"{k} {list(weights.state[k].shape)} in the file vs {list(own[k].shape)} in the model")
    target.load_state_dict(weights.state, strict=strict)
    return weights


def transfer_weights(model: nn.Module, path_or_state: PathLike | Mapping[str, torch.Tensor] | WeightsFile, *,
                     skip: Sequence[str] = (), widen: Sequence[str] = ()) -> TransferReport:
    """Load every tensor whose name and shape match the model's and leave the rest (e.g. init_from).

    `skip` holds names, name prefixes (``head`` skips ``head.*``) or glob patterns of file tensors not
    to load. `widen` (the same forms) names tensors whose input width grew (dim 1 larger in the model, every
    other dim equal, e.g. a head that reads more channels): the file's tensor loads into the leading input
    channels and the new ones start at zero, so the module computes what it computed on the old inputs.
    An entry ``PATTERN@N`` puts the new channels at input column N instead (the file's first N columns
    before them, the rest after): e.g. ``encoder.linear@4`` for an encoder whose point columns gained a time
    lag after x, y, z, intensity. NaN/inf anywhere in the source is refused like in load_weights.
    """
    target = unwrap(model)
    if isinstance(path_or_state, WeightsFile):
        source, where = path_or_state.state, "weights"
    elif isinstance(path_or_state, Mapping):
        source, where = dict(path_or_state), "weights"
    else:
        source, where = read_weights(path_or_state).state, f"checkpoint {path_or_state}"
    check_finite(source, where)
    widen_at = [parse_widen(entry) for entry in widen]
    own = target.state_dict()
    report = TransferReport(missing=[k for k in own if k not in source])
    load: dict[str, torch.Tensor] = {}
    for name in [k for k in own if k in source] + [k for k in source if k not in own]:  # model order first
        tensor = source[name]
        if _matches(name, skip):
            report.skipped.append(name)
        elif name not in own:
            report.unexpected.append(name)
        elif tensor.shape == own[name].shape:
            report.transferred.append(name)
            load[name] = tensor
        elif (at := _widen_column(name, widen_at, tensor.shape[1])) is not None and _widens(
                tuple(tensor.shape), tuple(own[name].shape)):
            wide = torch.zeros_like(own[name])
            grown = own[name].shape[1] - tensor.shape[1]
            wide[:, :at] = tensor[:, :at].to(wide.dtype)
            wide[:, at + grown:] = tensor[:, at:].to(wide.dtype)
            report.transferred.append(name)
            report.widened.append(name)
            load[name] = wide
        else:
            report.shape_mismatch.append((name, tuple(tensor.shape), tuple(own[name].shape)))
    target.load_state_dict(load, strict=False)
    return report


def parse_widen(entry: str) -> tuple[str, int | None]:
    """A `widen` entry as (pattern, column): ``PATTERN`` (new input channels after the file's) or
    ``PATTERN@N`` (inserted at input column N); ValueError naming a malformed one."""
    pattern, sep, column = entry.rpartition("@")
    if not sep:
        return entry, None
    if not pattern or not column.isdigit():
        raise ValueError(f"widen entry {entry!r}: expected PATTERN or PATTERN@N with N a column index, "
                         f"e.g. 'encoder.linear@4'")
    return pattern, int(column)


def _widen_column(name: str, widen: Sequence[tuple[str, int | None]], width: int) -> int | None:
    """The input column where `name`'s new channels go (its file width: appended), None when no entry names it;
    ValueError when an entry's column lies beyond the file tensor's input width."""
    for pattern, column in widen:
        if _matches(name, (pattern,)):
            if column is not None and column > width:
                raise ValueError(f"widen {pattern}@{column}: {name} has {width} input columns in the file, "
                                 f"so the new ones go in at column 0..{width}")
            return width if column is None else column
    return None


def _matches(name: str, patterns: Sequence[str]) -> bool:
    """Whether `name` is one of `patterns`, lies under one (a module prefix) or matches one as a glob."""
    return any(name == s or name.startswith(s.rstrip(".") + ".") or fnmatchcase(name, s) for s in patterns)


def _widens(file_shape: tuple[int, ...], model_shape: tuple[int, ...]) -> bool:
    """A weight whose input width (dim 1) grew and whose other dims are equal."""
    return (len(file_shape) == len(model_shape) >= 2 and file_shape[1] < model_shape[1]
            and file_shape[:1] + file_shape[2:] == model_shape[:1] + model_shape[2:])


def check_finite(state: Mapping[str, torch.Tensor], where: str) -> None:
    """CheckpointError naming how many floating tensors hold NaN or inf, and one of them."""
    bad = [k for k, v in state.items()
           if (v.is_floating_point() or v.is_complex()) and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"{where}: {len(bad)} tensor(s) hold NaN or inf, e.g. {bad[0]}")


def current_form(config: Any) -> Any:
    """A model config as this version resolves it (defaults filled, the keys earlier versions wrote for
    values now derived dropped once validation found them equal); unchanged where it does not validate."""
    from registry import RegistryError, to_dict
    from tp_plugin.registries import MODELS

    if not isinstance(config, dict) or not isinstance(config.get("type"), str):
        return config
    try:
        return to_dict(MODELS.validate(config))
    except RegistryError:
        return config


def config_diff(model: Any, file: Any, prefix: str = "") -> list[str]:
    """'dotted.key model_value vs file_value' for each leaf where two JSON configs differ."""
    if isinstance(model, dict) and isinstance(file, dict):
        out: list[str] = []
        for key in sorted(set(model) | set(file), key=str):
            sub = f"{prefix}.{key}" if prefix else str(key)
            out += config_diff(model.get(key, _ABSENT), file.get(key, _ABSENT), sub)
        return out
    if model == file and type(model) is type(file):
        return []
    return [f"{prefix or '(root)'} {_show(model)} vs {_show(file)}"]


def canonical_json(config: Mapping[str, Any]) -> str:
    """Sorted-key compact JSON of a config; ValueError if it is not plain JSON data."""
    try:
        return json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"model config is not plain JSON data ({exc})") from None


def few(names: Sequence[str], n: int = 3, sep: str = ", ") -> str:
    """The first n names, then '(+k more)'."""
    shown = sep.join(names[:n])
    return f"{shown} (+{len(names) - n} more)" if len(names) > n else shown


_ABSENT = object()


def _show(value: Any, limit: int = 40) -> str:
    text = "(absent)" if value is _ABSENT else json.dumps(value, separators=(", ", ": "))
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _check_file(path: Path) -> None:
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a directory, not a .safetensors file")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")


def _read_config(path: Path, meta: Mapping[str, str]) -> dict[str, Any] | None:
    version = meta.get(VERSION_KEY)
    if version is not None and not (version.isdigit() and int(version) <= FORMAT_VERSION):
        raise CheckpointError(f"checkpoint {path} has format version {version!r}; this tp-plugin reads "
                              f"versions up to {FORMAT_VERSION}")
    if CONFIG_KEY not in meta:
        return None
    try:
        config = json.loads(meta[CONFIG_KEY])
    except json.JSONDecodeError:
        config = None
    if not isinstance(config, dict):
        raise CheckpointError(f"checkpoint {path} is corrupt: its {CONFIG_KEY} metadata is not a JSON object")
    return config
