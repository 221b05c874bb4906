"""`tp list`, `tp show` and `tp build` from the command line: output and exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tp_plugin.cli.main import main
from tp_plugin.registries import MODELS, load_builtins

BUILTINS = ("mf_pointpillars", "pointpillars", "timepillars")


def test_list_shows_builtins_with_presets(capsys):
    assert main(["list", "--json"]) == 0
    rows = {row["name"]: row for row in json.loads(capsys.readouterr().out)}
    for name in BUILTINS:
        extra = ["lite-120m-skip"] if name == "timepillars" else []  # the head reading the backbone too
        assert not rows[name]["plugin"] and rows[name]["presets"] == ["lite-120m", *extra, "tiny", "zod-120m"]
    assert main(["list", "--all"]) == 0
    out = capsys.readouterr().out
    assert "backbones:" in out and "pointpillars_backbone" in out and "datasets:" in out and "synthetic" in out


def test_list_pattern(capsys):
    assert main(["list", "time*", "--json"]) == 0
    assert [row["name"] for row in json.loads(capsys.readouterr().out)] == ["timepillars"]


@pytest.mark.parametrize("name", BUILTINS)
def test_show_prints_the_preset_config_that_builds(name, capsys):
    assert main(["show", name, "--preset", "tiny"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    load_builtins()
    assert cfg == MODELS.preset_config(name, "tiny") and cfg["type"] == name
    assert MODELS.build(cfg).config == cfg


def test_show_schema_forbids_extra_keys(capsys):
    assert main(["show", "pointpillars", "--schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert schema["additionalProperties"] is False and "backbone" in schema["properties"]


def test_build_prints_parameter_count(tmp_path, capsys):
    load_builtins()
    cfg = MODELS.preset_config("pointpillars", "tiny")
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps(cfg))
    assert main(["build", str(path)]) == 0
    expected = sum(p.numel() for p in MODELS.build(cfg).parameters())
    assert f"{expected:,} parameters" in capsys.readouterr().out


def _one_line_error(capsys, argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    return err


def test_nested_typo_fails_with_path_and_suggestion(tmp_path, capsys):
    load_builtins()
    cfg = MODELS.preset_config("timepillars", "tiny")
    cfg["backbone"]["layer_num"] = cfg["backbone"].pop("layer_nums")
    path = tmp_path / "typo.json"
    path.write_text(json.dumps(cfg))
    err = _one_line_error(capsys, ["build", str(path)])
    # exactly one issue: the cross-field checks must not complain about defaults standing in for the typo
    assert err == ("tp build: error: invalid config: "
                   "model.backbone.layer_num: unknown key 'layer_num' (did you mean 'layer_nums'?)")


def test_bad_inputs_exit_2_with_one_line(tmp_path, capsys):
    assert "no such file" in _one_line_error(capsys, ["build", str(tmp_path / "missing.json")])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert "not valid JSON" in _one_line_error(capsys, ["build", str(bad)])
    bad.write_text(json.dumps({"type": "pointpilars"}))
    assert "did you mean 'pointpillars'" in _one_line_error(capsys, ["build", str(bad)])
    assert "did you mean 'timepillars'" in _one_line_error(capsys, ["show", "timepilars"])
    assert "did you mean 'tiny'" in _one_line_error(capsys, ["show", "pointpillars", "--preset", "tin"])
    assert "not allowed with" in _one_line_error(capsys, ["show", "pointpillars", "--preset", "tiny", "--schema"])
    assert "invalid choice" in _one_line_error(capsys, ["frobnicate"])


def test_real_console_script_exit_codes(tmp_path):
    tp = str(Path(sys.executable).with_name("tp"))
    ok = subprocess.run([tp, "show", "pointpillars", "--preset", "tiny"], capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0 and json.loads(ok.stdout)["type"] == "pointpillars"
    bad = subprocess.run([tp, "build", str(tmp_path / "nope.json")], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "no such file" in bad.stderr


def test_build_refuses_hostile_files_with_one_line(tmp_path, capsys):
    folder = tmp_path / "cfg.json"
    folder.mkdir()
    assert "is a directory" in _one_line_error(capsys, ["build", str(folder)])
    bad = tmp_path / "bad.json"
    for text, words in [
        ('{"type": "pointpillars", "n_points": NaN}', "model.n_points: Input should be a finite number"),
        ('{"type": "pointpillars", "encoder": {"type": "dynamic_pillars", "cell_size": Infinity}}',
         "model.encoder.cell_size: Input should be a finite number"),
        ('{"type": "pointpillars", "n_points": true}', "model.n_points: expected a number, not a boolean"),
        ('{"type": ["pointpillars"]}', "model.type: must be a string naming a model, got list"),
        ("[]", "expected a mapping with a 'type' key"),
    ]:
        bad.write_text(text)
        assert words in _one_line_error(capsys, ["build", str(bad)]), text
