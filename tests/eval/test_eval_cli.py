"""`tp eval`: the table, the JSON contract, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tp_plugin.cli.main import main
from tp_plugin.data.types import Boxes
from tp_plugin.eval.jsonl import read_boxes_jsonl, write_boxes_jsonl
from tp_plugin.eval.metrics import evaluate

TP = Path(sys.executable).with_name("tp")


@pytest.fixture
def files(tmp_path: Path) -> tuple[Path, Path]:
    rng = np.random.default_rng(0)
    gt, pred = {}, {}
    for f in range(6):
        n = 12
        centre = np.column_stack([rng.uniform(2, 160, n), rng.uniform(-30, 30, n), np.zeros(n)])
        size, yaw, label = rng.uniform(0.5, 5, (n, 3)), rng.uniform(-3, 3, n), rng.integers(0, 3, n)
        gt[f"{f:06d}"] = Boxes(centre, size, yaw, label, ignore=np.arange(n) == 0)
        keep = rng.random(n) < 0.8
        pred[f"{f:06d}"] = Boxes(centre[keep] + rng.normal(0, 0.4, (keep.sum(), 3)), size[keep] * 1.1,
                                 yaw[keep] + 0.1, label[keep], score=rng.uniform(0.05, 1, keep.sum()))
    write_boxes_jsonl(tmp_path / "gt.jsonl", gt)
    write_boxes_jsonl(tmp_path / "pred.jsonl", pred)
    return tmp_path / "gt.jsonl", tmp_path / "pred.jsonl"


def test_prints_table_and_writes_json(files: tuple[Path, Path], tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    gt, pred = files
    out = tmp_path / "metrics.json"
    assert main(["eval", "--gt", str(gt), "--pred", str(pred), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    expected = evaluate(read_boxes_jsonl(gt, "gt"), read_boxes_jsonl(pred, "pred"))
    for needle in ("NDS", "mATE", "mASE", "mAOE", "mAP", "AP Vehicle", "AP VulnerableVehicle", "AP Pedestrian",
                   "[0, 50)", "[50, 100)", "[100, inf)", f"{expected.nds:.3f}", f"{expected.mate:.3f}"):
        assert needle in text, needle
    data = json.loads(out.read_text())
    assert data["NDS"] == pytest.approx(expected.nds)
    assert data["classes"]["Vehicle"]["AP"] == pytest.approx(expected.classes["Vehicle"].ap)
    assert set(data["bins"]) == {"0-50", "50-100", "100-inf"}
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp files left


def test_max_range_option(files: tuple[Path, Path], tmp_path: Path) -> None:
    gt, pred = files
    out = tmp_path / "m.json"
    assert main(["eval", "--gt", str(gt), "--pred", str(pred), "--json", str(out), "--max-range", "90"]) == 0
    assert all(v is None for v in json.loads(out.read_text())["bins"]["100-inf"].values())


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ('{"frame": "x", "class": "Truck", "x": 1, "y": 0, "z": 0, "length": 1, "width": 1, "height": 1, '
         '"yaw": 0, "score": 0.5}', "unknown class 'Truck'; valid classes: Vehicle, VulnerableVehicle, Pedestrian"),
        ("{not json", "not valid JSON"),
    ],
)
def test_bad_prediction_line_fails_with_line_number(files: tuple[Path, Path], line: str, message: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    gt, pred = files
    count = len(pred.read_text().splitlines())
    with pred.open("a") as fh:
        fh.write(line + "\n")
    assert main(["eval", "--gt", str(gt), "--pred", str(pred)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"tp eval: error: {pred}:{count + 1}: ") and message in err
    assert len(err.strip().splitlines()) == 1


def test_input_errors(files: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gt, pred = files
    cases = [
        (["--gt", str(tmp_path / "missing.jsonl"), "--pred", str(pred)], "cannot read"),
        (["--gt", str(gt), "--pred", str(pred), "--json", str(tmp_path / "no" / "m.json")], "does not exist"),
        (["--gt", str(gt), "--pred", str(pred), "--max-range", "0"], "--max-range must be > 0"),
    ]
    empty = tmp_path / "empty.jsonl"
    empty.write_text("\n")
    cases.append((["--gt", str(empty), "--pred", str(pred)], "no ground-truth boxes"))
    other = tmp_path / "other.jsonl"
    other.write_text(pred.read_text().replace('"frame": "0000', '"frame": "zz'))
    cases.append((["--gt", str(gt), "--pred", str(other)], "wrong files?"))
    far = tmp_path / "far.jsonl"
    far.write_text('{"frame": "a", "class": "Vehicle", "x": 400, "y": 0, "z": 0, "length": 4, "width": 2, '
                   '"height": 1.5, "yaw": 0}\n')
    cases.append((["--gt", str(far), "--pred", str(empty)], "nothing to evaluate"))
    (tmp_path / "folder.json").mkdir()
    cases.append((["--gt", str(gt), "--pred", str(pred), "--json", str(tmp_path / "folder.json")],
                  "is a directory"))
    for argv, message in cases:
        assert main(["eval", *argv]) == 2, argv
        captured = capsys.readouterr()
        err = captured.err
        assert err.startswith("tp eval: error: ") and message in err, (argv, err)
        assert "Traceback" not in err and err.count("\n") == 1
        assert captured.out == "", argv  # refused before any table is printed


def test_empty_predictions_score_zero(files: tuple[Path, Path], tmp_path: Path) -> None:
    gt, _ = files
    empty, out = tmp_path / "none.jsonl", tmp_path / "m.json"
    empty.write_text("")
    assert main(["eval", "--gt", str(gt), "--pred", str(empty), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["mAP"] == 0.0 and data["NDS"] == 0.0 and data["mATE"] == 1.0


def test_real_subprocess(files: tuple[Path, Path], tmp_path: Path) -> None:
    gt, pred = files
    done = subprocess.run([str(TP), "eval", "--gt", str(gt), "--pred", str(pred), "--json",
                           str(tmp_path / "s.json")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "AP per BEV range bin" in done.stdout and (tmp_path / "s.json").exists()
    bad = subprocess.run([str(TP), "eval", "--gt", str(gt)], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--pred" in bad.stderr and "Traceback" not in bad.stderr
