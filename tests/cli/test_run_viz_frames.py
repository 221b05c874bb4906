"""`tp run --data synthetic` names frames as the dataset does, so `tp viz --pred` draws them; one split
default (val) and one dataset-preset flag (`--data-preset`) across run, eval, viz and data."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from tp_plugin.cli.main import main
from tp_plugin.eval.jsonl import read_boxes_jsonl

KEYFRAME = "synthetic-val-s0-000000"


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = tmp_path_factory.mktemp("export") / "pp"
        assert main(["export", "pointpillars", "--preset", "tiny", "--out", str(out)]) == 0
    finally:
        torch.set_num_threads(before)
    return out


def test_viz_draws_the_predictions_tp_run_wrote(export_dir: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    pred = tmp_path / "pred.jsonl"
    assert main(["run", str(export_dir), "--data", "synthetic", "--frames", "3", "--score-threshold", "0.01",
                 "--out", str(pred), "--quiet"]) == 0
    frames = read_boxes_jsonl(pred, "pred")
    assert list(frames) == [f"{KEYFRAME}-past02", f"{KEYFRAME}-past01", KEYFRAME]
    capsys.readouterr()
    png = tmp_path / "pred.png"
    assert main(["viz", "--data", "synthetic", "--preset", "fast", "--pred", str(pred), "--out", str(png)]) == 0
    out, err = capsys.readouterr()
    assert "has no boxes for frame" not in err
    assert out.startswith(f"wrote {png} ({KEYFRAME}: ") and f", {len(frames[KEYFRAME])} predictions)" in out


def test_viz_defaults_to_the_val_split(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["viz", "--data", "synthetic", "--preset", "fast", "--past", "0", "--out",
                 str(tmp_path / "a.png")]) == 0
    assert f"({KEYFRAME}: " in capsys.readouterr().out
    assert main(["viz", "--data", "synthetic", "--preset", "fast", "--past", "0", "--split", "train", "--out",
                 str(tmp_path / "b.png")]) == 0
    assert "(synthetic-train-s0-000000: " in capsys.readouterr().out


def _help(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main([*argv, "--help"]) == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("argv", [["viz"], ["run"], ["eval"], ["data", "synthetic-drive"]])
def test_one_dataset_preset_flag(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    text = _help(capsys, argv)
    assert "--data-preset" in text
    assert "--lidar" not in text  # the old names stay accepted, unlisted
    if argv != ["eval"]:  # tp eval --preset is the model's preset
        assert re.search(r"(?<![\w-])--preset\b", text) is None


def test_old_flag_spellings_still_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for flag in ("--data-preset", "--lidar"):
        out = tmp_path / flag.strip("-")
        assert main(["data", "synthetic-drive", "--out", str(out), "--frames", "1", "--scans-per-frame", "1",
                     flag, "fast", "--quiet"]) == 0
        assert json.loads((out / "drive.json").read_text())["lidar"] == "fast"
    for flag in ("--data-preset", "--preset"):
        assert main(["viz", "--data", "synthetic", flag, "fast", "--past", "0", "--out",
                     str(tmp_path / "v.png")]) == 0
    assert main(["viz", "--scans", str(tmp_path), "--data-preset", "fast", "--out", str(tmp_path / "w.png")]) == 2
    assert "--data-preset and --root apply to --data only" in capsys.readouterr().err


def test_run_takes_both_preset_spellings(export_dir: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    results = []
    for flag in ("--data-preset", "--lidar"):
        pred = tmp_path / f"{flag.strip('-')}.jsonl"
        assert main(["run", str(export_dir), "--data", "synthetic", "--frames", "1", flag, "paper",
                     "--score-threshold", "0.01", "--out", str(pred), "--quiet"]) == 0
        results.append(pred.read_text())
    assert results[0] == results[1]
    assert main(["run", str(export_dir), "--data", "synthetic", "--data-preset", "huge"]) == 2
    assert "invalid choice" in capsys.readouterr().err
