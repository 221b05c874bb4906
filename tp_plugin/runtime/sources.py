"""Scan streams for the runtime and the demo: a sequence of the synthetic world.

Recorded drives (`tp run --scans FOLDER`) are read by tp_plugin.data.drive.RecordedDrive, which
also moves sensor-frame scans into the ego frame.
"""

from __future__ import annotations

from tp_plugin.data.types import BevGrid, Sequence


def synthetic_sequence(num_scans: int, seed: int = 0, grid: BevGrid | None = None, preset: str = "fast",
                       index: int = 0, split: str = "val") -> Sequence:
    """`num_scans` consecutive scans (10 Hz) of one scene of the synthetic world, boxes annotated in `grid`.

    The `fast` preset (a 32-beam LiDAR) suits tiny models and tests; `paper` gives 100k-200k points.
    """
    from tp_plugin.registries import DATASETS, load_builtins

    load_builtins()
    import tp_plugin.data.synthetic  # noqa: F401  (registers the "synthetic" dataset)

    cfg = {**DATASETS.preset_config("synthetic", preset), "seed": seed, "split": split}
    if grid is not None:
        cfg.update(x_range=list(grid.x_range), y_range=list(grid.y_range))
    return DATASETS.build(cfg).sequence(index, num_scans)
