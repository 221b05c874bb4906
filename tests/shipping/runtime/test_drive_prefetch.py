"""`drive_items` reads the next scan in a worker thread: the same items and issues, in the same order, as the
plain read (the oracle), on a drive with a bad file, NaN rows, a time gap, a missing file and a bad line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tp_plugin.data.drive import RecordedDrive
from tp_plugin.runtime.stream import drive_items


def hostile_drive(folder: Path) -> Path:
    folder.mkdir()
    rng = np.random.default_rng(3)
    rows = []
    for k, t in enumerate([0.0, 0.1, 0.2, 0.3, 2.5, 2.6]):
        pts = rng.uniform(-20, 20, (500 + 10 * k, 4)).astype(np.float32)
        if k == 2:
            pts[::7, 1] = np.nan  # reported as dropped points, after this scan's item
        np.save(folder / f"{k:06d}.npy", pts)
        pose = np.eye(4)
        pose[0, 3] = 0.5 * k
        rows.append(json.dumps({"file": f"{k:06d}.npy", "timestamp": t, "pose": pose.tolist()}))
    (folder / "000001.npy").write_bytes(b"not a numpy file")
    rows.append(json.dumps({"file": "000009.npy", "timestamp": 9.0, "pose": np.eye(4).tolist()}))  # missing
    (folder / "poses.jsonl").write_text("\n".join([*rows, "{oops"]) + "\n")
    return folder


def events(folder: Path, prefetch: bool, stop_after: int | None = None) -> list[tuple]:
    out: list[tuple] = []
    items = drive_items(RecordedDrive(folder), lambda issue: out.append(("issue", str(issue))), prefetch=prefetch)
    for n, item in enumerate(items):
        out.append(("item", item.frame_id, item.after_gap, item.scan.timestamp, item.scan.points.tobytes()))
        if stop_after is not None and n + 1 == stop_after:
            break
    return out


def test_prefetched_items_and_issues_match_the_plain_read(tmp_path):
    drive = hostile_drive(tmp_path / "drive")
    plain, ahead = events(drive, prefetch=False), events(drive, prefetch=True)
    assert ahead == plain
    kinds = [e[0] for e in plain]
    assert kinds.count("item") == 5 and kinds.count("issue") >= 4  # bad file, NaN rows, gap, missing, bad line
    assert [e[1] for e in plain if e[0] == "item"] == ["000000", "000002", "000003", "000004", "000005"]
    assert [e[2] for e in plain if e[0] == "item"] == [False, True, False, True, False]
    nan_note = next(i for i, e in enumerate(plain) if e[0] == "issue" and "NaN" in e[1])
    assert plain[nan_note - 1][:2] == ("item", "000002")  # reported after its scan's item, with or without prefetch


def test_a_reader_that_stops_early_gets_the_same_prefix(tmp_path):
    drive = hostile_drive(tmp_path / "drive")
    assert events(drive, prefetch=True, stop_after=2) == events(drive, prefetch=False, stop_after=2)


def test_an_error_while_reading_ahead_reaches_the_caller(tmp_path, monkeypatch):
    drive = hostile_drive(tmp_path / "drive")
    real = RecordedDrive.load

    def failing(self: RecordedDrive, k: int):  # an unexpected error, not a reported bad file
        if k == 3:
            raise MemoryError("scan 3 does not fit")
        return real(self, k)

    monkeypatch.setattr(RecordedDrive, "load", failing)
    for prefetch in (False, True):
        got = []
        with pytest.raises(MemoryError, match="scan 3"):
            for item in drive_items(RecordedDrive(drive), prefetch=prefetch):
                got.append(item.frame_id)
        assert got == ["000000", "000002"]
