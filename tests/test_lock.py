"""The install lock: a point inside pyproject.toml's ranges, the torch the Makefile installs, and a checker
that tells an environment that differs from it."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements" / "constraints.txt"


def _lock_module():
    spec = importlib.util.spec_from_file_location("lock_tool", ROOT / "requirements" / "lock.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def tool():
    return _lock_module()


def _pyproject() -> dict:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        tomllib = pytest.importorskip("tomli")
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_locked_requirement_is_inside_the_ranges_pyproject_gives_users(tool):
    _, pins = tool.read_lock(LOCK)
    project = _pyproject()["project"]
    extras = project["optional-dependencies"].values()
    requirements = [*project["dependencies"], *(r for extra in extras for r in extra)]
    for text in requirements:
        req = Requirement(text)
        key = tool.canonical(req.name)
        assert key in pins, f"{req.name} is a requirement of pyproject.toml but not locked"
        assert req.specifier.contains(pins[key][1], prereleases=True), (text, pins[key][1])
    build = [Requirement(r) for r in _pyproject()["build-system"]["requires"]]
    for req in build:  # the package is built with the venv's locked setuptools (--no-build-isolation)
        assert req.specifier.contains(pins[tool.canonical(req.name)][1]), req


def test_the_makefile_installs_the_locked_torch_and_the_lock_names_its_python(tool):
    python, pins = tool.read_lock(LOCK)
    default = re.search(r"^TORCH \?= torch==(\S+)$", (ROOT / "Makefile").read_text(), re.M)
    assert default is not None and default[1] == pins["torch"][1]
    assert re.fullmatch(r"3\.\d+", python)
    assert "+" not in pins["torch"][1]  # no local label: the CPU and the CUDA build both satisfy it
    assert {"pip", "setuptools", "onnx", "onnxruntime", "numpy", "pydantic", "pytest"} <= set(pins)


def test_check_passes_on_a_lock_of_this_environment_and_names_each_difference(tool, tmp_path, capsys):
    lock = tmp_path / "constraints.txt"
    assert tool.write(lock) == 0
    assert tool.check(lock) == 0
    text = lock.read_text()
    name, version = next(tool.installed()[k] for k in ("onnx",))
    changed = text.replace(f"\n{name}=={tool.public(version)}\n", f"\n{name}=={tool.public(version)}.post9\n")
    changed += "nvidia-cublas-cu12==12.9.1.4\n"  # locked but absent
    changed = changed.replace("\npluggy==", "\n#pluggy==")  # installed but not locked
    lock.write_text(changed)
    capsys.readouterr()
    assert tool.check(lock) == 1
    err = capsys.readouterr().err.splitlines()
    assert f"lock: {name}: {version} is installed, the lock has {tool.public(version)}.post9" in err
    assert "lock: nvidia-cublas-cu12==12.9.1.4 is locked but not installed" in err
    assert any(line.startswith("lock: pluggy==") and line.endswith("is installed but not in the lock") for line in err)
    assert err[-1].startswith("lock: the environment differs from") and "in 3 package(s)" in err[-1]


def test_the_cuda_runtime_of_torch_may_sit_beside_the_lock(tool):
    assert tool.CUDA_RUNTIME.match("nvidia-cudnn-cu12") and tool.CUDA_RUNTIME.match("triton")
    assert not tool.CUDA_RUNTIME.match("onnx")


def test_a_malformed_lock_line_and_another_python_are_one_line_errors(tool, tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("# python 3.11\nonnx>=1.16\n")
    with pytest.raises(SystemExit, match=r"bad.txt:2: expected NAME==VERSION, got 'onnx>=1.16'"):
        tool.read_lock(bad)
    other = tmp_path / "other.txt"
    other.write_text("# python 2.7 (CPython 2.7.18, Linux x86_64)\nsix==1.16.0\n")
    assert tool.check_python(other) == 1
    assert "was tested on Python 2.7" in capsys.readouterr().err
    assert tool.main(["check", str(tmp_path / "missing.txt")]) == 2
