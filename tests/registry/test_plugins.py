"""Entry-point plugins, installed for real as distributions and found through importlib.metadata."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from registry import PluginLoadError
from tp_plugin.cli.main import main
from tp_plugin.models.protocol import FrameBatch
from tp_plugin.registries import MODELS, load_builtins


def test_fixture_plugin_is_listed_without_import_and_builds(with_plugin):
    load_builtins()
    names = MODELS.list()
    assert {"fixture_bev_net", "fixture_builder_only", "pointpillars", "timepillars"} <= set(names)
    assert "tp_fixture_plugin.models" not in sys.modules  # listing imports nothing
    info = {p.name: p for p in MODELS.plugins()}["fixture_bev_net"]
    assert (info.distribution, info.version, info.loaded) == ("tp-fixture-plugin", "1.2.3", False)

    model = MODELS.build({"type": "fixture_bev_net", "hidden": [4, 4, 4]})
    assert "tp_fixture_plugin.models" in sys.modules
    points, mask = torch.zeros(1, 1024, 4), torch.zeros(1, 1024, dtype=torch.bool)
    out = model.forward_train(FrameBatch(points, mask))
    assert out.heads[0].cls_logits.shape == (1, 4, 16, 16) and model.state_kind == "none"
    assert model.config == {"type": "fixture_bev_net", "channels": 8, "hidden": [4, 4, 4], "n_points": 1024}
    assert MODELS.build(model.config).config == model.config
    desc = MODELS.describe("fixture_bev_net")
    assert desc["source"] == "tp-fixture-plugin" and desc["version"] == "1.2.3"
    assert MODELS.preset_config("fixture_bev_net", "wide")["hidden"] == [16, 32, 64]


def test_plugin_given_as_bare_builder(with_plugin):
    model = MODELS.build({"type": "fixture_builder_only", "width": 3})
    assert model.encoder.out_channels == 3
    assert MODELS.describe("fixture_builder_only")["summary"].startswith("Fixture plugin given as a bare builder")


def test_plugin_model_without_the_detector_contract_is_refused_naming_the_members(with_plugin):
    with pytest.raises(PluginLoadError) as info:
        MODELS.get("fixture_not_a_detector")
    msg = str(info.value)
    assert "fixture_not_a_detector" in msg and "tp-fixture-plugin" in msg
    assert "missing state_kind, grid, head_grid, prepare, forward_train, step, zero_state, aux_loss" in msg
    errors = {p.name: p.error for p in MODELS.plugins()}
    assert "detector contract" in errors["fixture_not_a_detector"]
    MODELS.build({"type": "fixture_builder_only"})  # the other plugins and the built-ins are unaffected


def test_built_object_without_the_contract_is_refused_at_build():
    from registry import ConfigModel, ContractError, Entry, Registry
    from tp_plugin.models.protocol import check_detector, check_detector_entry

    class Cfg(ConfigModel):
        width: int = 2

    def unannotated(cfg: Cfg):  # no return annotation: only the built object can be checked
        return torch.nn.Conv2d(cfg.width, cfg.width, 1)

    reg = Registry("model", check_entry=check_detector_entry, check_built=check_detector)
    reg.add(Entry("bare", unannotated, Cfg))
    with pytest.raises(ContractError, match=r"model 'bare' is refused: .*missing encoder, dense, n_points"):
        reg.build({"type": "bare"})


def test_plugin_typo_is_a_config_error_with_suggestion(with_plugin):
    with pytest.raises(Exception, match=r"model\.hiden: unknown key 'hiden' \(did you mean 'hidden'\?\)"):
        MODELS.build({"type": "fixture_bev_net", "hiden": [4]})


def test_plugin_disappears_after_refresh_without_it(plugin_site):
    assert "fixture_bev_net" not in MODELS.list()


def test_broken_plugins_are_reported_and_never_break_builtins(with_broken_plugin):
    load_builtins()
    names = MODELS.list()  # listing works although a plugin cannot import
    assert "broken_import" in names and "timepillars" in names
    with pytest.raises(PluginLoadError) as info:
        MODELS.build({"type": "broken_import"})
    msg = str(info.value)
    assert "broken_import" in msg and "tp-broken-plugin" in msg and "needs a package that is not installed" in msg
    with pytest.raises(PluginLoadError, match="must name an Entry or a builder"):
        MODELS.get("not_an_entry")
    errors = {p.name: p.error for p in MODELS.plugins()}
    assert "needs a package" in errors["broken_import"]
    assert "clashes with the built-in" in errors["pointpillars"]
    assert MODELS.get("pointpillars").source is None  # the clashing plugin is refused, the built-in is used
    MODELS.build(MODELS.preset_config("timepillars", "tiny"))  # other built-ins unaffected


def test_tp_list_shows_builtins_and_plugin_in_a_subprocess(plugin_site, tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(plugin_site), os.environ.get("PYTHONPATH", "")]))
    tp = Path(sys.executable).with_name("tp")
    done = subprocess.run([str(tp), "list", "--json"], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = {row["name"]: row for row in json.loads(done.stdout)}
    assert rows["fixture_bev_net"]["plugin"] and rows["fixture_bev_net"]["source"] == "tp-fixture-plugin"
    assert not rows["pointpillars"]["plugin"] and rows["pointpillars"]["presets"] == ["lite-120m", "tiny", "zod-120m"]
    text = subprocess.run([str(tp), "list"], capture_output=True, text=True, env=env, timeout=300).stdout
    assert "fixture_bev_net" in text and "plugin from tp-fixture-plugin 1.2.3" in text


def test_tp_list_in_process_reports_broken_plugin(with_broken_plugin, capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "broken_import" in out and "ERROR" in out
