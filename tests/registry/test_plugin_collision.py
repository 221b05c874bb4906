"""A plugin that offers a built-in's name (`pointpillars`, from the broken fixture distribution, installed for
real): it is refused and reported, and the built-in keeps working in the library and on the command line."""

from __future__ import annotations

import json
import sys

from tp_plugin.cli.main import main
from tp_plugin.models.detectors.pointpillars import build_pointpillars
from tp_plugin.registries import MODELS, load_builtins


def test_builtin_wins_over_a_plugin_of_the_same_name(with_broken_plugin):
    load_builtins()
    entry = MODELS.get("pointpillars")
    assert entry.builder is build_pointpillars and entry.source is None
    model = MODELS.build(MODELS.preset_config("pointpillars", "tiny"))
    assert type(model).__name__ == "PointPillars"
    assert "tp_broken_plugin.ok" not in sys.modules  # the clashing plugin is never imported
    error = {p.name: p.error for p in MODELS.plugins()}["pointpillars"]
    assert error.startswith("refused: the name clashes with the built-in model 'pointpillars'")
    assert "build_pointpillars" in error  # names both sides: the plugin's row, the built-in's builder


def test_tp_show_build_and_list_with_the_clashing_plugin_installed(with_broken_plugin, tmp_path, capsys):
    assert main(["show", "pointpillars", "--preset", "tiny"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["type"] == "pointpillars" and shown["n_points"] == 16_384
    config = tmp_path / "pp.json"
    config.write_text(json.dumps(shown))
    assert main(["build", str(config)]) == 0
    assert capsys.readouterr().out.startswith("built pointpillars: ")
    assert main(["list"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.split()[:1] == ["pointpillars"]]
    assert len(lines) == 2, lines
    assert "plugin from tp-broken-plugin 0.0.1" in lines[0] and "ERROR: refused: the name clashes" in lines[0]
    assert "built-in [presets: lite-120m, tiny, zod-120m]" in lines[1]
    assert main(["list", "--json"]) == 0
    rows = [row for row in json.loads(capsys.readouterr().out) if row["name"] == "pointpillars"]
    assert [row["plugin"] for row in rows] == [True, False] and rows[1]["error"] is None
