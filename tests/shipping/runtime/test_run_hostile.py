"""`tp run` and StreamingDetector with input a new user got wrong.

All-NaN drives, a reader that stops early (`| head`), bad break limits, a dropped pose line and a
pose 1e300 m away: each is one clear line (or a clean skip), never a silent result or a numpy warning.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from tp_plugin.cli.main import main
from tp_plugin.data.types import Scan
from tp_plugin.eval.jsonl import read_boxes_jsonl

STREAM_MODEL = os.environ.get("TP_TEST_STREAM_MODEL", "timepillars")
STATE = re.compile(r"^(\d{6})  (carry|reset)  ", re.MULTILINE)


def write_drive(folder: Path, n: int = 4, nan: bool = False, far: int | None = None) -> list[str]:
    """n scans at 10 Hz (all-NaN points with `nan`, scan `far` 1e300 m away); returns the poses lines."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    lines = []
    for k in range(n):
        pts = np.column_stack([rng.uniform(0, 25, 800), rng.uniform(-12, 12, 800), rng.uniform(-1, 2, 800),
                               rng.uniform(0, 1, 800)]).astype(np.float32)
        np.save(folder / f"{k:06d}.npy", np.full_like(pts, np.nan) if nan else pts)
        pose = np.eye(4)
        pose[0, 3] = 1e300 if k == far else 0.5 * k
        lines.append(json.dumps({"file": f"{k:06d}.npy", "timestamp": 0.1 * k, "pose": pose.tolist()}))
    (folder / "poses.jsonl").write_text("\n".join(lines) + "\n")
    return lines


def run_drive(folder: Path, drive: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str, str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = main(["run", str(folder), "--scans", str(drive), "--threads", "1", *extra])
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in caught]
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    return rc, captured.out, captured.err


# -- every scan all-NaN -----------------------------------------------------------------------------------
def test_a_drive_of_all_nan_scans_is_no_usable_scans_and_no_file(exported, tmp_path, capsys):
    _, folder = exported(STREAM_MODEL)
    write_drive(tmp_path / "drive", nan=True)
    pred = tmp_path / "pred.jsonl"
    rc, out, err = run_drive(folder, tmp_path / "drive", capsys, "--out", str(pred))
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert lines[-1] == f"tp run: error: {tmp_path / 'drive'}: no usable scans"
    assert lines[:-1] == [f"tp run: warning: {k:06d}.npy: all 800 points have NaN or inf coordinates; skipped"
                          for k in range(4)]
    assert not pred.exists()


# -- a reader that stops early ----------------------------------------------------------------------------
@pytest.mark.parametrize("buffered", [False, True], ids=["unbuffered", "buffered"])
def test_out_is_written_and_the_exit_is_quiet_when_stdout_is_closed(exported, tmp_path, buffered,
                                                                     tp_with_closed_stdout):
    _, folder = exported(STREAM_MODEL)
    pred, gt = tmp_path / "pred.jsonl", tmp_path / "gt.jsonl"
    done = tp_with_closed_stdout(["run", str(folder), "--data", "synthetic", "--frames", "3", "--threads", "1",
                                   "--out", str(pred), "--gt", str(gt)], buffered)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert len(read_boxes_jsonl(pred, "pred")) == 3 and len(read_boxes_jsonl(gt, "gt")) > 0


# -- break limits name the user's flag --------------------------------------------------------------------
@pytest.mark.parametrize(("flag", "value"), [("--max-time-gap", "-1"), ("--max-translation", "0"),
                                             ("--max-rotation", "nan")])
def test_a_bad_break_limit_names_the_flag_given(flag, value, exported, capsys):
    _, folder = exported(STREAM_MODEL)
    assert main(["run", str(folder), "--data", "synthetic", "--frames", "1", flag, value]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"tp run: error: {flag}: Input should be "), err


# -- a dropped pose line ----------------------------------------------------------------------------------
@pytest.mark.parametrize("how", ["missing", "bad-pose"])
def test_a_dropped_pose_line_is_one_warning_and_resets_the_next_scan(how, exported, tmp_path, capsys):
    _, folder = exported(STREAM_MODEL)
    drive = tmp_path / "drive"
    lines = write_drive(drive)
    if how == "missing":
        del lines[1]
    else:
        lines[1] = lines[1].replace("[[1.0, 0.0", "[[3.0, 0.0", 1)
    (drive / "poses.jsonl").write_text("\n".join(lines) + "\n")
    rc, out, err = run_drive(folder, drive, capsys)
    assert rc == 0
    assert STATE.findall(out) == [("000000", "reset"), ("000002", "reset"), ("000003", "carry")]
    about = [line for line in err.splitlines() if "000001" in line]
    words = "has no line in poses.jsonl" if how == "missing" else "does not have a rotation"
    assert len(about) == 1 and words in about[0], err
    assert "tp run: warning: 000002: state reset" in err


# -- a pose 1e300 m away ----------------------------------------------------------------------------------
def test_a_pose_1e300_m_away_is_one_warning_and_no_numpy_overflow(exported, tmp_path, capsys):
    _, folder = exported(STREAM_MODEL)
    write_drive(tmp_path / "drive", far=2)
    rc, out, err = run_drive(folder, tmp_path / "drive", capsys)
    assert rc == 0
    assert STATE.findall(out) == [("000000", "reset"), ("000001", "carry"), ("000003", "reset")]
    about = [line for line in err.splitlines() if "000002" in line]
    assert about == ["tp run: warning: 000002.npy: pose has a translation of 1e+300 m, beyond 1e+08 m "
                     "(no position on Earth); skipped"], err


def test_streaming_detector_resets_on_a_pose_1e300_m_away_without_overflow(exported):
    from tp_plugin.runtime import StreamingDetector

    _, folder = exported(STREAM_MODEL)
    detector = StreamingDetector(folder, threads=1)
    pts = np.random.default_rng(0).uniform(0, 20, (500, 4)).astype(np.float32)
    far = np.eye(4)
    far[1, 3] = -1e300
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy overflow warning fails the test
        detector.step(Scan(pts, 0.0, np.eye(4)))
        detector.step(Scan(pts, 0.1, far))
        assert detector.last.reset and detector.last.reason == "pose translation 1e+300 m is beyond 1e+08 m"
        detector.step(Scan(pts, 0.2, np.eye(4)))
    assert detector.last.reset and detector.last.reason == "start of stream"  # the far pose is never carried
