"""Shared fixtures: the fixture plugin distributions installed for real into a temporary site dir, and a
fabricated ZOD Frames tree (tests/fixtures/zod_tree.py) opened through the official devkit."""

from __future__ import annotations

import importlib
import importlib.util
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

FIXTURES = Path(__file__).parent / "fixtures"

# Under pytest-xdist (`make test` runs `pytest -n auto`) the workers share the cores: torch's thread pool (and
# OpenMP's, in the subprocesses tests start) gets one worker's share, set before any test imports torch.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _WORKERS > 1:
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // _WORKERS)))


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


def _load_zod_tree() -> Any:
    """tests/fixtures/zod_tree.py as a module (the tests are not a package)."""
    spec = importlib.util.spec_from_file_location("zod_tree", FIXTURES / "zod_tree.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["zod_tree"] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def zod_fixture() -> Any:
    """The fabricator module: fabricate_zod(root, version), world_from_ego(t), EGO_FROM_LIDAR, OBJECTS."""
    return _load_zod_tree()


@pytest.fixture(scope="session")
def zod_tree(tmp_path_factory: pytest.TempPathFactory, zod_fixture: Any) -> Any:
    """A fabricated three-frame ZOD Frames tree (version mini), shared read-only by the session."""
    return zod_fixture.fabricate_zod(tmp_path_factory.mktemp("zod") / "zod", "mini")


def _tp_with_closed_stdout(argv: list[str], buffered: bool) -> subprocess.CompletedProcess[str]:
    """`tp ARGV | head -0`: stdout is a pipe whose reader has gone before the first line."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    env = dict(os.environ)
    env.pop("PYTHONUNBUFFERED", None)
    if not buffered:
        env["PYTHONUNBUFFERED"] = "1"
    try:
        return subprocess.run([str(Path(sys.executable).with_name("tp")), *argv], stdout=write_end,
                              stderr=subprocess.PIPE, text=True, env=env, timeout=300)
    finally:
        os.close(write_end)


@pytest.fixture
def tp_with_closed_stdout() -> Any:
    """Run the installed `tp` with a stdout nobody reads: tp_with_closed_stdout(argv, buffered)."""
    return _tp_with_closed_stdout


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread for the test: on a CPU with few cores its thread pool spins against onnxruntime's
    threads and costs more than it gains on tiny models. The cli/ and shipping/ tests use it for every test."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
