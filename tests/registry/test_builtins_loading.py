"""Registries fill themselves: the `builtins` hook of the generic registry, and tp_plugin.registries as a leaf.

The hook is tested with modules written into tmp_path; the tp_plugin side runs in fresh subprocesses,
so nothing this process imported before can hide a missing fill.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from registry import ConfigModel, ContractError, Entry, Registry, RegistryError

ROOT = Path(__file__).resolve().parents[2]


class Cfg(ConfigModel):
    width: int = 2


def write_package(folder: Path, name: str, fill: str) -> Registry:
    """`<name>_reg.py` holds REG, a registry filled by `<name>_fill.py` (whose body is `fill`); returns REG."""
    (folder / f"{name}_reg.py").write_text(f"from registry import Registry\nREG = Registry('widget', "
                                           f"builtins=('{name}_fill',))\n")
    header = f"from registry import ConfigModel\nfrom {name}_reg import REG\n\nclass Cfg(ConfigModel):\n" \
             "    size: int = 1\n\n"
    (folder / f"{name}_fill.py").write_text(header + textwrap.dedent(fill))
    import importlib

    return importlib.import_module(f"{name}_reg").REG


@pytest.fixture
def modules(tmp_path, monkeypatch):
    """A folder on sys.path for the test's modules; what the test imports from it is forgotten after."""
    monkeypatch.syspath_prepend(str(tmp_path))
    before = set(sys.modules)
    yield tmp_path
    for name in set(sys.modules) - before:
        del sys.modules[name]


def test_first_lookup_imports_the_builtins_once(modules):
    reg = write_package(modules, "once", """
        IMPORTS = []
        IMPORTS.append(1)

        @REG.register("knob", config=Cfg)
        def build_knob(cfg: Cfg) -> dict:
            return {"size": cfg.size}
        """)
    assert "once_fill" not in sys.modules  # creating the registry imports nothing
    assert reg.build({"type": "knob", "size": 3}) == {"size": 3}  # no set-up call
    assert reg.list() == ["knob"] and "knob" in reg and reg.is_builtin("knob")
    assert sys.modules["once_fill"].IMPORTS == [1]


@pytest.mark.parametrize("first", ["list", "is_builtin", "get"])
def test_every_lookup_fills(modules, first):
    reg = write_package(modules, f"by_{first}", 'REG.register("a", config=Cfg)(lambda cfg: 1)\n')
    getattr(reg, first)(*(["a"] if first in ("is_builtin", "get") else []))
    assert f"by_{first}_fill" in sys.modules and reg.list() == ["a"]


def test_a_lookup_made_while_the_builtins_import_does_not_recurse(modules):
    reg = write_package(modules, "nested", """
        REG.register("first", config=Cfg)(lambda cfg: 1)
        SEEN = REG.list()  # registration code that looks the registry up
        REG.register("second", config=Cfg)(lambda cfg: 2)
        """)
    assert reg.list() == ["first", "second"]
    assert sys.modules["nested_fill"].SEEN == ["first"]


def test_a_builtins_module_that_fails_is_named_and_retried(modules):
    reg = write_package(modules, "broken", "import a_package_that_is_not_installed\n")
    for _ in range(2):  # not marked as loaded after a failure: the second lookup tries again
        with pytest.raises(RegistryError, match=r"^the built-in widget entries cannot be loaded: importing "
                                                r"'broken_fill' failed: ModuleNotFoundError: No module named "
                                                r"'a_package_that_is_not_installed'$"):
            reg.get("knob")
    (modules / "broken_fill.py").write_text("")
    import importlib

    importlib.invalidate_caches()
    assert reg.list() == []


def test_no_builtins_means_no_import(modules):
    reg = Registry("widget")
    reg.add(Entry("knob", lambda cfg: cfg.width, Cfg))
    assert reg.list() == ["knob"] and reg.build({"type": "knob"}) == 2


def test_set_checks_applies_to_entries_already_added():
    def no_wide(entry: Entry) -> None:
        if entry.name.startswith("wide"):
            raise TypeError("wide entries are refused")

    def small(obj: int, name: str) -> None:
        if obj > 3:
            raise ValueError(f"{obj} is too big")

    reg = Registry("widget")
    reg.add(Entry("wide_knob", lambda cfg: cfg.width, Cfg))
    with pytest.raises(ContractError, match=r"widget 'wide_knob' .* is refused: wide entries are refused"):
        reg.set_checks(check_entry=no_wide)
    with pytest.raises(ContractError, match="wide entries are refused"):
        reg.add(Entry("wide_other", lambda cfg: cfg.width, Cfg))
    reg.set_checks(check_built=small)
    reg.add(Entry("knob", lambda cfg: cfg.width, Cfg))
    assert reg.build({"type": "knob"}) == 2
    with pytest.raises(ContractError, match="widget 'knob' is refused: 5 is too big"):
        reg.build({"type": "knob", "width": 5})


def run_fresh(code: str) -> dict:
    """Run `code` in a fresh interpreter; it prints one JSON object as its last line."""
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_a_fresh_process_builds_a_model_without_load_builtins():
    out = run_fresh("""
        import json
        from tp_plugin.registries import MODELS
        model = MODELS.build(MODELS.preset_config("pointpillars", "tiny"))
        print(json.dumps({"type": type(model).__name__, "models": MODELS.list()}))
        """)
    assert out == {"type": "PointPillars", "models": ["mf_pointpillars", "pointpillars", "timepillars"]}


def test_importing_the_registries_imports_nothing_that_fills_them():
    out = run_fresh("""
        import json, sys
        import tp_plugin.registries
        print(json.dumps(sorted(m for m in sys.modules if m.startswith(("tp_plugin.", "torch")))))
        """)
    assert out == ["tp_plugin.registries"]


def test_datasets_fill_themselves_without_torch():
    out = run_fresh("""
        import json, sys
        from tp_plugin.registries import DATASETS
        print(json.dumps({"datasets": DATASETS.list(), "torch": "torch" in sys.modules}))
        """)
    assert out == {"datasets": ["synthetic", "zod"], "torch": False}


def test_the_registries_module_is_a_leaf_of_the_import_graph():
    """No import statement in tp_plugin/registries.py, at any depth, names a tp_plugin module: no cycle
    can pass through it (today's circle ran registries -> tp_plugin.models -> ... -> registries)."""
    tree = ast.parse((ROOT / "tp_plugin" / "registries.py").read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add("." * node.level + (node.module or ""))
    assert imported <= {"__future__", "registry"}, sorted(imported)
