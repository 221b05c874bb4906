"""Progress on stderr for long work (`tp export`, `tp eval` in model mode): on a terminal only, cleared after."""

from __future__ import annotations

import io
import sys
import time
from pathlib import Path

import pytest

from tp_plugin.cli.main import main


class _Terminal(io.StringIO):
    """A stderr that says it is a terminal."""

    def isatty(self) -> bool:
        return True


def _terminal(monkeypatch: pytest.MonkeyPatch) -> _Terminal:
    """Make stderr a terminal and progress show at once, every update drawn (on a fast machine two frames end
    within one default redraw interval, and the last count was never drawn). Called in the test body: pytest's
    capture puts its own stderr back when the test starts."""
    monkeypatch.setattr("tp_plugin.cli.progress.DELAY_S", 0.0)
    monkeypatch.setattr("tp_plugin.cli.progress.REDRAW_S", 0.0)
    monkeypatch.setattr("tp_plugin.cli.progress.TICK_S", 0.05)
    stream = _Terminal()
    monkeypatch.setattr(sys, "stderr", stream)
    return stream


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    from tp_plugin import registries
    from tp_plugin.models.weights import save_weights

    registries.load_builtins()
    torch.manual_seed(0)
    model = registries.MODELS.build(registries.MODELS.preset_config("pointpillars", "tiny"))
    return save_weights(model, tmp_path_factory.mktemp("ckpt") / "pp.safetensors")


def _eval(checkpoint: Path) -> list[str]:
    return ["eval", "--model", "pointpillars", "--preset", "tiny", "--checkpoint", str(checkpoint), "--data",
            "synthetic", "--data-preset", "fast", "--frames", "2", "--max-candidates", "100", "--top-k", "20"]


def test_eval_counts_frames_on_a_terminal(checkpoint: Path, monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    terminal = _terminal(monkeypatch)
    assert main(_eval(checkpoint)) == 0
    err = terminal.getvalue()
    assert "tp eval:" in err and "2/2" in err and "frame" in err
    assert err.endswith("\r")  # the bar is cleared: what follows starts on a clean line
    assert "NDS" in capsys.readouterr().out


def test_no_progress_off_a_terminal(checkpoint: Path, monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr("tp_plugin.cli.progress.DELAY_S", 0.0)
    assert main(_eval(checkpoint)) == 0
    err = capsys.readouterr().err
    assert "\r" not in err and "2/2" not in err


def test_export_shows_elapsed_time_on_a_terminal(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    terminal = _terminal(monkeypatch)
    assert main(["export", "pointpillars", "--preset", "tiny", "--out", str(tmp_path / "pp")]) == 0
    err = terminal.getvalue()
    assert "\rtp export: pointpillars (tiny): exporting the two graphs, linting dense.onnx for orin-dla-trt10 [00:0" \
        in err
    assert err.endswith("\r")


def test_elapsed_line_is_silent_for_quick_work(monkeypatch: pytest.MonkeyPatch) -> None:
    from tp_plugin.cli import progress

    terminal = _terminal(monkeypatch)
    monkeypatch.setattr(progress, "DELAY_S", 5.0)
    with progress.elapsed("quick"):
        time.sleep(0.2)
    with progress.elapsed("quiet", quiet=True):
        pass
    with progress.counting(3, "count") as done:
        done(3)
    assert terminal.getvalue() == ""
