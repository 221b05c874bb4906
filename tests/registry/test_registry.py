"""The generic registry on its own, with registries made in the test (no torch, no built-ins)."""

from __future__ import annotations

import copy
import json

import pytest
from pydantic import Field

from registry import (
    Component,
    ConfigError,
    ConfigModel,
    DuplicateEntryError,
    Entry,
    Registry,
    UnknownEntryError,
)


class Thing:
    def __init__(self, **kw):
        self.kw = kw


@pytest.fixture
def regs():
    backbones = Registry("backbone")
    models = Registry("model")

    class BackboneConfig(ConfigModel):
        layer_nums: list[int] = [3, 5, 5]
        channels: int = Field(64, gt=0)

    @backbones.register("second", config=BackboneConfig, summary="A SECOND-style backbone")
    def build_second(cfg: BackboneConfig) -> Thing:
        return Thing(layer_nums=list(cfg.layer_nums), channels=cfg.channels)

    class GridConfig(ConfigModel):
        cell_size: float = Field(0.2, gt=0)

    class DetConfig(ConfigModel):
        backbone: Component[BackboneConfig, backbones] = Field(default={"type": "second"}, validate_default=True)
        grid: GridConfig = GridConfig()
        num_points: int = 1000

    @models.register("det", config=DetConfig, presets={"tiny": {"num_points": 10, "backbone": {"channels": 8}}})
    def build_det(cfg: DetConfig) -> Thing:
        """A detector for tests."""
        return Thing(backbone=backbones.build(cfg.backbone), grid=cfg.grid.cell_size, n=cfg.num_points)

    return backbones, models


def test_build_fills_defaults_and_round_trips_through_json(regs):
    _, models = regs
    obj = models.build({"type": "det", "num_points": 5})
    assert obj.kw["n"] == 5 and obj.kw["backbone"].kw == {"layer_nums": [3, 5, 5], "channels": 64}
    assert obj.config == {
        "type": "det",
        "backbone": {"type": "second", "layer_nums": [3, 5, 5], "channels": 64},
        "grid": {"cell_size": 0.2},
        "num_points": 5,
    }
    again = models.build(json.loads(json.dumps(obj.config)))
    assert again.config == obj.config and again.kw["backbone"].kw == obj.kw["backbone"].kw


def test_caller_dict_is_never_mutated(regs):
    _, models = regs
    cfg = {"type": "det", "backbone": {"type": "second", "channels": 3}, "grid": {"cell_size": 0.5}}
    before = copy.deepcopy(cfg)
    models.build(cfg)
    assert cfg == before


def test_unknown_type_suggests_close_matches_and_lists_names(regs):
    _, models = regs
    with pytest.raises(UnknownEntryError) as info:
        models.build({"type": "dett"})
    msg = str(info.value)
    assert "did you mean 'det'" in msg and "Available: det" in msg
    assert not isinstance(info.value, KeyError)


def test_nested_typo_names_full_path_and_nearest_field(regs):
    _, models = regs
    with pytest.raises(ConfigError) as info:
        models.build({"type": "det", "backbone": {"type": "second", "layer_num": [1]}})
    assert info.value.issues == [("model.backbone.layer_num", "unknown key 'layer_num' (did you mean 'layer_nums'?)")]
    hint = r"model\.grid\.cell_sise: unknown key 'cell_sise' \(did you mean 'cell_size'"
    with pytest.raises(ConfigError, match=hint):
        models.build({"type": "det", "grid": {"cell_sise": 1}})


def test_wrong_value_gives_pydantic_reason_with_path(regs):
    _, models = regs
    with pytest.raises(ConfigError, match=r"model\.backbone\.channels: Input should be greater than 0"):
        models.build({"type": "det", "backbone": {"type": "second", "channels": -1}})
    with pytest.raises(ConfigError, match=r"model\.num_points: expected an integer, not a string \(got 'many'\)"):
        models.build({"type": "det", "num_points": "many"})


def test_all_issues_are_reported_together(regs):
    _, models = regs
    with pytest.raises(ConfigError) as info:
        models.build({"type": "det", "num_points": "x", "extra": 1, "backbone": {"type": "second", "chanels": 2}})
    paths = sorted(p for p, _ in info.value.issues)
    assert paths == ["model.backbone.chanels", "model.extra", "model.num_points"]


def test_unknown_nested_component_type(regs):
    _, models = regs
    hint = r"model\.backbone\.type: unknown backbone type 'secnd'; did you mean 'second'"
    with pytest.raises(ConfigError, match=hint):
        models.build({"type": "det", "backbone": {"type": "secnd"}})


def test_missing_type_and_non_mapping(regs):
    _, models = regs
    with pytest.raises(ConfigError, match="missing the 'type' key"):
        models.build({"num_points": 3})
    with pytest.raises(ConfigError, match="expected a mapping"):
        models.build(["det"])


def test_building_never_imports_a_config_string(regs):
    _, models = regs
    with pytest.raises(UnknownEntryError):
        models.build({"type": "os.system"})
    with pytest.raises(UnknownEntryError):
        models.build({"type": "registry.registry:Registry"})


def test_duplicates(regs):
    backbones, _ = regs
    entry = backbones.get("second")
    backbones.add(entry)  # the same object again: a no-op

    class Other(ConfigModel):
        pass

    def other(cfg: Other) -> Thing:
        return Thing()

    with pytest.raises(DuplicateEntryError) as info:
        backbones.register("second", config=Other)(other)
    assert entry.origin in str(info.value) and "test_duplicates.<locals>.other" in str(info.value)
    backbones.register("second", config=Other, override=True)(other)
    assert backbones.get("second").builder is other


def test_list_and_describe(regs):
    backbones, models = regs
    backbones.register("second_wide", config=backbones.get("second").config)(lambda cfg: Thing())
    assert backbones.list() == ["second", "second_wide"]
    assert backbones.list("*wide") == ["second_wide"]
    info = models.describe("det")
    assert info["summary"] == "A detector for tests." and info["presets"] == ["tiny"]
    assert info["schema"]["additionalProperties"] is False
    assert set(info["schema"]["properties"]) == {"backbone", "grid", "num_points"}


def test_presets_merge_over_defaults_and_validate(regs):
    _, models = regs
    cfg = models.preset_config("det", "tiny")
    assert cfg["num_points"] == 10 and cfg["backbone"] == {"type": "second", "layer_nums": [3, 5, 5], "channels": 8}
    with pytest.raises(UnknownEntryError, match="did you mean 'tiny'"):
        models.preset_config("det", "tin")


def test_config_models_forbid_extras_everywhere(regs):
    _, models = regs
    cfg_cls = models.get("det").config
    assert cfg_cls.model_config["extra"] == "forbid"
    assert cfg_cls.model_fields["grid"].annotation.model_config["extra"] == "forbid"


def test_entry_from_builder_needs_a_config_annotation():
    def no_annotation(cfg):
        return None

    with pytest.raises(Exception, match="annotated with a ConfigModel"):
        Entry.from_builder("x", no_annotation)


def test_type_that_is_not_a_string_and_a_typo_of_the_type_key(regs):
    _, models = regs
    with pytest.raises(ConfigError) as info:
        models.build({"type": 3})
    assert info.value.issues == [("model.type", "must be a string naming a model, got int")]
    with pytest.raises(ConfigError) as info:
        models.build({"typ": "det"})
    assert info.value.issues == [("model", "missing the 'type' key naming a model (found 'typ': a typo of 'type'?)")]


def test_non_finite_numbers_and_booleans_are_refused_with_their_path(regs):
    _, models = regs
    for value in (float("nan"), float("inf")):
        with pytest.raises(ConfigError, match=r"model\.grid\.cell_size: Input should be a finite number"):
            models.build({"type": "det", "grid": {"cell_size": value}})
    with pytest.raises(ConfigError, match=r"model\.num_points: expected a number, not a boolean"):
        models.build({"type": "det", "num_points": True})  # pydantic alone reads it as 1
    with pytest.raises(ConfigError, match=r"model\.backbone\.layer_nums: expected a number, not a boolean"):
        models.build({"type": "det", "backbone": {"type": "second", "layer_nums": [3, False]}})

    class Flags(ConfigModel):
        on: bool = False
        maybe: int | bool = 0
        gains: dict[str, float] = {}

    assert Flags(on=True, maybe=True).maybe is True  # a field that takes booleans still does
    with pytest.raises(ValueError, match="expected a number, not a boolean"):
        Flags(gains={"x": True})


def test_a_builder_refusing_its_config_is_a_config_error(regs):
    backbones, _ = regs

    class Picky(ConfigModel):
        width: int = 4

    @backbones.register("picky", config=Picky)
    def build_picky(cfg: Picky) -> Thing:
        if cfg.width % 2:
            raise ValueError(f"width must be even, got {cfg.width}")
        return Thing(width=cfg.width)

    with pytest.raises(ConfigError) as info:
        backbones.build({"type": "picky", "width": 3})
    assert info.value.issues == [("backbone", "picky cannot be built: width must be even, got 3")]
    assert isinstance(info.value.__cause__, ValueError)


def test_unknown_names_read_as_sentences(regs):
    _, models = regs
    with pytest.raises(UnknownEntryError) as info:
        models.build({"type": "zzz"})
    assert str(info.value) == "model.type: unknown model type 'zzz'. Available: det"
    with pytest.raises(UnknownEntryError) as info:
        models.preset_config("det", "huge")
    assert str(info.value) == "unknown det preset 'huge'. Available: tiny"
