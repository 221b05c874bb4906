"""Lazy entries (`Registry.register_lazy`): listed and validated without importing the builder's module;
the real builder's registration takes their place; another builder under the name is still refused."""

from __future__ import annotations

import pytest

from registry import ConfigModel, DuplicateEntryError, LazyBuilder, Registry


class SizeConfig(ConfigModel):
    size: int = 1


class OtherConfig(ConfigModel):
    size: int = 2


def build_thing(cfg: SizeConfig) -> dict[str, int]:
    """a thing"""
    return {"size": cfg.size}


HERE = f"{__name__}:build_thing"


def test_a_lazy_entry_lists_validates_and_builds():
    reg = Registry("thing")
    reg.register_lazy("thing", HERE, config=SizeConfig, summary="a thing", presets={"big": {"size": 9}})
    assert reg.list() == ["thing"]
    entry = reg.get("thing")
    assert isinstance(entry.builder, LazyBuilder) and entry.origin == HERE
    assert reg.preset_config("thing", "big") == {"type": "thing", "size": 9}
    assert reg.build({"type": "thing", "size": 3}) == {"size": 3}


def test_the_real_builder_replaces_the_lazy_entry_and_not_the_other_way():
    reg = Registry("thing")
    reg.register_lazy("thing", HERE, config=SizeConfig, summary="a thing")
    reg.register("thing", config=SizeConfig, summary="a thing")(build_thing)
    assert reg.get("thing").builder is build_thing
    reg.register_lazy("thing", HERE, config=SizeConfig, summary="a thing")  # a no-op now
    assert reg.get("thing").builder is build_thing


def test_another_builder_or_config_is_still_refused():
    reg = Registry("thing")
    reg.register_lazy("thing", HERE, config=SizeConfig)
    with pytest.raises(DuplicateEntryError):
        reg.register("thing", config=OtherConfig)(build_thing)

    def build_other(cfg: SizeConfig) -> None:
        return None

    with pytest.raises(DuplicateEntryError):
        reg.register("thing", config=SizeConfig)(build_other)


def test_a_lazy_target_must_name_a_module_and_a_builder():
    with pytest.raises(Exception, match="module:qualname"):
        LazyBuilder("no_colon")


def test_a_lazy_builder_that_cannot_be_imported_is_a_registry_error():
    from registry import RegistryError

    reg = Registry("thing")
    reg.register_lazy("thing", "no_such_module_anywhere:build", config=SizeConfig)
    assert reg.default_config("thing") == {"type": "thing", "size": 1}
    with pytest.raises(RegistryError, match="no_such_module_anywhere:build"):
        reg.build({"type": "thing"})
