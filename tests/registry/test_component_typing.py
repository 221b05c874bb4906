"""`Component[ConfigClass, REGISTRY]`: a type checker sees the config class, validation stays the registry's."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from pydantic import Field

from registry import Component, ConfigModel, Registry
from registry.config import component_fields, to_dict

ROOT = Path(__file__).resolve().parents[2]

SNIPPET = '''
from pydantic import Field

from registry import Component, ConfigModel, Registry

BACKBONES = Registry("backbone")


class BackboneConfig(ConfigModel):
    channels: int = 64


class DetectorConfig(ConfigModel):
    backbone: Component[BackboneConfig, BACKBONES] = Field(default={"type": "second"}, validate_default=True)
    n_points: int = 1000


cfg = DetectorConfig()
reveal_type(cfg.backbone)
reveal_type(cfg.backbone.channels)
DetectorConfig(backbone=BackboneConfig(channels=8), n_points=5)
'''


def _mypy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, source: str, *config: str) -> tuple[str, int]:
    api = pytest.importorskip("mypy.api")
    path = tmp_path / "snippet.py"
    path.write_text(source)
    monkeypatch.setenv("MYPYPATH", str(ROOT))  # `registry` from this checkout (mypy cannot see the editable install)
    out, err, status = api.run([*config, "--cache-dir", str(tmp_path / "cache"), "--no-error-summary",
                                "--show-error-codes", str(path)])
    return out + err, status


@pytest.mark.parametrize("config", [["--config-file", str(ROOT / "pyproject.toml")], ["--config-file", ""]],
                         ids=["project-settings", "mypy-defaults"])
def test_mypy_sees_the_config_class_of_a_component_field(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                          config: list[str]) -> None:
    """With the project's mypy settings (pydantic's plugin) and with mypy's plain defaults: the field is the
    config class, its default dict is accepted, and a wrong use of the config is an error."""
    out, status = _mypy(tmp_path, monkeypatch, SNIPPET + "cfg.backbone.no_such_field\n", *config)
    assert 'Revealed type is "snippet.BackboneConfig"' in out, out
    assert re.search(r'Revealed type is "(builtins\.)?int"', out), out
    errors = [line for line in out.splitlines() if ": error:" in line]
    assert len(errors) == 1 and '"BackboneConfig" has no attribute "no_such_field"' in errors[0], out
    assert status == 1, out


# -- run time: unchanged, the registry validates and returns its own class ----------------------
@pytest.fixture
def backbones() -> tuple[Registry, type[ConfigModel], type[ConfigModel]]:
    reg = Registry("backbone")

    class BackboneConfig(ConfigModel):
        channels: int = Field(64, gt=0)

    class OtherConfig(ConfigModel):  # not a BackboneConfig: the annotation is not checked at run time
        width: int = 3

    reg.register("second", config=BackboneConfig)(lambda cfg: cfg)
    reg.register("other", config=OtherConfig)(lambda cfg: cfg)
    return reg, BackboneConfig, OtherConfig


def test_runtime_validation_returns_the_registry_class(backbones) -> None:
    reg, backbone_config, other_config = backbones

    class DetectorConfig(ConfigModel):
        backbone: Component[backbone_config, reg] = Field(default={"type": "second"}, validate_default=True)

    default = DetectorConfig()
    assert type(default.backbone) is backbone_config and default.backbone.type_name == "second"
    other = DetectorConfig.model_validate({"backbone": {"type": "other", "width": 5}})
    assert type(other.backbone) is other_config and other.backbone.width == 5
    assert to_dict(other) == {"backbone": {"type": "other", "width": 5}}
    with pytest.raises(ValueError, match="channels"):
        DetectorConfig.model_validate({"backbone": {"type": "second", "channels": 0}})
    assert component_fields(DetectorConfig) == {"backbone": reg}
    marker = next(m for m in DetectorConfig.model_fields["backbone"].metadata if hasattr(m, "config_type"))
    assert marker.config_type is backbone_config
    schema = DetectorConfig.model_json_schema()["properties"]["backbone"]
    assert schema["required"] == ["type"] and schema["default"] == {"type": "second"}


def test_the_registry_only_form_still_works_at_run_time(backbones) -> None:
    """`Component[REGISTRY]` (before the config class was named) validates the same, as a ConfigModel."""
    reg, backbone_config, _ = backbones

    class DetectorConfig(ConfigModel):
        backbone: Component[reg] = {"type": "second", "channels": 8}

    assert type(DetectorConfig().backbone) is backbone_config
    marker = next(m for m in DetectorConfig.model_fields["backbone"].metadata if hasattr(m, "config_type"))
    assert marker.config_type is ConfigModel
    with pytest.raises(TypeError, match="two arguments"):
        Component[backbone_config, reg, reg]


def test_the_builtin_component_fields_hold_the_registry_classes() -> None:
    """The project's own fields: what mypy is told is what the registries return for the built-ins."""
    pytest.importorskip("torch")
    from tp_plugin.models.backbone import PointPillarsBackboneConfig
    from tp_plugin.models.motion import ConvMotionConfig, InterpolationMotionConfig
    from tp_plugin.registries import MODELS

    cfg = MODELS.validate({"type": "timepillars"})
    assert isinstance(cfg.backbone, PointPillarsBackboneConfig) and isinstance(cfg.motion, ConvMotionConfig)
    variant = MODELS.validate({"type": "timepillars", "motion": {"type": "interpolation"}})
    assert isinstance(variant.motion, InterpolationMotionConfig)
