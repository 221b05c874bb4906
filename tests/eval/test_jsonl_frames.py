"""Frame-only lines (an annotated frame without boxes) and `tp eval --gt-frames-only`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tp_plugin.cli.main import main
from tp_plugin.data.types import Boxes
from tp_plugin.eval.jsonl import JsonlError, read_boxes_jsonl, write_boxes_jsonl
from tp_plugin.eval.metrics import evaluate
from tp_plugin.eval.report import result_to_json

BOX = {"class": "Vehicle", "x": 20.0, "y": 1.0, "z": 0.5, "length": 4.5, "width": 1.9, "height": 1.6, "yaw": 0.1}


def write_lines(path: Path, objects: list[dict]) -> Path:
    path.write_text("".join(json.dumps(o) + "\n" for o in objects))
    return path


def boxes(n: int, x0: float = 20.0, score: float | None = None) -> Boxes:
    centre = np.column_stack([x0 + 10.0 * np.arange(n), np.zeros(n), np.full(n, 0.5)])
    return Boxes(centre, np.tile([4.5, 1.9, 1.6], (n, 1)), np.zeros(n), np.zeros(n, np.int64),
                 score=None if score is None else np.full(n, score))


@pytest.mark.parametrize("kind", ["gt", "pred"])
def test_frame_only_line_reads_as_an_empty_frame_merged_in_order(tmp_path: Path, kind: str) -> None:
    box = {**BOX, "score": 0.5} if kind == "pred" else BOX
    rows = [{"frame": "empty"}, {"frame": "a", **box}, {"frame": "b"}, {"frame": "b", **box}, {"frame": "a"}]
    got = read_boxes_jsonl(write_lines(tmp_path / "f.jsonl", rows), kind)  # type: ignore[arg-type]
    assert list(got) == ["empty", "a", "b"]
    assert [len(got[f]) for f in got] == [0, 1, 1]
    assert got["empty"].center.shape == (0, 3) and got["empty"].ignore.shape == (0,)
    assert (got["empty"].score is None) == (kind == "gt")


def test_writer_lists_zero_box_frames_and_round_trips(tmp_path: Path) -> None:
    frames = {"a": boxes(2), "none": Boxes.empty(), "b": boxes(1)}
    path = tmp_path / "gt.jsonl"
    assert write_boxes_jsonl(path, frames) == 3  # boxes, not lines
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert lines[2] == {"frame": "none"} and len(lines) == 4
    back = read_boxes_jsonl(path, "gt")
    assert list(back) == ["a", "none", "b"] and [len(b) for b in back.values()] == [2, 0, 1]
    pred = tmp_path / "pred.jsonl"
    assert write_boxes_jsonl(pred, {"p": Boxes.empty(with_score=True)}) == 0
    assert pred.read_text() == '{"frame": "p"}\n' and len(read_boxes_jsonl(pred, "pred")["p"]) == 0


@pytest.mark.parametrize(
    ("bad", "message"),
    [({"frame": 7}, "'frame' must be a non-empty string"), ({"frame": ""}, "'frame' must be a non-empty string"),
     ({"frame": "a", "ignore": True}, "missing key(s) class")],  # not frame-only: a box line missing keys
)
def test_bad_frame_only_lines(tmp_path: Path, bad: dict, message: str) -> None:
    with pytest.raises(JsonlError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_boxes_jsonl(write_lines(tmp_path / "f.jsonl", [bad]), "gt")


@pytest.fixture
def files(tmp_path: Path) -> tuple[Path, Path]:
    """Ground truth: frame a with boxes, frame b annotated with none. Predictions on a, b and c."""
    gt, pred = tmp_path / "gt.jsonl", tmp_path / "pred.jsonl"
    write_boxes_jsonl(gt, {"a": boxes(3), "b": Boxes.empty()})
    write_boxes_jsonl(pred, {"a": boxes(2, score=0.8), "b": boxes(1, 60.0, score=0.9),
                             "c": boxes(4, 25.0, score=0.95)})  # false positives score above the true ones
    return gt, pred


def test_gt_frames_only_scores_the_listed_frames(files: tuple[Path, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    gt, pred = files
    out_all, out_gt = tmp_path / "all.json", tmp_path / "gt_only.json"
    assert main(["eval", "--gt", str(gt), "--pred", str(pred), "--json", str(out_all)]) == 0
    err = capsys.readouterr().err
    assert "1 prediction frame(s) are not in the ground truth" in err and "left out" not in err
    assert main(["eval", "--gt", str(gt), "--pred", str(pred), "--gt-frames-only", "--json", str(out_gt)]) == 0
    err = capsys.readouterr().err
    assert "--gt-frames-only: 1 prediction frame(s) not in the ground truth left out" in err
    assert "false positives" not in err
    g, p = read_boxes_jsonl(gt, "gt"), read_boxes_jsonl(pred, "pred")
    kept = {f: p[f] for f in ("a", "b")}  # b's box still counts: b is annotated (with no box)
    assert json.loads(out_gt.read_text()) == result_to_json(evaluate(g, kept))
    assert json.loads(out_all.read_text()) == result_to_json(evaluate(g, p))
    assert json.loads(out_gt.read_text())["mAP"] > json.loads(out_all.read_text())["mAP"]
    assert result_to_json(evaluate(g, kept))["mAP"] < result_to_json(evaluate(g, {"a": p["a"]}))["mAP"]


def test_gt_frames_only_without_extra_frames_changes_nothing(files: tuple[Path, Path], tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    gt, _ = files
    pred = tmp_path / "p2.jsonl"
    write_boxes_jsonl(pred, {"a": boxes(2, score=0.8)})
    assert main(["eval", "--gt", str(gt), "--pred", str(pred), "--gt-frames-only"]) == 0
    assert "note" not in capsys.readouterr().err
    other = tmp_path / "other.jsonl"
    write_boxes_jsonl(other, {"zz": boxes(1, score=0.8)})
    assert main(["eval", "--gt", str(gt), "--pred", str(other), "--gt-frames-only"]) == 2  # wrong files
    assert "wrong files?" in capsys.readouterr().err
