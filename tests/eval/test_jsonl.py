"""JSON Lines box files: exact round trip, grouping by frame, and one clear error per bad line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tp_plugin.data.types import Boxes
from tp_plugin.eval.jsonl import JsonlError, read_boxes_jsonl, write_boxes_jsonl

GOOD = {"frame": "000001", "class": "Vehicle", "x": 10.5, "y": -2, "z": 0.3,
        "length": 4.5, "width": 1.9, "height": 1.6, "yaw": 0.25}


def write_lines(path: Path, objects: list) -> Path:
    path.write_text("".join((o if isinstance(o, str) else json.dumps(o)) + "\n" for o in objects))
    return path


def test_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = {}
    for name in ("b", "a", "c"):  # not sorted: the order of first appearance is kept
        n = int(rng.integers(1, 6))
        frames[name] = Boxes(rng.normal(0, 50, (n, 3)), rng.uniform(0.1, 5, (n, 3)), rng.uniform(-3, 3, n),
                             rng.integers(0, 3, n), ignore=rng.random(n) < 0.5)
    assert write_boxes_jsonl(tmp_path / "gt.jsonl", frames) == sum(len(b) for b in frames.values())
    back = read_boxes_jsonl(tmp_path / "gt.jsonl", "gt")
    assert list(back) == ["b", "a", "c"]
    for name, b in frames.items():
        for attr in ("center", "size", "yaw", "label", "ignore"):
            np.testing.assert_array_equal(getattr(back[name], attr), getattr(b, attr))
        assert back[name].score is None
    preds = {k: Boxes(b.center, b.size, b.yaw, b.label, score=rng.uniform(0, 1, len(b))) for k, b in frames.items()}
    write_boxes_jsonl(tmp_path / "pred.jsonl", preds)
    back = read_boxes_jsonl(tmp_path / "pred.jsonl", "pred")
    for name, b in preds.items():
        np.testing.assert_array_equal(back[name].score, b.score)
        assert not back[name].ignore.any()
    assert "ignore" not in (tmp_path / "pred.jsonl").read_text()


def test_interleaved_frames_blank_lines_and_integers(tmp_path: Path) -> None:
    rows = [GOOD, {**GOOD, "frame": "2", "class": "Pedestrian"}, "", "   ",
            {**GOOD, "x": 1, "ignore": True}, {**GOOD, "y": 3, "ignore": False}]  # a repeat of GOOD is refused
    got = read_boxes_jsonl(write_lines(tmp_path / "gt.jsonl", rows), "gt")
    assert list(got) == ["000001", "2"]
    np.testing.assert_array_equal(got["000001"].center[:, 0], [10.5, 1.0, 10.5])
    np.testing.assert_array_equal(got["000001"].ignore, [False, True, False])
    np.testing.assert_array_equal(got["2"].label, [2])


@pytest.mark.parametrize(
    ("kind", "bad", "message"),
    [
        ("gt", '{"frame": "1", "class": ', r":3: not valid JSON"),
        ("gt", "[1, 2]", r":3: expected a JSON object, got list"),
        ("gt", {**GOOD, "class": "Car"},
         r":3: unknown class 'Car'; valid classes: Vehicle, VulnerableVehicle, Pedestrian"),
        ("gt", {k: v for k, v in GOOD.items() if k != "yaw"}, r":3: missing key\(s\) yaw"),
        ("gt", {**GOOD, "lenght": 4.0}, r":3: unknown key\(s\) lenght; allowed: "),
        ("gt", {**GOOD, "score": 0.5}, r":3: unknown key\(s\) score \(score is for predictions only\)"),
        ("pred", {**GOOD, "score": 0.5, "ignore": True}, r":3: unknown key\(s\) ignore \(ignore is for ground"),
        ("pred", GOOD, r":3: missing key\(s\) score"),
        ("pred", {**GOOD, "score": 1.5}, r":3: 'score' must be in \[0, 1\]"),
        ("gt", {**GOOD, "x": "10"}, r":3: 'x' must be a finite number, got '10'"),
        ("gt", {**GOOD, "yaw": True}, r":3: 'yaw' must be a finite number"),
        ("gt", '{"frame": "1", "class": "Vehicle", "x": NaN, "y": 0, "z": 0, "length": 1, "width": 1, '
               '"height": 1, "yaw": 0}', r":3: 'x' must be a finite number, got nan"),
        ("gt", {**GOOD, "width": 0}, r":3: 'width' must be > 0"),
        ("gt", {**GOOD, "frame": 7}, r":3: 'frame' must be a non-empty string"),
        ("gt", {**GOOD, "ignore": "yes"}, r":3: 'ignore' must be true or false"),
        ("gt", json.dumps(GOOD)[:-1] + ', "x": 99}', r":3: key 'x' appears twice"),  # json keeps the last
    ],
)
def test_bad_lines_name_file_and_line(tmp_path: Path, kind: str, bad: object, message: str) -> None:
    first = {**GOOD, "score": 0.5} if kind == "pred" else GOOD
    path = write_lines(tmp_path / "boxes.jsonl", [first, "", bad])  # the bad one is line 3
    with pytest.raises(JsonlError, match=message) as info:
        read_boxes_jsonl(path, kind)
    assert str(info.value).startswith(f"{path}:3: ")
    assert "\n" not in str(info.value)


def test_missing_and_binary_files(tmp_path: Path) -> None:
    with pytest.raises(JsonlError, match="cannot read"):
        read_boxes_jsonl(tmp_path / "nope.jsonl", "gt")
    (tmp_path / "bin.jsonl").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(JsonlError, match="not UTF-8"):
        read_boxes_jsonl(tmp_path / "bin.jsonl", "gt")
    with pytest.raises(ValueError, match="kind"):
        read_boxes_jsonl(tmp_path / "bin.jsonl", "truth")  # type: ignore[arg-type]


def test_write_is_atomic_and_leaves_no_temp_files(tmp_path: Path) -> None:
    target = tmp_path / "out.jsonl"
    target.write_text("old\n")
    bad = {"f": Boxes(np.zeros((1, 3)), np.ones((1, 3)), np.zeros(1), np.array([7]))}
    with pytest.raises(ValueError, match="label 7"):
        write_boxes_jsonl(target, bad)
    assert target.read_text() == "old\n"  # untouched on failure
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.jsonl"]
    write_boxes_jsonl(target, {})
    assert target.read_text() == ""
