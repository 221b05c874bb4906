"""Shared fixtures of the data tests: the cheap `fast` synthetic world (32 beams, 450 columns)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tp_plugin.data.synthetic import SyntheticDataset
from tp_plugin.registries import DATASETS

# 3 real Ouster OS-1-128 scans with poses, shipped with the tests (BSD-3, notices beside them).
REAL_DRIVE = str(Path(__file__).resolve().parents[1] / "assets" / "real_lidar" / "os1_drive")


def fast_config(**overrides) -> dict:
    cfg = DATASETS.preset_config("synthetic", "fast")
    cfg.update(overrides)
    return cfg


@pytest.fixture(scope="session")
def fast_ds() -> SyntheticDataset:
    """The fast preset with 3 past scans (frames cost ~4 cheap scans)."""
    import tp_plugin.data  # noqa: F401  (registers "synthetic")

    return DATASETS.build(fast_config(num_past=3, num_frames=50))
