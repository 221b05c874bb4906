"""Lazy entries (`Registry.register_lazy`): listed and validated without importing the builder's module;
the real builder's registration takes their place; another builder under the name is still refused."""

from __future__ import annotations

import itertools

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


# -- a config named by "module:qualname": nothing imported until the entry's first lookup ---------------

NAMED = '''
from registry import ConfigModel


class NamedConfig(ConfigModel):
    size: int = 4


PRESETS = {"big": {"size": 9}, "small": {"size": 1}}


def build_named(cfg: NamedConfig) -> dict:
    return {"size": cfg.size}
'''


@pytest.fixture
def named_module(tmp_path, monkeypatch):
    """A fresh module name (never imported) holding a config, presets and a builder."""
    import sys

    name = f"tp_named_config_{next(_COUNTER)}"
    (tmp_path / f"{name}.py").write_text(NAMED)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name
    sys.modules.pop(name, None)


_COUNTER = itertools.count()


def _named(reg: Registry, module: str, **kw: object) -> None:
    kw.setdefault("presets", f"{module}:PRESETS")
    kw.setdefault("preset_names", ("small", "big"))
    reg.register_lazy("named", f"{module}:build_named", config=f"{module}:NamedConfig", summary="a named thing",
                      **kw)  # type: ignore[arg-type]


def test_a_named_config_is_listed_without_importing_its_module(named_module):
    import sys

    reg = Registry("thing")
    _named(reg, named_module)
    assert reg.list() == ["named"] and reg.is_builtin("named") and "named" in reg
    listed = reg.listing("named")
    assert (listed.summary, listed.presets, listed.origin) == ("a named thing", ["big", "small"],
                                                               f"{named_module}:build_named")
    assert named_module not in sys.modules
    entry = reg.get("named")  # the first lookup imports the config and the presets
    assert named_module in sys.modules and entry.config is sys.modules[named_module].NamedConfig
    assert isinstance(entry.builder, LazyBuilder) and sorted(entry.presets) == ["big", "small"]
    assert reg.preset_config("named", "big") == {"type": "named", "size": 9}
    assert reg.build({"type": "named"}) == {"size": 4}
    assert reg.listing("named") == listed


def test_the_real_builder_replaces_a_named_entry_and_another_is_refused(named_module):
    import importlib

    reg = Registry("thing")
    _named(reg, named_module)
    _named(reg, named_module)  # the same registration again: a no-op
    module = importlib.import_module(named_module)
    with pytest.raises(DuplicateEntryError):
        reg.register("named", config=SizeConfig)(module.build_named)  # another config
    with pytest.raises(DuplicateEntryError):
        reg.register("named", config=module.NamedConfig)(build_thing)  # another builder
    with pytest.raises(DuplicateEntryError):
        reg.register_lazy("named", HERE, config=f"{named_module}:NamedConfig")
    reg.register("named", config=module.NamedConfig, summary="real")(module.build_named)
    assert reg.get("named").builder is module.build_named and reg.listing("named").summary == "real"
    _named(reg, named_module)  # a lazy registration of the builder now registered: a no-op
    assert reg.get("named").builder is module.build_named


def test_named_presets_need_their_names_and_must_match_them(named_module):
    from registry import RegistryError

    reg = Registry("thing")
    with pytest.raises(RegistryError, match="preset_names"):
        _named(reg, named_module, preset_names=None)
    _named(reg, named_module, preset_names=("big",))
    assert reg.listing("named").presets == ["big"]
    with pytest.raises(RegistryError, match=r"registered \(and is listed\) with \['big'\]"):
        reg.get("named")
    assert reg.is_builtin("named")  # still there, and still refused on the next lookup


def test_a_named_config_that_cannot_be_imported_is_a_registry_error():
    from registry import RegistryError

    reg = Registry("thing")
    reg.register_lazy("thing", HERE, config="no_such_module_anywhere:Config")
    assert reg.list() == ["thing"]
    with pytest.raises(RegistryError, match="no_such_module_anywhere:Config"):
        reg.default_config("thing")


def test_listing_a_registry_imports_no_pydantic():
    import subprocess
    import sys

    script = ("import sys\nfrom registry import Registry\nreg = Registry('thing')\n"
              "reg.register_lazy('a', 'm:build', config='m:Config', summary='s')\n"
              "assert reg.list() == ['a'] and reg.listing('a').summary == 's'\n"
              "print('pydantic' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "False", done.stderr
