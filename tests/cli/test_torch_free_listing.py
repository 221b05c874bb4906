"""`tp list`, `tp show` and `tp --help` import no torch (issue 12): the built-in entries are lazy, their
configs and presets torch-free. Each command runs in a fresh interpreter; its output is the same as
with every torch module of the zoo imported first (the real builders registered, as before the
entries were lazy). `tp list` and `tp --help` import no heavy module at all (numpy, pydantic, onnx, ...):
the lazy entries name their configs, and listing reads only their registrations."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

COMMANDS = [
    ["list"],
    ["list", "--all", "--json"],
    ["list", "--all"],
    ["show", "pointpillars", "--schema"],
    ["show", "timepillars", "--preset", "lite-120m"],
    ["show", "mf_pointpillars"],
    ["show", "conv"],
    ["--help"],
]

RUN = """
import sys
{setup}
from tp_plugin.cli.main import main
code = main({argv!r})
sys.stdout.flush()
print("HEAVY", sorted(m for m in {heavy!r} if m in sys.modules), file=sys.stderr)
print("TORCH", "torch" in sys.modules, file=sys.stderr)
sys.exit(code)
"""

HEAVY = ("torch", "numpy", "pydantic", "pydantic_core", "onnx", "onnxruntime", "PIL", "matplotlib", "scipy")
"""Modules `tp list` and `tp --help` must not import: each costs tens of milliseconds of start-up, or more."""
LIGHT = [["list"], ["list", "--all"], ["list", "--all", "--json"], ["list", "time*"], ["--help"], ["list", "--help"]]
SHOWING = {"torch", "numpy", "onnx", "onnxruntime", "PIL", "matplotlib", "scipy"}
"""Modules `tp show` must not import (it validates configs, so it needs pydantic; the BEV grid and the class
names come from the numpy-free tp_plugin.data.grid)."""

EAGER = ("import tp_plugin.models.detectors.timepillars, tp_plugin.models.detectors.pointpillars, "
         "tp_plugin.models.detectors.mf_pointpillars")


def _tp(argv: list[str], setup: str = "") -> tuple[int, str, str]:
    done = subprocess.run([sys.executable, "-c", RUN.format(setup=setup, argv=argv, heavy=HEAVY)],
                          capture_output=True, text=True, timeout=300)
    return done.returncode, done.stdout, done.stderr


def _heavy(err: str) -> set[str]:
    line = next(line for line in err.splitlines() if line.startswith("HEAVY "))
    return set(json.loads(line.removeprefix("HEAVY ").replace("'", '"')))


@pytest.mark.parametrize("argv", LIGHT, ids=" ".join)
def test_listing_and_help_import_no_heavy_module(argv):
    code, _, err = _tp(argv)
    assert code == 0, err
    assert _heavy(err) == set(), err


@pytest.mark.parametrize("argv", [c for c in COMMANDS if c[0] == "show"], ids=" ".join)
def test_showing_imports_no_runtime_module(argv):
    code, _, err = _tp(argv)
    assert code == 0, err
    assert not _heavy(err) & SHOWING, err


def test_each_command_module_registers_the_command_it_is_mapped_to():
    """`tp COMMAND` builds only COMMAND's parser (tp_plugin.cli.main.COMMANDS); `tp --help` builds them all."""
    import argparse

    from tp_plugin.cli.main import COMMANDS, LINT, make_parser

    def commands(parser: argparse.ArgumentParser) -> list[str]:
        action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        return list(action.choices)

    assert commands(make_parser()) == [*COMMANDS, LINT]
    for name in COMMANDS:
        assert commands(make_parser(name)) == [name]


@pytest.mark.parametrize("argv", COMMANDS, ids=" ".join)
def test_listing_showing_and_help_import_no_torch(argv):
    code, out, err = _tp(argv)
    assert code == 0, err
    assert err.strip().splitlines()[-1] == "TORCH False", err
    eager_code, eager_out, eager_err = _tp(argv, setup=EAGER)
    assert eager_code == 0 and eager_err.strip().splitlines()[-1] == "TORCH True", eager_err
    assert out == eager_out


def test_the_rows_name_the_real_builders_before_any_import():
    code, out, err = _tp(["list", "--all", "--json"])
    assert code == 0 and "TORCH False" in err
    rows = {(row["kind"], row["name"]): row for row in json.loads(out)}
    assert rows[("model", "timepillars")]["presets"] == ["lite-120m", "lite-120m-skip", "tiny", "zod-120m"]
    assert rows[("backbone", "pointpillars_backbone")]["source"] == "tp-plugin"


def test_a_lazy_entry_builds_and_gives_way_to_the_real_builder():
    script = """
import sys
from tp_plugin.registries import MODELS
from registry import LazyBuilder
entry = MODELS.get("pointpillars")
assert isinstance(entry.builder, LazyBuilder) and "torch" not in sys.modules
assert entry.origin == "tp_plugin.models.detectors.pointpillars:build_pointpillars"
model = MODELS.build(MODELS.preset_config("pointpillars", "tiny"))
assert type(model).__name__ == "PointPillars"
from tp_plugin.models.detectors.pointpillars import build_pointpillars
assert MODELS.get("pointpillars").builder is build_pointpillars
assert MODELS.describe("pointpillars")["builder"] == entry.origin
print("ok")
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


def test_the_catalog_matches_the_real_registrations():
    """The lazy entries' summaries, presets and configs are what the torch modules register."""
    script = """
from tp_plugin import registries
regs = [registries.MODELS, registries.ENCODERS, registries.BACKBONES, registries.MEMORY, registries.MOTION,
        registries.HEADS, registries.DATASETS]
names = [(reg, n) for reg in regs for n in reg.list() if reg.is_builtin(n)]
listed = {(reg.kind, n): reg.listing(n) for reg, n in names}  # read from the registrations, nothing imported
lazy = {(reg.kind, n): reg.get(n) for reg, n in names}  # imports the configs and presets
lazy = {k: (e.summary, e.presets, e.config, e.origin) for k, e in lazy.items()}
import tp_plugin.models.detectors.timepillars, tp_plugin.models.detectors.pointpillars
import tp_plugin.models.detectors.mf_pointpillars
import tp_plugin.data.synthetic, tp_plugin.data.zod
from registry import LazyBuilder
for (kind, name), meta in lazy.items():
    reg = next(r for r in regs if r.kind == kind)
    entry = reg.get(name)
    assert not isinstance(entry.builder, LazyBuilder), (kind, name)
    assert (entry.summary, entry.presets, entry.config, entry.origin) == meta, (kind, name)
    assert reg.listing(name) == listed[(kind, name)], (kind, name)
print(len(lazy))
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert int(done.stdout) == 12
