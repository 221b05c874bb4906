"""Values derived in one place: the memory grid, the interpolation warp's grid, the preprocessing window.

Old configs (the study's runs, weights files written before) still load when their now-derived keys
agree with what the model derives, and are refused, key named, when they do not.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from registry import ConfigError, to_dict
from tp_plugin.models.detectors.timepillars_config import variant_config
from tp_plugin.models.motion import BilinearWarp
from tp_plugin.registries import MODELS, MOTION

ROOT = Path(__file__).resolve().parents[2]
STUDY = ROOT / "runs" / "study"
CELLS = {("tiny", "after_backbone"): 0.4, ("tiny", "before_backbone"): 0.2,
         ("lite-120m", "after_backbone"): 0.8, ("lite-120m", "before_backbone"): 0.4}
"""Memory-grid cells the old configs had to spell out: pillar cell x backbone output stride, or the pillar cell."""


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize(("preset", "placement"), sorted(CELLS))
def test_the_memory_grid_is_derived_once_and_the_warp_uses_it(preset, placement):
    from tp_plugin.models.detectors.timepillars_config import memory_grid_for

    cfg = variant_config(preset, "interpolation", placement)
    assert cfg["motion"] == {"type": "interpolation", "channels": cfg["memory"]["hidden_channels"]}
    validated = MODELS.validate({"type": "timepillars", **cfg})
    model = MODELS.build(cfg)
    enc = cfg["encoder"]
    grid = validated.memory_grid
    assert (grid.x_range, grid.y_range, grid.z_range) == (tuple(enc["x_range"]), tuple(enc["y_range"]),
                                                          tuple(enc["z_range"]))
    assert grid.cell_size == pytest.approx(CELLS[preset, placement], abs=1e-12)
    assert model.memory_grid == grid == memory_grid_for(model.grid, model.dense.backbone.stride, placement)
    assert model.dense.motion.grid == grid  # the warp's grid is the memory grid, z range included
    assert model.make_ego_map(None, 1).shape[2:] == (grid.nx, grid.ny) == model.zero_state(1).shape[2:]


def test_a_legacy_grid_equal_to_the_derived_one_loads_and_is_dropped():
    """What variant_config wrote before: x_range, y_range and cell_size of the memory grid."""
    new = variant_config("tiny", "interpolation")
    old = {**new, "motion": {**new["motion"], "x_range": [0.0, 25.6], "y_range": [-12.8, 12.8], "cell_size": 0.4}}
    assert MODELS.validate({"type": "timepillars", **old}) == MODELS.validate({"type": "timepillars", **new})
    model = MODELS.build(old)
    assert model.config["motion"] == {"type": "interpolation", "channels": 16}  # never written back
    assert MODELS.build(model.config).config == model.config


@pytest.mark.parametrize(("key", "value", "derived"), [
    ("x_range", [0.0, 120.0], "(0.0, 25.6)"), ("y_range", [-40.0, 40.0], "(-12.8, 12.8)"),
    ("cell_size", 0.2, "0.4"), ("cell_size", "0.4", "0.4")])
def test_a_legacy_grid_that_differs_is_refused_with_the_key_named(key, value, derived):
    cfg = variant_config("tiny", "interpolation")
    cfg["motion"][key] = value
    with pytest.raises(ConfigError) as info:
        MODELS.build(cfg)
    assert str(info.value) == (f"invalid config: model: motion.{key} ({value!r}) is no longer a setting: the "
                               f"interpolation warp works on the memory grid ({key} {derived}); drop motion.{key}")


def test_the_preprocessing_window_is_the_models_num_scans():
    cfg = variant_config("tiny", "preprocessing")
    assert cfg["motion"] == {"type": "preprocessing", "channels": 16}
    assert "num_scans" not in MOTION.get("preprocessing").config.model_fields
    model = MODELS.build({**cfg, "num_scans": 5})
    assert model.num_scans == 5 and model.state_kind == "window"
    points, mask = torch.rand(1, 64, 4) * 10, torch.ones(1, 64, dtype=torch.bool)
    state = None
    for _ in range(7):
        _, state = model.step(points, mask, torch.tensor([[1.0, 0, 0, 1, 0, 0]]), state)
    assert len(state.points) == 4  # a window of 5 scans: the current one and 4 kept


def test_motion_num_scans_that_is_not_the_window_is_refused():
    """The issue's case: `motion.num_scans = 7` validated and ran a 3-scan window."""
    cfg = variant_config("tiny", "preprocessing")
    with pytest.raises(ConfigError) as info:
        MODELS.build({**cfg, "motion": {**cfg["motion"], "num_scans": 7}})
    assert str(info.value) == ("invalid config: model: motion.num_scans (7) is no longer a setting: the preprocessing "
                               "window is the model's num_scans (num_scans 3); drop motion.num_scans")
    old = MODELS.build({**cfg, "motion": {**cfg["motion"], "num_scans": 3}})  # what the study wrote: agrees
    assert old.config == MODELS.build(cfg).config and "num_scans" not in old.config["motion"]


def test_unknown_motion_keys_are_still_refused():
    with pytest.raises(ConfigError, match=r"motion\.window: unknown key 'window'"):
        MODELS.build({**variant_config("tiny", "preprocessing"), "motion": {"type": "preprocessing", "window": 3}})
    with pytest.raises(ConfigError, match=r"motion\.z_range: unknown key 'z_range'"):
        MOTION.build({"type": "interpolation", "z_range": [-3.0, 5.0]})
    schema = json.dumps(MOTION.describe("interpolation")["schema"])
    assert "x_range" not in schema and "cell_size" not in schema


def test_a_bare_interpolation_warp_asks_for_its_grid():
    warp = MOTION.build({"type": "interpolation", "channels": 2})
    with pytest.raises(ValueError, match="BilinearWarp has no grid"):
        warp(torch.zeros(1, 2, 4, 4), torch.zeros(1, 8, 4, 4))
    model = MODELS.build(variant_config("tiny", "interpolation"))
    with pytest.raises(ValueError, match="not the model's memory grid"):
        BilinearWarp(16, model.grid).bind_grid(model.memory_grid)


def test_shipped_training_configs_validate():
    from tp_plugin.train.config import validate_train_config

    configs = sorted((ROOT / "tp_plugin" / "train" / "configs").glob("*.json"))
    assert len(configs) == 9
    for path in configs:
        validate_train_config(json.loads(path.read_text()))


def test_shipped_weights_configs_validate():
    """The index's resolved train configs and the config in each .safetensors file (whose bytes are pinned)."""
    from tp_plugin.models.weights import read_weights
    from tp_plugin.pretrained_index import read_index

    entries = read_index()
    assert len(entries) >= 3  # the three v1 weights and the v2 ones (tests/models/test_pretrained.py pins them)
    for entry in entries:
        preset = MODELS.validate({"type": entry.model, **MODELS.preset_config(entry.model, entry.preset)})
        assert MODELS.validate(entry.train_config["model"]) == preset, entry.name
        assert MODELS.validate(read_weights(entry.path).config) == preset, entry.name


@pytest.mark.skipif(not STUDY.is_dir(), reason="no study runs in this checkout (runs/ is not in git)")
def test_study_run_configs_still_validate_and_their_weights_load():
    from tp_plugin.models.weights import load_weights
    from tp_plugin.train.config import train_config_dict, validate_train_config

    checked = []
    for path in sorted(STUDY.glob("*/config.json")):
        raw = json.loads(path.read_text())
        model_cfg = train_config_dict(validate_train_config(raw))["model"]
        motion = raw["model"].get("motion", {})
        if {"x_range", "y_range", "cell_size", "num_scans"} & set(motion):  # written before the keys were dropped
            assert set(model_cfg["motion"]) == {"type", "channels"}
            weights = path.parent / "best.safetensors"
            if weights.is_file():  # its stored config has the old keys too
                load_weights(MODELS.build(model_cfg), weights)
            checked.append(path.parent.name)
    assert not checked or set(checked) <= {"abl_interpolation", "abl_preprocessing"}


def test_weights_saved_with_legacy_keys_load(tmp_path):
    from tp_plugin.models.weights import CheckpointError, load_weights, save_weights

    new = variant_config("tiny", "preprocessing")
    model = MODELS.build(new)
    model.config = {**to_dict(MODELS.validate({"type": "timepillars", **new})),
                    "motion": {"type": "preprocessing", "channels": 16, "num_scans": 3}}  # as written before
    path = save_weights(model, tmp_path / "old.safetensors")
    load_weights(MODELS.build(new), path)
    model.config = {**model.config, "motion": {"type": "preprocessing", "channels": 16, "num_scans": 4}}
    path = save_weights(model, tmp_path / "other.safetensors")
    with pytest.raises(CheckpointError, match=r"motion\.num_scans \(absent\) vs 4"):
        load_weights(MODELS.build(new), path)
