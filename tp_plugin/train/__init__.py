"""Training: targets on the head grid, losses, the render cache and augmentation, the recurrent
training cycle, checkpoints, the trainer loop behind `tp train`, and torchrun DDP.

    from tp_plugin.train import train
    result = train({"model": {...}, "steps": 100}, "runs/my-run")      # or resume=True

Submodules: config (TrainConfig, --set overrides), targets, losses, render_cache, augment, sampling,
batches (dataset + collate), setup (optimiser, schedule, freezing, DDP), evaluate, calibrate (a
finished run's score calibration), checkpoint, trainer (the loop), plots.
"""

from __future__ import annotations

from tp_plugin._lazy import lazy_exports

_EXPORTS = {
    "train": "trainer",
    "TrainError": "trainer",
    "TrainConfig": "config",
    "validate_train_config": "config",
    "apply_overrides": "config",
    "assign_targets": "targets",
    "HeadTargets": "targets",
    "detection_loss": "losses",
    "LossConfig": "losses",
    "RenderCache": "render_cache",
    "augment_frame": "augment",
    "save_checkpoint": "checkpoint",
    "load_checkpoint": "checkpoint",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
