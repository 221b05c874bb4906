"""Shared fixtures: installing the fixture plugin distributions for real, into a temporary site dir."""

from __future__ import annotations

import importlib
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

FIXTURES = Path(__file__).parent / "fixtures"


def pip_install_target(project: Path, target: Path) -> None:
    """`pip install` a fixture distribution (wheel build, dist-info and all) into `target`."""
    cmd = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
           "--no-index", "--target", str(target), str(project)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"installing {project.name} failed:\n{done.stdout}\n{done.stderr}")


@pytest.fixture(scope="session")
def plugin_site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A site dir with the working fixture plugin installed (not yet on sys.path)."""
    target = tmp_path_factory.mktemp("plugin_site")
    pip_install_target(FIXTURES / "tp_fixture_plugin", target)
    return target


@pytest.fixture(scope="session")
def broken_plugin_site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A site dir with the broken fixture plugin installed (not yet on sys.path)."""
    target = tmp_path_factory.mktemp("broken_plugin_site")
    pip_install_target(FIXTURES / "tp_broken_plugin", target)
    return target


def _activate(site: Path) -> Iterator[Path]:
    from tp_plugin.registries import MODELS

    sys.path.insert(0, str(site))
    importlib.invalidate_caches()
    MODELS.refresh()
    try:
        yield site
    finally:
        sys.path.remove(str(site))
        for name in [m for m in sys.modules if m.startswith(("tp_fixture_plugin", "tp_broken_plugin"))]:
            del sys.modules[name]
        importlib.invalidate_caches()
        MODELS.refresh()


@pytest.fixture
def with_plugin(plugin_site: Path) -> Iterator[Path]:
    """The fixture plugin importable through importlib.metadata for the duration of one test."""
    yield from _activate(plugin_site)


@pytest.fixture
def with_broken_plugin(broken_plugin_site: Path) -> Iterator[Path]:
    """The broken plugin importable for the duration of one test."""
    yield from _activate(broken_plugin_site)
