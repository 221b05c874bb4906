"""`tp eval` with input a new user got wrong: box lines listed twice, a reader that stops early (`| head`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tp_plugin.cli.main import main
from tp_plugin.data.types import Boxes
from tp_plugin.eval.jsonl import JsonlError, read_boxes_jsonl, write_boxes_jsonl

BOX = {"class": "Vehicle", "x": 10, "y": 1, "z": 0.5, "length": 4.5, "width": 1.9, "height": 1.6, "yaw": 0.1}


@pytest.fixture
def files(tmp_path: Path) -> tuple[Path, Path]:
    """Ground truth of 3 frames and predictions equal to it (mAP 1)."""
    rng = np.random.default_rng(0)
    gt, pred = {}, {}
    for f in range(3):
        n = 5
        centre = np.column_stack([rng.uniform(5, 60, n), rng.uniform(-20, 20, n), np.zeros(n)])
        size, yaw, label = rng.uniform(1, 5, (n, 3)), rng.uniform(-3, 3, n), rng.integers(0, 3, n)
        gt[f"{f:06d}"] = Boxes(centre, size, yaw, label)
        pred[f"{f:06d}"] = Boxes(centre, size, yaw, label, score=np.full(n, 0.9))
    write_boxes_jsonl(tmp_path / "gt.jsonl", gt)
    write_boxes_jsonl(tmp_path / "pred.jsonl", pred)
    return tmp_path / "gt.jsonl", tmp_path / "pred.jsonl"


def one_error(capsys: pytest.CaptureFixture[str]) -> str:
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and captured.out == "", captured
    return err


# -- every line twice -----------------------------------------------------------------------------------
def test_every_ground_truth_line_twice_is_refused_with_both_line_numbers(files, tmp_path, capsys):
    gt, pred = files
    lines = gt.read_text().splitlines()
    twice = tmp_path / "twice.jsonl"
    twice.write_text("\n".join(lines + lines) + "\n")
    first = json.loads(lines[0])["frame"]
    assert main(["eval", "--gt", str(twice), "--pred", str(pred)]) == 2
    assert one_error(capsys) == (f"tp eval: error: {twice}:{len(lines) + 1}: repeats line 1 (the same box of "
                                 f"frame {first!r}); a box listed twice counts twice: remove the repeated lines")


def test_a_repeated_prediction_line_is_refused(files, tmp_path, capsys):
    gt, pred = files
    lines = pred.read_text().splitlines()
    again = tmp_path / "again.jsonl"
    again.write_text("\n".join([*lines[:3], lines[1], *lines[3:]]) + "\n")
    assert main(["eval", "--gt", str(gt), "--pred", str(again)]) == 2
    assert one_error(capsys).startswith(f"tp eval: error: {again}:4: repeats line 2 (the same box of frame ")


def test_the_same_box_written_differently_is_a_repeat_and_a_frame_listed_twice_is_not(tmp_path):
    path = tmp_path / "gt.jsonl"
    reordered = dict(reversed(list({"frame": "a", **BOX}.items())))
    path.write_text("\n".join(json.dumps(r) for r in ({"frame": "a", **BOX}, {**reordered, "x": 10.0})) + "\n")
    with pytest.raises(JsonlError, match=r"gt\.jsonl:2: repeats line 1 \(the same box of frame 'a'\)"):
        read_boxes_jsonl(path, "gt")
    moved = {"frame": "a", **BOX, "x": 10.5}
    path.write_text("\n".join(json.dumps(r) for r in ({"frame": "a"}, {"frame": "a", **BOX}, moved, {"frame": "a"},
                                                      {"frame": "b", **BOX})) + "\n")
    frames = read_boxes_jsonl(path, "gt")  # frame-only lines merge; equal boxes of two frames are two boxes
    assert {f: len(b) for f, b in frames.items()} == {"a": 2, "b": 1}


# -- a reader that stops early --------------------------------------------------------------------------
@pytest.mark.parametrize("buffered", [False, True], ids=["unbuffered", "buffered"])
def test_json_is_written_and_the_exit_is_quiet_when_stdout_is_closed(files, tmp_path, buffered,
                                                                      tp_with_closed_stdout):
    gt, pred = files
    out = tmp_path / "m.json"
    done = tp_with_closed_stdout(["eval", "--gt", str(gt), "--pred", str(pred), "--json", str(out)], buffered)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert json.loads(out.read_text())["mAP"] == pytest.approx(1.0)
