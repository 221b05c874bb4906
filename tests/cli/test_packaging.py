"""The licence ships as declared, and `make setup` reinstalls when the torch it is asked for changes."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _pyproject() -> dict:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        tomllib = pytest.importorskip("tomli")
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_license_is_an_spdx_string_with_its_file() -> None:
    project = _pyproject()["project"]
    assert project["license"] == "Apache-2.0"
    assert project["license-files"] == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text()
    assert text.split()[:4] == ["Apache", "License", "Version", "2.0,"]
    assert "END OF TERMS AND CONDITIONS" in text and "9. Accepting Warranty or Additional Liability." in text
    requires = _pyproject()["build-system"]["requires"]
    assert requires == ["setuptools>=77"]  # the first setuptools that reads the SPDX string and license-files


@pytest.fixture
def fake_venv(tmp_path: Path) -> Path:
    """A VENV whose bin/python only logs its arguments (PYTHON=true makes `python -m venv` a no-op)."""
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    python = venv / "bin" / "python"
    python.write_text('#!/bin/sh\necho "$@" >> "$(dirname "$0")/../log"\n')
    python.chmod(0o755)
    return venv


def _setup(venv: Path, *assignments: str) -> list[str]:
    """`make setup` with the fake venv; the pip commands it ran."""
    log = venv / "log"
    before = log.read_text().splitlines() if log.exists() else []
    done = subprocess.run(["make", "-s", "-C", str(ROOT), "setup", f"VENV={venv}", "PYTHON=true", *assignments],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    after = log.read_text().splitlines() if log.exists() else []
    return [line for line in after[len(before):] if " install " in f" {line} " and "--upgrade pip" not in line]


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_setup_follows_the_torch_value_and_the_lock(fake_venv: Path) -> None:
    lock = " -c requirements/constraints.txt"
    assert _setup(fake_venv) == [f"-m pip install -q torch==2.13.0{lock}", f"-m pip install -q setuptools{lock}",
                                 f"-m pip install -q --no-build-isolation -e .[dev]{lock}"]
    ran = (fake_venv / "log").read_text()
    assert "requirements/lock.py python requirements/constraints.txt" in ran  # the lock's Python, before
    assert ran.rstrip().endswith("requirements/lock.py check requirements/constraints.txt")  # installed == lock
    assert _setup(fake_venv) == []  # up to date
    # a torch other than the locked one resolves without the lock (its dependencies are locked for 2.13.0)
    assert _setup(fake_venv, "TORCH=torch==2.14.1") == ["-m pip install -q torch==2.14.1",
                                                        "-m pip install -q -e .[dev]"]
    assert _setup(fake_venv, "TORCH=torch==2.14.1") == []
    cpu = "https://download.pytorch.org/whl/cpu"
    assert _setup(fake_venv, "TORCH=torch==2.14.1", f"TORCH_INDEX={cpu}")[0] == \
        f"-m pip install -q torch==2.14.1 --index-url {cpu} --no-deps"
    assert _setup(fake_venv, "TORCH=torch==2.14.1", f"TORCH_INDEX={cpu}") == []
    # the CPU build of the locked torch from its index, the rest from the lock
    assert _setup(fake_venv, f"TORCH_INDEX={cpu}") == [f"-m pip install -q torch==2.13.0 --index-url {cpu} --no-deps",
                                                       f"-m pip install -q setuptools{lock}",
                                                       f"-m pip install -q --no-build-isolation -e .[dev]{lock}"]
    assert _setup(fake_venv, "LOCK=") == ["-m pip install -q torch==2.13.0", "-m pip install -q -e .[dev]"]
