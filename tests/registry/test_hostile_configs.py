"""Hostile model configs from a file, as a new user writes them: refused at validation by `tp build` and
`tp export` with one line that names what is wrong (a grid or N_t too large for memory, a quoted number,
a TimePillars grid that no motion reach can cover)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from registry import ConfigError
from tp_plugin.cli.main import main
from tp_plugin.registries import MODELS, load_builtins

HUGE_GRID = {"type": "dynamic_pillars", "x_range": [0, 20000], "y_range": [-10000, 10000], "cell_size": 0.2}


def _file(tmp_path: Path, cfg: dict, name: str = "cfg.json") -> str:
    path = tmp_path / name
    path.write_text(json.dumps(cfg))
    return str(path)


def _one_line_error(capsys: pytest.CaptureFixture[str], command: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"tp {command}: error: invalid config: ") and len(err.splitlines()) == 1, err
    return err


def test_pointpillars_grid_of_100000_x_100000_cells_is_refused_with_the_memory_it_needs(tmp_path, capsys):
    config = _file(tmp_path, {"type": "pointpillars", "encoder": HUGE_GRID})
    assert main(["build", config]) == 2
    err = _one_line_error(capsys, "build")
    assert "model.encoder: the pillar grid of 100000 x 100000 cells" in err
    assert "BEV canvas of 1 x 64 x 100000 x 100000 float32 values (2.3 TiB)" in err
    assert "2^31 - 1 values per tensor" in err
    out = tmp_path / "export"
    assert main(["export", "pointpillars", "--config", config, "--out", str(out)]) == 2  # before any allocation
    assert "the pillar grid of 100000 x 100000 cells" in _one_line_error(capsys, "export")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cfg.json"]


def test_n_points_of_10_to_the_12_is_refused_with_the_memory_it_needs(tmp_path, capsys):
    assert main(["build", _file(tmp_path, {"type": "pointpillars", "n_points": 10**12})]) == 2
    err = _one_line_error(capsys, "build")
    assert "model: n_points (1,000,000,000,000) is too large" in err
    assert "encoded point features of 1 x 64 x 1000000000000 float32 values (232.8 TiB)" in err
    assert main(["build", _file(tmp_path, {"type": "pointpillars", "n_points": 1e12})]) == 2  # JSON's float
    assert "model.n_points: expected an integer, not a float" in _one_line_error(capsys, "build")


def test_the_budget_is_one_tensor_of_2_31_minus_1_elements_and_every_preset_fits_it():
    from tp_plugin.models.budget import MAX_TENSOR_ELEMENTS, over_budget

    assert over_budget([("a", (1, MAX_TENSOR_ELEMENTS))]) is None
    assert over_budget([("a", (1, 8)), ("b", (2, 2**29)), ("c", (1, 2**31))]) == ("c", (1, 2**31))
    load_builtins()
    for name in ("pointpillars", "mf_pointpillars", "timepillars"):
        for preset in ("tiny", "lite-120m", "zod-120m"):
            MODELS.validate(MODELS.preset_config(name, preset))
    backbone_heavy = MODELS.preset_config("pointpillars", "zod-120m")  # canvas fits, backbone output does not
    backbone_heavy["encoder"].update(x_range=[0.0, 1200.0], y_range=[-400.0, 400.0])
    with pytest.raises(ConfigError, match=r"model: the pillar grid of 6000 x 4000 cells .* too large for the "
                                          r"backbone: its backbone output of 1 x 384 x 3000 x 2000 float32"):
        MODELS.validate(backbone_heavy)


def test_a_quoted_number_in_a_config_file_is_refused(tmp_path, capsys):
    quoted = {"type": "pointpillars", "encoder": {"type": "dynamic_pillars", "cell_size": "0.2"}}
    assert main(["build", _file(tmp_path, quoted)]) == 2
    err = _one_line_error(capsys, "build")
    assert err.endswith("model.encoder.cell_size: expected a number, not a string (got '0.2')")
    listed = {"type": "pointpillars", "backbone": {"type": "pointpillars_backbone", "layer_nums": [3, "5", 5]}}
    assert main(["build", _file(tmp_path, listed)]) == 2
    assert "model.backbone.layer_nums: expected an integer, not a string" in _one_line_error(capsys, "build")
    as_float = {"type": "pointpillars", "encoder": {"type": "dynamic_pillars", "out_channels": 64.0}}
    assert main(["build", _file(tmp_path, as_float)]) == 2
    assert "model.encoder.out_channels: expected an integer, not a float (got 64.0)" in \
        _one_line_error(capsys, "build")
    ints_for_floats = {"type": "pointpillars", "encoder": {"type": "dynamic_pillars", "x_range": [0, 120],
                                                          "y_range": [-40, 40], "cell_size": 1}}
    assert main(["build", _file(tmp_path, ints_for_floats)]) == 0  # an integer is a valid float
    capsys.readouterr()


def test_a_quoted_number_in_a_training_config_is_refused():
    from tp_plugin.train.config import resolve_config_path, validate_train_config

    cfg = json.loads(resolve_config_path("pointpillars-tiny").read_text())
    validate_train_config(cfg)
    cfg["optim"] = {"lr": "2e-3"}
    with pytest.raises(ConfigError, match=r"optim\.lr: expected a number, not a string \(got '2e-3'\)"):
        validate_train_config(cfg)


def test_huge_timepillars_grid_is_blamed_on_the_grid_not_on_the_motion_reach(tmp_path, capsys):
    assert main(["build", _file(tmp_path, {"type": "timepillars", "encoder": HUGE_GRID})]) == 2
    err = _one_line_error(capsys, "build")
    assert err.startswith("tp build: error: invalid config: model.encoder: the pillar grid of 100000 x 100000")
    assert "max_shift_cells" not in err
    wide = {"type": "timepillars", "encoder": {"type": "dynamic_pillars", "x_range": [0, 400], "y_range": [-200, 200]}}
    assert main(["build", _file(tmp_path, wide)]) == 2  # fits in memory, needs a longer reach
    assert "model: the memory grid of 1000 x 1000 cells (x_range (0.0, 400.0), y_range (-200.0, 200.0), 0.4 m " \
           "cells) needs motion.max_shift_cells >= 32 to cover the ZOD-like motion, got 11" in \
           _one_line_error(capsys, "build")
    fine = {"type": "timepillars", "encoder": {"type": "dynamic_pillars", "cell_size": 0.025}}
    assert main(["build", _file(tmp_path, fine)]) == 2  # 4800 x 3200 fits; no reach (<= 64 cells) covers it
    err = _one_line_error(capsys, "build")
    assert "model: the memory grid of 2400 x 1600 cells" in err and "beyond the largest reach of 64 cells" in err
