"""The synthetic dataset's config: registry entry, presets, round trips and clear validation errors."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

import tp_plugin.data  # noqa: F401  (registers "synthetic")
from registry import ConfigError
from tp_plugin.data.synthetic import LidarConfig, SyntheticConfig, SyntheticDataset
from tp_plugin.registries import DATASETS


def test_registered_with_presets_and_round_trip():
    assert "synthetic" in DATASETS.list()
    info = DATASETS.describe("synthetic")
    assert set(info["presets"]) >= {"fast", "paper"}
    ds = DATASETS.build({"type": "synthetic", "num_frames": 7, "split": "val"})
    assert isinstance(ds, SyntheticDataset) and len(ds) == 7
    again = DATASETS.build(json.loads(json.dumps(ds.config)))
    assert again.config == ds.config
    fast = DATASETS.preset_config("synthetic", "fast")
    assert fast["lidar"]["beams"] < DATASETS.default_config("synthetic")["lidar"]["beams"]


def test_paper_like_defaults():
    cfg = SyntheticConfig()
    assert cfg.num_past == 10 and cfg.scan_period == pytest.approx(0.1)
    assert cfg.x_range == (0.0, 120.0) and cfg.y_range == (-40.0, 40.0)
    assert cfg.lidar.beams == 128 and cfg.lidar.max_range == pytest.approx(250.0)
    assert cfg.lidar.columns == 1800


@pytest.mark.parametrize(
    ("override", "path", "words"),
    [
        ({"lidar": {"max_range": -5}}, "dataset.lidar.max_range", "greater than 0"),
        ({"lidar": {"beams": 0}}, "dataset.lidar.beams", "greater than 0"),
        ({"lidar": {"vertical_fov": [10, -10]}}, "dataset.lidar", "low < high"),
        ({"lidar": {"min_range": 300}}, "dataset.lidar", "below max_range"),
        ({"lidar": {"azimuth_resolution": 0}}, "dataset.lidar.azimuth_resolution", "greater than 0"),
        ({"lidar": {"dropout": 1.0}}, "dataset.lidar.dropout", "less than 1"),
        ({"x_range": [50, 0]}, "dataset", "x_range"),
        ({"num_frames": 0}, "dataset.num_frames", "greater than 0"),
        ({"split": "training"}, "dataset.split", "'train', 'val' or 'test'"),
        ({"num_pasts": 3}, "dataset.num_pasts", "did you mean 'num_past'"),
        ({"lidar": {"beam": 3}}, "dataset.lidar.beam", "did you mean 'beams'"),
    ],
)
def test_invalid_configs_fail_with_clear_messages(override, path, words):
    with pytest.raises(ConfigError) as info:
        DATASETS.build({"type": "synthetic", **override})
    text = str(info.value)
    assert path in text and words in text, text


def test_direct_constructor_validates_too():
    with pytest.raises(ValidationError, match="greater than 0"):
        SyntheticDataset(0)
    with pytest.raises(ValidationError, match="focus_fov"):
        SyntheticDataset(3, lidar=LidarConfig(vertical_fov=(-10.0, 10.0), focus_fov=(-20.0, 0.0)))
