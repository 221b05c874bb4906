"""`tp viz` from the command line: synthetic frames, recorded drives, JSONL boxes, one-line errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from tp_plugin.cli.main import main

from .conftest import REAL_DRIVE

TP = Path(sys.executable).with_name("tp")


def is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_synthetic_frame_with_gt_and_predictions(tmp_path, capsys, fast_ds):
    from tp_plugin.eval.jsonl import write_boxes_jsonl

    frame = fast_ds[4]
    # The CLI builds the fast preset with its own num_past; the boxes and frame id are the same.
    pred = frame.boxes.select(np.arange(len(frame.boxes)) < 5)
    pred.score = np.linspace(0.9, 0.5, len(pred))
    write_boxes_jsonl(tmp_path / "pred.jsonl", {frame.frame_id: pred})
    write_boxes_jsonl(tmp_path / "gt.jsonl", {frame.frame_id: frame.boxes})
    out = tmp_path / "bev.png"
    rc = main(["viz", "--data", "synthetic", "--preset", "fast", "--split", "train", "--index", "4", "--past", "3",
               "--pred", str(tmp_path / "pred.jsonl"), "--gt", str(tmp_path / "gt.jsonl"), "--out", str(out)])
    assert rc == 0 and is_png(out)
    said = capsys.readouterr().out
    assert "wrote" in said and frame.frame_id in said and "5 predictions" in said


def test_recorded_drive(tmp_path, capsys):
    out = tmp_path / "drive.png"
    rc = main(["viz", "--scans", REAL_DRIVE, "--sensor-height", "1.97", "--index", "2", "--color", "age",
               "--x-range", "-60", "60", "--out", str(out)])
    assert rc == 0 and is_png(out)
    assert "000002: keyframe + 2 past scans" in capsys.readouterr().out


def bad(tmp_path):
    out = str(tmp_path / "x.png")
    (tmp_path / "broken.jsonl").write_text('{"frame": "a", "class": "Truck"}\n')
    return [
        (["viz", "--data", "synthetik", "--out", out], "synthetic"),
        (["viz", "--data", "synthetic", "--preset", "fast", "--index", "5000", "--out", out], "out of range"),
        (["viz", "--data", "synthetic", "--preset", "fast", "--split", "dev", "--out", out], "split"),
        (["viz", "--data", "synthetic", "--out", str(tmp_path / "x.jpg")], ".png"),
        (["viz", "--data", "synthetic", "--out", str(tmp_path / "no" / "x.png")], "does not exist"),
        (["viz", "--data", "synthetic", "--preset", "fast", "--pred", str(tmp_path / "broken.jsonl"),
          "--out", out], "broken.jsonl:1"),
        (["viz", "--scans", str(tmp_path / "nowhere"), "--out", out], "not a folder"),
        (["viz", "--scans", str(tmp_path), "--out", out], "poses.jsonl"),
        (["viz", "--data", "synthetic", "--scans", str(tmp_path), "--out", out], "not allowed with"),
        (["viz", "--data", "synthetic", "--past", "-1", "--out", out], "--past"),
        (["viz", "--data", "synthetic", "--x-range", "5", "1", "--out", out], "MIN < MAX"),
        (["viz", "--data", "synthetic", "--sensor-height", "2", "--out", out], "--scans only"),
        (["viz", "--data", "synthetic", "--x-range", "0", "inf", "--out", out], "finite MIN < MAX"),
        (["viz", "--data", "synthetic", "--y-range", "nan", "1", "--out", out], "finite MIN < MAX"),
        (["viz", "--data", "synthetic", "--min-score", "nan", "--out", out], "--min-score must be in [0, 1]"),
        (["viz", "--data", "synthetic", "--min-score", "2", "--out", out], "--min-score must be in [0, 1]"),
        (["viz", "--data", "synthetic", "--out", str(tmp_path)], "is a directory"),
        (["viz", "--scans", REAL_DRIVE, "--sensor-height", "-1.9", "--out", out], "cannot be negative"),
    ]


def exit_code(argv: list[str]) -> int:
    """main()'s return value, or the code of the SystemExit argparse raises for usage errors."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code)


def test_bad_input_exits_2_with_one_line(tmp_path, capsys):
    for argv, words in bad(tmp_path):
        rc = exit_code(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2, argv
        assert len(err) == 1 and err[0].startswith("tp") and "error" in err[0] and words in err[0], (argv, err)
    assert not (tmp_path / "x.png").exists()


def test_real_subprocess(tmp_path):
    out = tmp_path / "sub.png"
    done = subprocess.run([str(TP), "viz", "--data", "synthetic", "--preset", "fast", "--split", "val",
                           "--index", "1", "--past", "2", "--out", str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert is_png(out) and "wrote" in done.stdout
    done = subprocess.run([str(TP), "viz", "--data", "synthetic", "--index", "-99999", "--out", str(out)],
                          capture_output=True, text=True)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.strip() == "tp viz: error: --index -99999 is out of range: the dataset has 1000 frames"
    assert done.stderr.count("\n") == 1
