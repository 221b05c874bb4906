"""Recorded drives: the real Ouster OS-1-128 drive, and a folder full of problems that must not stop it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tp_plugin.data import DriveError, RecordedDrive, estimate_ground_z, relative_transform, transform_points
from tp_plugin.data.drive import load_extrinsic, sensor_extrinsic
from tp_plugin.data.transforms import pose_from_xy_yaw

from .conftest import REAL_DRIVE


def test_real_ouster_drive_in_the_sensor_frame():
    drive = RecordedDrive(REAL_DRIVE)
    assert len(drive) == 3 and drive.issues == []
    scans = list(drive.scans())
    assert [s.name for s in scans] == ["000000.npy", "000001.npy", "000002.npy"]
    assert [len(s.scan.points) for s in scans] == [107647, 107357, 107532]  # as its README says
    assert not any(s.after_gap for s in scans)
    ground = estimate_ground_z(scans[0].scan.points)
    assert ground == pytest.approx(-1.97, abs=0.05)  # a roof LiDAR: the road is ~2 m below


def test_real_drive_moved_into_the_ego_frame_aligns_static_structure():
    drive = RecordedDrive(REAL_DRIVE, sensor_height=1.97)
    scans = [s.scan for s in drive.scans()]
    for scan in scans:
        assert estimate_ground_z(scan.points) == pytest.approx(0.0, abs=0.06)
        assert np.isfinite(scan.points).all() and scan.points.dtype == np.float32
    rel = relative_transform(scans[0].pose, scans[2].pose)
    assert rel[0, 3] == pytest.approx(0.5, abs=0.05)  # ~2.5 m/s forward, 0.2 s apart
    assert abs(rel[2, 3]) < 0.05

    def vertical(p):
        r = np.hypot(p[:, 0], p[:, 1])
        return p[(p[:, 2] > 0.5) & (r > 3) & (r < 40)]

    cells = {tuple(c) for c in np.floor(vertical(scans[0].points)[:, :3] / 0.15).astype(int)}

    def overlap(transform):
        q = np.floor(vertical(transform_points(scans[2].points, transform))[:, :3] / 0.15).astype(int)
        return np.mean([tuple(c) in cells for c in q])

    good, none, wrong = overlap(rel), overlap(np.eye(4)), overlap(np.linalg.inv(rel))
    assert good > none + 0.2 and good > wrong + 0.2, (good, none, wrong)


def test_extrinsic_moves_points_and_poses(tmp_path):
    rng = np.random.default_rng(0)
    sensor_pts = rng.uniform(-10, 10, size=(50, 4)).astype(np.float32)
    e = pose_from_xy_yaw(1.2, 0.3, np.pi / 2, z=1.8)  # ego <- sensor: turned and mounted
    world_from_sensor = pose_from_xy_yaw(5.0, -2.0, 0.4)
    folder = _write_drive(tmp_path, [sensor_pts], [world_from_sensor])
    drive = RecordedDrive(folder, extrinsic=e)
    scan = drive.load(0)
    expected = sensor_pts[:, :3] @ e[:3, :3].T + e[:3, 3]
    np.testing.assert_allclose(scan.points[:, :3], expected, atol=1e-5)
    np.testing.assert_array_equal(scan.points[:, 3], sensor_pts[:, 3])
    # The same world point from the sensor pose and from the ego pose.
    w1 = sensor_pts[:, :3] @ world_from_sensor[:3, :3].T + world_from_sensor[:3, 3]
    w2 = scan.points[:, :3] @ scan.pose[:3, :3].T + scan.pose[:3, 3]
    np.testing.assert_allclose(w1, w2, atol=1e-4)
    as_ego = RecordedDrive(folder, extrinsic=e, pose_frame="ego").load(0)
    np.testing.assert_allclose(as_ego.pose, world_from_sensor)


def _write_drive(folder: Path, scans, poses, stamps=None) -> Path:
    lines = []
    for k, (pts, pose) in enumerate(zip(scans, poses, strict=True)):
        name = f"{k:06d}.npy"
        np.save(folder / name, pts)
        stamp = 0.1 * k if stamps is None else stamps[k]
        lines.append(json.dumps({"file": name, "timestamp": stamp, "pose": np.asarray(pose).tolist()}))
    (folder / "poses.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def test_bad_files_and_gaps_are_reported_by_name_and_the_rest_goes_on(tmp_path):
    rng = np.random.default_rng(1)
    good = [rng.normal(size=(30, 4)).astype(np.float32) for _ in range(9)]
    poses = [pose_from_xy_yaw(0.5 * k, 0.0, 0.0) for k in range(9)]
    stamps = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.2, 1.3]  # a gap before 000007
    _write_drive(tmp_path, good, poses, stamps)
    (tmp_path / "000002.npy").write_bytes(b"not a numpy file at all")
    np.save(tmp_path / "000003.npy", np.zeros((10, 3), np.float32))  # wrong shape
    (tmp_path / "000004.npy").unlink()  # missing
    nan_scan = good[5].copy()
    nan_scan[:3, 0] = np.nan
    np.save(tmp_path / "000005.npy", nan_scan)
    np.save(tmp_path / "stray.npy", good[0])  # no pose line
    lines = (tmp_path / "poses.jsonl").read_text().splitlines()
    bad_pose = json.loads(lines[8])
    bad_pose["pose"][0][0] = 3.0  # not a rotation
    lines[8] = json.dumps(bad_pose)
    lines.insert(1, "{not json")
    lines.append(json.dumps({"file": "000009.npy", "timestamp": 0.05, "pose": np.eye(4).tolist()}))  # back in time
    lines.append(json.dumps({"file": "../escape.npy", "timestamp": 9.0, "pose": np.eye(4).tolist()}))
    (tmp_path / "poses.jsonl").write_text("\n".join(lines) + "\n")

    drive = RecordedDrive(tmp_path)
    reported = []
    got = list(drive.scans(on_issue=reported.append))
    assert [s.name for s in got] == ["000000.npy", "000001.npy", "000005.npy", "000006.npy", "000007.npy"]
    assert [s.after_gap for s in got] == [False, True, True, False, True]  # 000001 follows a dropped line
    assert len(got[2].scan.points) == 27  # the NaN rows dropped
    text = {str(i) for i in reported}
    assert reported == drive.issues

    def said(name, words):
        return any(t.startswith(name + ":") and words in t for t in text)

    assert said("poses.jsonl:2", "not valid JSON")
    assert said("000008.npy", "rotation")
    assert said("poses.jsonl:11", "not after")
    assert said("poses.jsonl:12", "file name")
    assert said("stray.npy", "no line")
    assert said("000002.npy", "not a readable .npy")
    assert said("000003.npy", "shape (10, 3)")
    assert said("000004.npy", "missing")
    assert said("000005.npy", "3 points with NaN")
    assert said("000007.npy", "time gap")


def test_whole_drive_errors(tmp_path):
    with pytest.raises(DriveError, match="not a folder"):
        RecordedDrive(tmp_path / "nope")
    with pytest.raises(DriveError, match=r"no poses\.jsonl"):
        RecordedDrive(tmp_path)
    (tmp_path / "poses.jsonl").write_text("garbage\n")
    with pytest.raises(DriveError, match=r"no usable scan line; first problem: poses\.jsonl:1: not valid JSON"):
        RecordedDrive(tmp_path)
    with pytest.raises(ValueError, match="not both"):
        RecordedDrive(tmp_path, sensor_height=1.9, extrinsic=np.eye(4))


def test_extrinsic_files(tmp_path):
    e = sensor_extrinsic(1.97)
    (tmp_path / "e.json").write_text(json.dumps({"extrinsic": e.tolist()}))
    np.testing.assert_allclose(load_extrinsic(tmp_path / "e.json"), e)
    (tmp_path / "list.json").write_text(json.dumps(e.tolist()))
    np.testing.assert_allclose(load_extrinsic(tmp_path / "list.json"), e)
    scaled = np.diag([2.0, 2.0, 2.0, 1.0])
    (tmp_path / "bad.json").write_text(json.dumps(scaled.tolist()))
    with pytest.raises(ValueError, match="rotation"):
        load_extrinsic(tmp_path / "bad.json")
    (tmp_path / "short.json").write_text("[[1, 0], [0, 1]]")
    with pytest.raises(ValueError, match="4x4"):
        load_extrinsic(tmp_path / "short.json")


def test_sensor_height_must_be_a_finite_height_above_the_ground():
    np.testing.assert_allclose(sensor_extrinsic(0.0), np.eye(4))
    for bad, words in ((-1.8, "cannot be negative"), (float("nan"), "finite"), (float("inf"), "finite")):
        with pytest.raises(ValueError, match=words):
            sensor_extrinsic(bad)
