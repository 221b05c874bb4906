"""The commands `summary.md` suggests work from the folder `tp demo` ran in (paths as --out spelt them)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tp_plugin.cli import demo as d
from tp_plugin.cli.demo_steps import summary_markdown
from tp_plugin.cli.main import main
from tp_plugin.data.types import Boxes
from tp_plugin.eval.jsonl import write_boxes_jsonl


def _summary(final: Path) -> dict[str, Any]:
    """The keys summary_markdown reads, as Demo.run fills them for a demo written to `final`."""
    metrics = {"NDS": 0.5, "mAP": 0.4, "mAP_by_bin": {"0-50": 0.6, "50-100": 0.3, "100-inf": None}}
    return {
        "model": "timepillars", "preset": "lite-120m", "weights": d.WEIGHTS, "sha256": "0" * 64,
        "parameters": 1000, "baseline": {"weights": d.BASELINE},
        "drive": {"scenes": 2, "seed": 0, "scans_per_scene": 3, "points_per_scan": 100},
        "export": {"directory": str(final / "export"), "target": d.TARGET},
        "runtime": {"median_ms": 10.0},
        "metrics": {"TimePillars": metrics, "PointPillars": metrics},
        "seconds": {"load": 1.0, "total": 2.0},
        "files": {name: str(final / name) for name in d.OUTPUTS},
    }


@pytest.mark.parametrize("out", ["runs/demo", "my demo"])
def test_next_commands_run_from_where_the_demo_ran(out: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    final = Path(out)
    (final / "export").mkdir(parents=True)
    boxes = {"k": Boxes(np.array([[10.0, 0.0, 0.0]]), np.full((1, 3), 2.0), np.zeros(1), np.zeros(1, np.int64))}
    write_boxes_jsonl(final / "ground_truth.jsonl", boxes)
    boxes["k"].score = np.ones(1)
    write_boxes_jsonl(final / "predictions.jsonl", boxes)
    (final / "export" / "dense.onnx").write_bytes(b"")
    text = summary_markdown(_summary(final), "lint: pass", "parity ok")
    line = next(line for line in text.splitlines() if line.startswith("Next"))
    commands = [shlex.split(c) for c in re.findall(r"`([^`]+)`", line)]
    assert [c[0] for c in commands] == ["tp", "tp", "tp-lint"]
    assert Path(commands[2][1]) == final / "export" / "dense.onnx"
    assert commands[0][1] == "eval"
    assert main(commands[0][1:]) == 0  # the suggested `tp eval` runs as written, from here
    assert "mAP" in capsys.readouterr().out
