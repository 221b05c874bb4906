"""Recorded drives a new user got wrong: all-NaN scans, dropped pose lines, absurd poses, junk .npy files."""

from __future__ import annotations

import json
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest

from tp_plugin.cli.main import main
from tp_plugin.data import RecordedDrive
from tp_plugin.data.drive import DriveIssue


def points(seed: int, n: int = 500) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0, 40, n), rng.uniform(-10, 10, n), rng.uniform(-1, 2, n),
                            rng.uniform(0, 1, n)]).astype(np.float32)


def write_drive(folder: Path, n: int = 5, poses: dict[int, np.ndarray] | None = None) -> list[str]:
    """n scans at 10 Hz driving along x, and their poses.jsonl lines (returned, in order)."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = []
    for k in range(n):
        np.save(folder / f"{k:06d}.npy", points(k))
        pose = np.eye(4)
        pose[0, 3] = 0.5 * k
        pose = (poses or {}).get(k, pose)
        lines.append(json.dumps({"file": f"{k:06d}.npy", "timestamp": 0.1 * k, "pose": pose.tolist()}))
    (folder / "poses.jsonl").write_text("\n".join(lines) + "\n")
    return lines


def read(folder: Path) -> tuple[list, list[DriveIssue]]:
    drive = RecordedDrive(folder)
    reported: list[DriveIssue] = []
    return list(drive.scans(on_issue=reported.append)), reported


def about(issues: list[DriveIssue], name: str) -> list[str]:
    return [str(i) for i in issues if name in str(i)]


# -- every scan all-NaN -----------------------------------------------------------------------------
def test_all_nan_and_empty_scans_are_unusable_and_the_next_scan_resets(tmp_path):
    write_drive(tmp_path)
    np.save(tmp_path / "000001.npy", np.full((300, 4), np.nan, np.float32))
    np.save(tmp_path / "000003.npy", np.zeros((0, 4), np.float32))
    got, issues = read(tmp_path)
    assert [(s.name, s.after_gap) for s in got] == [("000000.npy", False), ("000002.npy", True),
                                                    ("000004.npy", True)]
    assert about(issues, "000001.npy") == ["000001.npy: all 300 points have NaN or inf coordinates; skipped"]
    assert about(issues, "000003.npy") == ["000003.npy: holds no points; skipped"]


def test_viz_of_a_drive_whose_scans_are_all_nan_says_no_usable_scans(tmp_path, capsys):
    drive = tmp_path / "drive"
    write_drive(drive, n=3)
    for k in range(3):
        np.save(drive / f"{k:06d}.npy", np.full((100, 4), np.nan, np.float32))
    out = tmp_path / "bev.png"
    assert main(["viz", "--scans", str(drive), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"tp viz: error: {drive}: no usable scans"
    assert all(line.startswith("tp viz: note: ") for line in err[:-1]) and len(err) == 4
    assert not out.exists()


# -- a dropped poses line ---------------------------------------------------------------------------
def test_a_bad_pose_line_is_one_message_and_the_next_scan_resets(tmp_path):
    lines = write_drive(tmp_path)
    bad = json.loads(lines[1])
    bad["pose"][0][0] = 3.0  # not a rotation
    lines[1] = json.dumps(bad)
    lines[3] = lines[3].replace('"timestamp": ', '"timestamp": "x", "t": ')  # not a number
    (tmp_path / "poses.jsonl").write_text("\n".join(lines) + "\n")
    got, issues = read(tmp_path)
    assert [(s.name, s.after_gap) for s in got] == [("000000.npy", False), ("000002.npy", True),
                                                    ("000004.npy", True)]
    assert about(issues, "000001.npy") == ["000001.npy: pose does not have a rotation in its upper-left 3x3; skipped"]
    assert len(about(issues, "000003.npy")) == 1 and "timestamp must be a finite number" in issues[1].message
    assert not [i for i in issues if "has no line" in i.message]


def test_a_line_that_is_not_json_names_its_scan_once(tmp_path):
    lines = write_drive(tmp_path)
    lines[2] = lines[2][:-5]  # cut short
    (tmp_path / "poses.jsonl").write_text("\n".join(lines) + "\n")
    got, issues = read(tmp_path)
    assert [(s.name, s.after_gap) for s in got] == [("000000.npy", False), ("000001.npy", False),
                                                    ("000003.npy", True), ("000004.npy", False)]
    (said,) = about(issues, "000002.npy")
    assert said.startswith("poses.jsonl:3: not valid JSON") and said.endswith("; line skipped (000002.npy not used)")


def test_a_missing_pose_line_resets_the_scan_after_it(tmp_path):
    lines = write_drive(tmp_path, n=4)
    del lines[1]  # timestamps 0.0, 0.2, 0.3: too few scans for the time gap to show
    (tmp_path / "poses.jsonl").write_text("\n".join(lines) + "\n")
    got, issues = read(tmp_path)
    assert [(s.name, s.after_gap) for s in got] == [("000000.npy", False), ("000002.npy", True),
                                                    ("000003.npy", False)]
    assert [str(i) for i in issues] == ["000001.npy: has no line in poses.jsonl; not used"]


# -- an absurd pose -----------------------------------------------------------------------------------
def test_a_pose_with_a_1e300_translation_is_one_line_and_no_numpy_warning(tmp_path):
    far = np.eye(4)
    far[0, 3] = 1e300
    write_drive(tmp_path, poses={2: far})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy overflow warning fails the test
        got, issues = read(tmp_path)
    assert [(s.name, s.after_gap) for s in got] == [("000000.npy", False), ("000001.npy", False),
                                                    ("000003.npy", True), ("000004.npy", False)]
    assert about(issues, "000002.npy") == [
        "000002.npy: pose has a translation of 1e+300 m, beyond 1e+08 m (no position on Earth); skipped"]


# -- junk .npy files ----------------------------------------------------------------------------------
def _object_array(path: Path) -> None:
    np.save(path, np.array([{"x": 1}, None], dtype=object), allow_pickle=True)


def _cut_short(path: Path) -> None:
    np.save(path, points(0))
    path.write_bytes(path.read_bytes()[:400])


def _npz(path: Path) -> None:
    with path.open("wb") as fh:
        np.savez(fh, points=points(0))


@pytest.mark.parametrize(
    ("write", "words"),
    [
        (_object_array, "it holds Python objects, which are never loaded"),
        # seeded junk whose first byte is no file magic (random bytes that start with 0x80 read as a pickle)
        (lambda p: p.write_bytes(b"\x01" + np.random.default_rng(0).bytes(255)),
         "it does not start with the .npy header"),
        (lambda p: p.write_bytes(pickle.dumps([1.0, 2.0])), "a Python pickle, which is never loaded"),
        (_npz, "a zip archive (.npz?), not a single .npy array"),
        (_cut_short, "the file is cut short or damaged (its header promises float32 (500, 4))"),
        (lambda p: p.write_bytes(b""), "the file is empty"),
        (lambda p: p.write_bytes(b"\x93NUMPY\x01\x00\x10\x00{'descr': junk  }"), "its .npy header is damaged"),
    ],
    ids=["object-array", "random-bytes", "pickle", "npz", "cut-short", "empty", "bad-header"],
)
def test_a_junk_npy_is_named_in_the_projects_words(write, words, tmp_path):
    write_drive(tmp_path, n=3)
    write(tmp_path / "000001.npy")
    got, issues = read(tmp_path)
    assert [(s.name, s.after_gap) for s in got] == [("000000.npy", False), ("000002.npy", True)]
    (said,) = [str(i) for i in issues]
    assert said.startswith(f"000001.npy: not a readable .npy array: {words}") and said.endswith("; skipped")
    assert "pickle=" not in said and "pickled" not in said and "\n" not in said
