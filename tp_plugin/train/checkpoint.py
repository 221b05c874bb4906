"""Training checkpoints: a weights file plus a training-state file per saved step, resumable exactly.

``RUN/checkpoints/step_{step:08d}.safetensors`` holds the model weights (tp_plugin.models.weights,
no pickle) and ``step_{step:08d}.state.pt`` the rest: optimizer and scheduler state, the step, the
torch / CUDA / numpy / python RNG states and the trainer's ``train_state`` (epoch, sampler position,
config, ...). The state file holds only plain data and tensors, so it loads with
``torch.load(..., weights_only=True)``: numpy arrays become tensors, numpy scalars Python numbers,
paths strings. The state is written first and the weights last, both atomically, so a pair whose
weights file exists is complete; pruning deletes weights first for the same reason.
"""

from __future__ import annotations

import io
import os
import random
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tp_plugin.atomic import write_bytes_atomic
from tp_plugin.models.weights import CheckpointError, load_weights, save_weights, unwrap

STATE_FORMAT_VERSION = 1
WEIGHTS_SUFFIX = ".safetensors"
STATE_SUFFIX = ".state.pt"
BEST_FILE = "best.json"
_WEIGHTS_NAME = re.compile(r"step_(\d{8,})\.safetensors")
_STATE_NAME = re.compile(r"step_(\d{8,})\.state\.pt")
_LEAVES = (str, bytes, int, float, complex, bool, type(None), torch.Tensor, torch.Size, torch.dtype, torch.device)

PathLike = str | os.PathLike[str]


def checkpoint_paths(run_dir: PathLike, step: int) -> tuple[Path, Path]:
    """(weights file, state file) of `step` in RUN/checkpoints."""
    stem = Path(run_dir) / "checkpoints" / f"step_{step:08d}"
    return stem.with_name(stem.name + WEIGHTS_SUFFIX), stem.with_name(stem.name + STATE_SUFFIX)


def state_path(weights: PathLike) -> Path:
    """The training-state file that goes with a weights file."""
    weights = Path(weights)
    return weights.with_name(weights.name.removesuffix(WEIGHTS_SUFFIX) + STATE_SUFFIX)


def save_checkpoint(run_dir: PathLike, step: int, model: nn.Module, optimizer: torch.optim.Optimizer | None,
                    scheduler: Any | None, train_state: Mapping[str, Any], keep_last: int = 3) -> Path:
    """Write the pair for `step` (state first, weights last), prune older pairs; returns the weights path.

    Pruning keeps the newest `keep_last` complete pairs and any pair named in RUN/best.json.
    """
    if not isinstance(step, int) or step < 0:
        raise ValueError(f"step must be an int >= 0, got {step!r}")
    if keep_last < 1:
        raise ValueError(f"keep_last must be >= 1, got {keep_last}")
    payload = {
        "format_version": STATE_FORMAT_VERSION,
        "step": step,
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "scheduler": None if scheduler is None else scheduler.state_dict(),
        "rng": rng_state(),
        "train_state": dict(train_state),
    }
    payload = _plain(payload, "")
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    weights, state = checkpoint_paths(run_dir, step)
    weights.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(state, buffer.getvalue())
    save_weights(unwrap(model), weights)
    prune_checkpoints(run_dir, keep_last)
    return weights


def load_checkpoint(path_to_weights: PathLike, model: nn.Module, optimizer: torch.optim.Optimizer | None,
                    scheduler: Any | None) -> dict[str, Any]:
    """Restore weights (strict, config checked against model.config), optimizer, scheduler and RNG states.

    Returns the saved train_state, with "step" added when it has none. CheckpointError (one line) on
    a missing, truncated or foreign file or one that does not fit; the state file is read and checked
    before anything is changed.
    """
    weights = Path(path_to_weights)
    payload = read_state(state_path(weights))
    step = payload["step"]
    named = _WEIGHTS_NAME.fullmatch(weights.name)
    if named and int(named.group(1)) != step:
        raise CheckpointError(f"training state {state_path(weights)} is for step {step}, not {int(named.group(1))}")
    for what, obj in (("optimizer", optimizer), ("scheduler", scheduler)):
        if obj is not None and payload[what] is None:
            raise CheckpointError(f"training state {state_path(weights)} holds no {what} state")
    load_weights(model, weights)
    try:
        if optimizer is not None:
            optimizer.load_state_dict(payload["optimizer"])
        if scheduler is not None:
            scheduler.load_state_dict(payload["scheduler"])
    except (ValueError, KeyError, TypeError, RuntimeError) as exc:
        detail = " ".join(str(exc).split()) or type(exc).__name__
        raise CheckpointError(f"training state {state_path(weights)} does not fit the optimizer/scheduler "
                              f"({detail})") from None
    set_rng_state(payload["rng"])
    train_state = dict(payload["train_state"])
    train_state.setdefault("step", step)
    return train_state


def read_state(path: PathLike) -> dict[str, Any]:
    """The payload of a training-state file (weights_only load); CheckpointError if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"training state {path} does not exist (a checkpoint is a {WEIGHTS_SUFFIX} + "
                              f"{STATE_SUFFIX} pair)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises zip, pickle and runtime errors for a cut or foreign file
        raise CheckpointError(f"training state {path} is corrupt or truncated ({type(exc).__name__})") from None
    keys = {"format_version", "step", "optimizer", "scheduler", "rng", "train_state"}
    if not isinstance(payload, dict) or not keys <= set(payload):
        raise CheckpointError(f"training state {path} is not a tp-plugin training state")
    if payload["format_version"] != STATE_FORMAT_VERSION:
        raise CheckpointError(f"training state {path} has format version {payload['format_version']!r}; "
                              f"this tp-plugin reads {STATE_FORMAT_VERSION}")
    return payload


def latest_checkpoint(run_dir: PathLike) -> Path | None:
    """The weights file of the newest complete pair in RUN/checkpoints, or None."""
    complete = _complete_steps(Path(run_dir) / "checkpoints")
    return checkpoint_paths(run_dir, complete[-1])[0] if complete else None


def prune_checkpoints(run_dir: PathLike, keep_last: int) -> list[Path]:
    """Delete pairs (and orphan halves) older than the newest `keep_last` complete ones; returns what went.

    A step whose file name appears in RUN/best.json is never deleted.
    """
    folder = Path(run_dir) / "checkpoints"
    complete = _complete_steps(folder)
    if not complete:
        return []
    keep = set(complete[-keep_last:])
    best = Path(run_dir) / BEST_FILE
    referenced = best.read_text(encoding="utf-8", errors="replace") if best.is_file() else ""
    removed = []
    for step in sorted(_steps(folder, _WEIGHTS_NAME) | _steps(folder, _STATE_NAME)):
        if step in keep or step > min(keep) or re.search(rf"step_{step:08d}(?!\d)", referenced):
            continue
        for file in checkpoint_paths(run_dir, step):  # weights first: a half-deleted pair is never complete
            if file.exists():
                file.unlink()
                removed.append(file)
    return removed


def rng_state() -> dict[str, Any]:
    """The torch, CUDA, numpy (legacy global) and python RNG states as weights_only-loadable data."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": list(torch.cuda.get_rng_state_all()) if torch.cuda.is_available() else [],
        "numpy": {"name": str(name), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": version, "internal": list(internal), "gauss_next": gauss_next},
    }


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore what rng_state() returned (CUDA states only where as many devices are present)."""
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available() and torch.cuda.device_count() == len(cuda):
        torch.cuda.set_rng_state_all(cuda)
    np_state = state["numpy"]
    np.random.set_state((np_state["name"], np_state["keys"].numpy().astype(np.uint32), np_state["pos"],
                         np_state["has_gauss"], np_state["cached_gaussian"]))
    py = state["python"]
    random.setstate((py["version"], tuple(py["internal"]), py["gauss_next"]))


def _plain(value: Any, where: str) -> Any:
    """`value` as data torch.load(weights_only=True) reads back; TypeError naming the first other object."""
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            raise TypeError(f"{where or 'value'}: a numpy object array cannot be stored in a training state")
        return torch.from_numpy(np.ascontiguousarray(value).copy())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, _LEAVES):
        return value
    if isinstance(value, Mapping):
        return {_plain(k, f"{where}[key]"): _plain(v, f"{where}.{k}" if where else str(k)) for k, v in value.items()}
    if isinstance(value, list | tuple | set):
        items = [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
        return set(items) if isinstance(value, set) else tuple(items) if isinstance(value, tuple) else items
    raise TypeError(f"{where or 'value'}: a {type(value).__name__} cannot be stored in a training state "
                    "(use plain data, tensors or numpy arrays)")


def _steps(folder: Path, pattern: re.Pattern[str]) -> set[int]:
    if not folder.is_dir():
        return set()
    return {int(m.group(1)) for p in folder.iterdir() if (m := pattern.fullmatch(p.name))}


def _complete_steps(folder: Path) -> list[int]:
    return sorted(_steps(folder, _WEIGHTS_NAME) & _steps(folder, _STATE_NAME))
