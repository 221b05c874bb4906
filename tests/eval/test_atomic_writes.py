"""Atomic writes (tp_plugin.atomic) and the writers built on it: metrics JSON, JSONL boxes, BEV PNGs."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

from tp_plugin import atomic
from tp_plugin.atomic import write_bytes_atomic, write_text_atomic
from tp_plugin.data.types import Boxes, Scan
from tp_plugin.eval.jsonl import read_boxes_jsonl, write_boxes_jsonl
from tp_plugin.eval.metrics import evaluate
from tp_plugin.eval.report import write_json
from tp_plugin.viz import render_bev


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_replaces_whole_file_with_the_usual_permissions(tmp_path, umask_022):
    target = tmp_path / "out.txt"
    write_text_atomic(target, "first\n")
    write_text_atomic(target, "second ü\n")
    assert target.read_text(encoding="utf-8") == "second ü\n"
    assert mode(target) == 0o644  # mkstemp alone would leave 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_failed_replace_keeps_the_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")

    def refuse(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", refuse)
    with pytest.raises(OSError, match="No space left"):
        write_bytes_atomic(target, b"new" * 1000)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_missing_folder_raises_and_creates_nothing(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_text_atomic(tmp_path / "no" / "x.json", "{}")
    assert list(tmp_path.iterdir()) == []


def test_every_writer_gives_readable_files(tmp_path, umask_022):
    gt = {"a": Boxes(np.array([[10.0, 0, 0]]), np.array([[4.0, 2, 1.5]]), np.zeros(1), np.zeros(1, np.int64))}
    pred = {"a": Boxes(gt["a"].center, gt["a"].size, gt["a"].yaw, gt["a"].label, score=np.array([0.8]))}
    write_boxes_jsonl(tmp_path / "gt.jsonl", gt)
    write_json(tmp_path / "m.json", evaluate(gt, pred))
    render_bev(tmp_path / "bev.png", Scan(np.zeros((1, 4), np.float32), 0.0, np.eye(4)), gt=gt["a"])
    assert {p.name: mode(p) for p in tmp_path.iterdir()} == {"gt.jsonl": 0o644, "m.json": 0o644, "bev.png": 0o644}
    assert read_boxes_jsonl(tmp_path / "gt.jsonl", "gt")["a"].center.tolist() == [[10.0, 0.0, 0.0]]
