"""`tp export` under hostile conditions a new user met: Ctrl-C inside torch's exporter, a plugin model without
what export needs, and no weights at all (untrained: seeded, and said so)."""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from tp_plugin.cli.main import main
from tp_plugin.export import read_manifest
from tp_plugin.registries import MODELS, load_builtins

FIXTURE = Path(__file__).parents[2] / "fixtures" / "tp_export_gap_plugin"
ANSI_MESSAGE = ("Failed to export the model with torch.export. \x1b[96mThis is step 1/3\x1b[0m of exporting "
                "the model to ONNX.")  # what torch.onnx's TorchExportError starts with


def _interrupted_then_wrapped(*args: object, **kwargs: object) -> None:
    """torch.onnx.export as it behaves on Ctrl-C: the interrupt comes out as its own error, chained."""
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as exc:
        raise RuntimeError(ANSI_MESSAGE) from exc


def _interrupted_then_swallowed(*args: object, **kwargs: object) -> None:
    """Ctrl-C runs the SIGINT handler inside the exporter, which re-raises its own error without the chain."""
    with contextlib.suppress(BaseException):
        signal.getsignal(signal.SIGINT)(signal.SIGINT, None)  # what the interpreter runs on Ctrl-C
    raise RuntimeError(ANSI_MESSAGE)


def _failing_with_colours(*args: object, **kwargs: object) -> None:
    raise RuntimeError(ANSI_MESSAGE)


@pytest.fixture
def python_sigint() -> Iterator[None]:
    """Python's own Ctrl-C handler, as in a terminal. A process started in the background by a shell without job
    control inherits SIGINT ignored, and Python then leaves it ignored: the test must not depend on its launcher."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.mark.parametrize("fake", [_interrupted_then_wrapped, _interrupted_then_swallowed])
def test_ctrl_c_during_torch_export_is_exit_130_interrupted_and_leaves_nothing(fake, tmp_path, capsys, monkeypatch,
                                                                               python_sigint):
    monkeypatch.setattr(torch.onnx, "export", fake)
    out = tmp_path / "exports" / "pp"
    assert main(["export", "pointpillars", "--preset", "tiny", "--out", str(out)]) == 130
    captured = capsys.readouterr()
    assert captured.err == "tp export: interrupted\n" and "exported" not in captured.out
    assert list(tmp_path.iterdir()) == []  # no output folder, no staging folder, no parent folder
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is put back


def test_ctrl_c_anywhere_in_the_export_reaches_the_cli_handler(tmp_path, capsys, monkeypatch):
    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr("constraints.lint", interrupted)  # after both graphs are written to the staging folder
    out = tmp_path / "pp"
    assert main(["export", "pointpillars", "--preset", "tiny", "--out", str(out)]) == 130
    assert capsys.readouterr().err == "tp export: interrupted\n"
    assert list(tmp_path.iterdir()) == []


def test_export_failure_is_one_line_without_terminal_codes(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.onnx, "export", _failing_with_colours)
    assert main(["export", "pointpillars", "--preset", "tiny", "--out", str(tmp_path / "pp")]) == 1
    err = capsys.readouterr().err
    assert err == ("tp export: error: encoder.onnx: torch.onnx export failed: RuntimeError: Failed to export the "
                   "model with torch.export. This is step 1/3 of exporting the model to ONNX.\n")
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def gap_site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fixture distribution tp-export-gap-plugin, installed for real (wheel, dist-info) into a site dir."""
    target = tmp_path_factory.mktemp("gap_site")
    cmd = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index",
           "--target", str(target), str(FIXTURE)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    return target


@pytest.fixture
def with_gap_plugin(gap_site: Path) -> Iterator[Path]:
    sys.path.insert(0, str(gap_site))
    importlib.invalidate_caches()
    MODELS.refresh()
    try:
        yield gap_site
    finally:
        sys.path.remove(str(gap_site))
        for name in [m for m in sys.modules if m.startswith("tp_export_gap_plugin")]:
            del sys.modules[name]
        importlib.invalidate_caches()
        MODELS.refresh()


def test_plugin_model_without_what_export_needs_is_refused_naming_the_member(with_gap_plugin, tmp_path, capsys):
    load_builtins()
    out = tmp_path / "gap"
    assert main(["export", "gap_net", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("tp export: error: model 'gap_net' is refused: ") and "missing encoder.out_channels" in err
    assert not out.exists()
    from tp_export_gap_plugin import GapNet

    from tp_plugin.export import ExportFailure, export

    with pytest.raises(ExportFailure, match=r"GapNet cannot be exported: it lacks encoder\.out_channels"):
        export(GapNet(8), out)  # a model built without the registry: refused by export itself
    assert list(tmp_path.iterdir()) == []


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_export_without_weights_is_seeded_and_says_untrained(tmp_path, capsys):
    first, second = tmp_path / "a", tmp_path / "b"
    torch.manual_seed(123)
    assert main(["export", "pointpillars", "--preset", "tiny", "--out", str(first)]) == 0
    printed = capsys.readouterr().out
    torch.rand(7)  # another global RNG state: the export does not depend on it
    assert main(["export", "pointpillars", "--preset", "tiny", "--out", str(second)]) == 0
    capsys.readouterr()
    for name in ("encoder.onnx", "dense.onnx"):
        assert _sha(first / name) == _sha(second / name), name
    assert f"exported pointpillars (preset tiny) with UNTRAINED weights (random initialisation, seed 0) to " \
           f"{first}" in printed
    assert "note: the weights are untrained" in printed and "--checkpoint FILE or --weights NAME" in printed
    manifest = read_manifest(first)
    assert manifest["untrained"] is True and manifest["init_seed"] == 0 and manifest["checkpoint"] is None
