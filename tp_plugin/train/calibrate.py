"""Calibrating a finished training run: its model and val frames from the run folder, the fit, the files.

One function for `tp calibrate RUN_DIR` and the study (benchmarks/study.py): the run's config.json
names the model and the val split, best.safetensors the weights; the val keyframes come through the
run's render cache (`val_frames`, as the trainer's periodic evaluation reads them). The method is
tp_plugin.eval.calibration; the result is calibrated.safetensors (the same graph, only the head's
class conv changed) and calibration.json (the fit, the reliability before and after).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

CALIBRATED = "calibrated.safetensors"
REPORT = "calibration.json"


class RunFolderError(ValueError):
    """A run folder that cannot be calibrated; the message names the file and what is wrong, on one line."""


class LoadedRun(NamedTuple):
    model: Any  # the run's model with best.safetensors loaded
    frames: list[Any]  # the first val keyframes, each with 1 + num_past scans
    past_scans: int  # the run's eval.past_scans (recurrent models stream this many scans before a keyframe)


def check_run_folder(run_dir: Path) -> None:
    """RunFolderError unless `run_dir` holds the config.json and best.safetensors of a finished run."""
    for name in ("config.json", "best.safetensors"):
        if not (run_dir / name).is_file():
            raise RunFolderError(f"{run_dir}: no {name} (not a finished tp train run folder?)")


def load_run(run_dir: Path, frames: int, workers: int = 0) -> LoadedRun:
    """The run's model (config.json's "model", best.safetensors) and its first `frames` val keyframes."""
    from registry import ConfigError, RegistryError, first_error
    from tp_plugin import registries
    from tp_plugin.models.weights import CheckpointError, load_weights

    from .config import validate_train_config
    from .evaluate import val_frames
    from .trainer import TrainError

    check_run_folder(run_dir)
    config_path, best = run_dir / "config.json", run_dir / "best.safetensors"
    try:
        config = json.loads(config_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFolderError(f"{config_path}: cannot read it ({exc})") from None
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict) \
            or not isinstance(config.get("val_data"), dict):
        raise RunFolderError(f"{config_path}: a training config with 'model' and 'val_data' objects is needed")
    registries.load_builtins()
    try:
        past = validate_train_config(config).eval.past_scans  # what the run's own evaluation streamed
        model = registries.MODELS.build(config["model"])
        load_weights(model, best)
        loaded = val_frames(config, frames, workers=workers)
    except (RegistryError, ConfigError, TrainError, ValueError, TypeError) as exc:
        raise RunFolderError(f"{config_path}: {first_error(exc)}") from None
    except CheckpointError as exc:
        raise RunFolderError(first_error(exc)) from None
    return LoadedRun(model, loaded, past)


def calibrate_run(run_dir: Path, *, frames: int = 60, past_scans: int | None = None, floor: float = 0.05,
                  rounds: int | None = None, device: str = "cpu", workers: int = 0, out: Path | None = None,
                  report_path: Path | None = None, source: str | None = None,
                  progress: Callable[[str], None] | None = None) -> tuple[dict[str, Any], Any]:
    """Calibrate the run's best weights on its val split; write `out` (default RUN_DIR/calibrated.safetensors)
    and `report_path` (default RUN_DIR/calibration.json). Returns the report and the CalibrationResult.

    `past_scans` defaults to the run's eval.past_scans, `source` (the report's name for the weights) to the
    path of best.safetensors. Raises RunFolderError for a folder that cannot be read, ValueError for a model
    that cannot be calibrated on these frames.
    """
    from tp_plugin.eval.calibration import ROUNDS, calibrate, save_calibrated

    run = load_run(run_dir, frames, workers)
    source = source or str(run_dir / "best.safetensors")
    if progress is not None:
        progress(f"calibrating {source} on {len(run.frames)} val frame(s) ...")
    t0 = time.perf_counter()
    result = calibrate(run.model, run.frames, past_scans=run.past_scans if past_scans is None else past_scans,
                       floor=floor, rounds=ROUNDS if rounds is None else rounds, device=device, progress=progress)
    report = {"source": source, "split": "val", **result.to_json(),
              "seconds": round(time.perf_counter() - t0, 1)}
    save_calibrated(run.model, report, out or run_dir / CALIBRATED, report_path or run_dir / REPORT)
    return report, result

