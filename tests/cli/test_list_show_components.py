"""`tp list --all` headings and JSON shape; `tp show` for every component it lists; expanded `--schema`."""

from __future__ import annotations

import json
from typing import Any

import pytest

from tp_plugin.cli.main import main
from tp_plugin.registries import DATASETS, MODELS, MOTION, load_builtins


def _json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> Any:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_list_all_headings_are_plain_words(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list", "--all"]) == 0
    headings = [line for line in capsys.readouterr().out.splitlines() if not line.startswith(" ")]
    assert headings == ["models:", "encoders:", "backbones:", "memory:", "motion:", "heads:", "datasets:", "scenes:"]


def test_list_json_has_one_shape_with_and_without_all(capsys: pytest.CaptureFixture[str]) -> None:
    models = _json(capsys, ["list", "--json"])
    every = _json(capsys, ["list", "--all", "--json"])
    assert isinstance(models, list) and isinstance(every, list)
    assert {row["kind"] for row in models} == {"model"}
    assert [row for row in every if row["kind"] == "model"] == models
    assert {(row["kind"], row["name"]) for row in every} >= {("dataset", "synthetic"), ("dataset", "zod"),
                                                              ("memory", "convgru"), ("motion", "conv")}
    assert set(every[0]) == set(models[0])


def test_show_prints_every_listed_component(capsys: pytest.CaptureFixture[str]) -> None:
    load_builtins()
    for row in _json(capsys, ["list", "--all", "--json"]):
        if row["plugin"]:
            continue
        cfg = _json(capsys, ["show", row["name"], "--kind", row["kind"]])
        assert cfg["type"] == row["name"]
        if row["kind"] != "model":  # a name only one registry has needs no --kind
            assert _json(capsys, ["show", row["name"]]) == cfg
    assert _json(capsys, ["show", "synthetic", "--preset", "fast"]) == DATASETS.preset_config("synthetic", "fast")
    assert _json(capsys, ["show", "conv"]) == MOTION.default_config("conv")
    schema = _json(capsys, ["show", "interpolation", "--schema"])
    assert schema["properties"]["type"] == {"const": "interpolation", "description": "the motion type"}


def test_show_unknown_or_wrong_kind_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["show", "synthtic"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "did you mean 'synthetic' (dataset)" in err
    assert main(["show", "conv", "--kind", "head"]) == 2
    assert "unknown head type 'conv'" in capsys.readouterr().err


def test_schema_expands_nested_components(capsys: pytest.CaptureFixture[str]) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    load_builtins()
    schema = _json(capsys, ["show", "timepillars", "--schema"])
    jsonschema.Draft202012Validator.check_schema(schema)
    motion = schema["properties"]["motion"]
    assert [ref["$ref"] for ref in motion["oneOf"]] == [f"#/$defs/motion.{n}" for n in MOTION.list()]
    assert "max_shift_cells" in schema["$defs"]["motion.conv"]["properties"]
    cfg = MODELS.preset_config("timepillars", "tiny")
    jsonschema.validate(cfg, schema)
    cfg["motion"] = MOTION.default_config("interpolation")
    jsonschema.validate(cfg, schema)
    cfg["backbone"]["layer_num"] = cfg["backbone"].pop("layer_nums")  # a typo inside a nested component
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(cfg, schema)
    cfg = MODELS.preset_config("timepillars", "tiny")
    cfg["motion"] = {"type": "warp"}  # no such motion type
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(cfg, schema)


def test_schema_of_a_component_with_its_own_definitions(capsys: pytest.CaptureFixture[str]) -> None:
    """A nested component whose schema has pydantic $defs keeps them, renamed under its kind and name."""
    jsonschema = pytest.importorskip("jsonschema")
    from pydantic import BaseModel

    from registry import Component, ConfigModel, Registry
    from tp_plugin.cli.show import expanded_schema

    inner = Registry("sensor")

    class Beam(BaseModel):
        count: int = 2

    class LidarCfg(ConfigModel):
        beam: Beam = Beam()

    class RigCfg(ConfigModel):
        sensor: Component[LidarCfg, inner] = {"type": "lidar"}

    inner.register("lidar", config=LidarCfg)(lambda cfg: cfg)
    outer = Registry("rig")
    outer.register("car", config=RigCfg)(lambda cfg: cfg)
    schema = expanded_schema(outer, "car")
    assert set(schema["$defs"]) == {"sensor.lidar", "sensor.lidar.Beam"}
    assert schema["$defs"]["sensor.lidar"]["properties"]["beam"]["$ref"] == "#/$defs/sensor.lidar.Beam"
    jsonschema.validate({"type": "car", "sensor": {"type": "lidar", "beam": {"count": 3}}}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"type": "car", "sensor": {"type": "lidar", "beam": {"count": "many"}}}, schema)
