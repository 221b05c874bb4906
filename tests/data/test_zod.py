"""The ZOD adapter on a fabricated tree, opened through the official devkit.

The oracle is what the fabricator wrote (tests/fixtures/zod_tree.py): objects given in the
keyframe's ego frame and standing still in the world, an ego pose track in closed form, the LiDAR
extrinsics. Nothing below re-derives the expected values with the adapter's own code.
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from registry import ConfigError
from tp_plugin.data.types import CLASS_NAMES, FrameError
from tp_plugin.data.zod import ZodConfig, ZodDataset, ZodError, ZodFrameError
from tp_plugin.registries import DATASETS, load_builtins

pytest.importorskip("zod", reason="the ZOD devkit is part of the dev extra")


def _dataset(root: Path, **kw: Any) -> ZodDataset:
    return ZodDataset(ZodConfig(root=str(root), version="mini", **kw))


def _inside(points: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: float, eps: float = 1e-4) -> np.ndarray:
    """Brute force: a point is inside when its coordinates in the box's own axes are within half the size."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = points[:, :3] - center
    local = np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]]
    return (np.abs(local) <= np.asarray(size) / 2 + eps).all(axis=1)


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@pytest.fixture(scope="module")
def frame0(zod_tree: Any) -> Any:
    return _dataset(zod_tree.root, split="train")[0]


def test_splits_and_ids_come_from_the_devkit_index(zod_tree: Any) -> None:
    train, val = _dataset(zod_tree.root, split="train"), _dataset(zod_tree.root, split="val")
    assert train.ids == ["000000", "000001"] and val.ids == ["000002"]
    assert [train.frame_id(i) for i in range(len(train))] == train.ids
    assert len(_dataset(zod_tree.root, split="train", num_frames=1)) == 1


def test_boxes_are_the_fabricated_objects_in_the_ego_frame(zod_tree: Any, zod_fixture: Any, frame0: Any) -> None:
    boxes = frame0.boxes
    for obj in zod_fixture.OBJECTS:
        rows = np.flatnonzero(np.linalg.norm(boxes.center - np.asarray(obj.center), axis=1) < 1e-6)
        if not obj.has_3d or obj.center[0] >= 120.0:
            assert len(rows) == 0, obj  # no place in the BEV / outside the annotated region
            continue
        assert len(rows) >= 1, obj
        for r in rows:
            np.testing.assert_allclose(boxes.size[r], obj.size, atol=1e-9)
            assert _angle_diff(boxes.yaw[r], obj.yaw) < 1e-9


def test_points_inside_an_object_land_inside_its_converted_box(zod_tree: Any, zod_fixture: Any, frame0: Any) -> None:
    """Every scan: the 40 points the fabricator put in each object fall in the adapter's box once the
    scan is moved into the keyframe's ego frame with the adapter's poses."""
    boxes = frame0.boxes
    to_key = [np.eye(4)] + [np.linalg.inv(frame0.key.pose) @ p.pose for p in frame0.past]
    for scan, transform in zip([frame0.key, *frame0.past], to_key, strict=True):
        pts = scan.points[:, :3].astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
        for obj in zod_fixture.OBJECTS:
            if not obj.has_3d or obj.center[0] >= 120.0:
                continue
            r = int(np.flatnonzero(np.linalg.norm(boxes.center - np.asarray(obj.center), axis=1) < 1e-6)[0])
            inside = _inside(pts, boxes.center[r], boxes.size[r], boxes.yaw[r])
            assert inside.sum() >= 40, (obj, scan.timestamp)
            np.testing.assert_allclose(scan.points[inside, 3][:40], 200 / 255, atol=1e-6)  # intensity in [0, 1]


def test_class_mapping_and_ignore_flags(frame0: Any) -> None:
    b = frame0.boxes
    by_center = {}
    for c, label, ignore in zip(map(tuple, b.center.round(6)), b.label, b.ignore, strict=True):
        by_center.setdefault(c, []).append((CLASS_NAMES[label], bool(ignore)))
    assert by_center[(30.0, 5.0, 0.8)] == [("Vehicle", False)]  # Vehicle_Car
    assert by_center[(15.0, -4.0, 0.9)] == [("VulnerableVehicle", False)]  # VulnerableVehicle_Bicycle
    assert by_center[(20.0, 8.0, 0.9)] == [("Pedestrian", False)]
    assert by_center[(45.0, -10.0, 1.0)] == [("Vehicle", True)]  # an unclear Vehicle stays a Vehicle, ignored
    every_class_ignored = sorted((name, True) for name in CLASS_NAMES)
    for other in [(25.0, -15.0, 0.5), (35.0, 12.0, 0.8), (12.0, 10.0, 2.0)]:  # Animal, Inconclusive, TrafficSign
        assert sorted(by_center[other]) == every_class_ignored
    assert len(by_center) == 7


def test_class_map_overrides_and_subclass_entries(zod_tree: Any) -> None:
    cmap = {**ZodConfig().class_map, "Animal": "drop", "TrafficSign": "drop", "VulnerableVehicle_Bicycle": "Pedestrian"}
    ds = _dataset(zod_tree.root, split="train", class_map=cmap)
    b = ds[0].boxes
    names = {tuple(c): (CLASS_NAMES[lab], bool(ig)) for c, lab, ig in zip(b.center.round(6), b.label, b.ignore,
                                                                          strict=True)}
    assert names[(15.0, -4.0, 0.9)] == ("Pedestrian", False)  # the subclass entry wins over its superclass
    assert (25.0, -15.0, 0.5) not in names and (12.0, 10.0, 2.0) not in names
    assert ds.stats.dropped == 2 and ds.stats.no_3d_box == 1 and ds.stats.out_of_range == 1


def test_past_scans_are_chosen_and_ordered_by_time(zod_tree: Any, frame0: Any) -> None:
    fab = zod_tree.frames["000000"]
    expected = [t - fab.key_t for t in fab.past_ts()[:10]]
    got = [p.timestamp for p in frame0.past]
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert frame0.key.timestamp == 0.0 and all(a > b for a, b in itertools.pairwise(got))
    # the devkit's own window would be centred on the wrong sweep: its middle list element is not the keyframe
    from zod import ZodFrames

    zf = ZodFrames(str(zod_tree.root), version="mini", mp=False)["000000"]
    middle = zf.get_lidar_frames(num_before=0)[0]
    assert middle.time != zf.info.get_key_lidar_frame().time
    ds = _dataset(zod_tree.root, split="train", num_past=3)
    np.testing.assert_allclose([p.timestamp for p in ds[0].past], expected[:3], atol=1e-6)
    assert [len(ds.frame(0, n).past) for n in (1, 2, 4, 11)] == [0, 1, 3, 3]
    assert len(_dataset(zod_tree.root, split="train")[1].past) == 2  # only two sweeps before its keyframe


def test_relative_transforms_match_the_fabricated_ego_motion(zod_tree: Any, zod_fixture: Any, frame0: Any) -> None:
    fab = zod_tree.frames["000000"]
    key_pose = zod_fixture.world_from_ego(fab.key_t)
    for scan, t in zip(frame0.past, fab.past_ts(), strict=False):
        expected = np.linalg.inv(key_pose) @ zod_fixture.world_from_ego(t)
        np.testing.assert_allclose(np.linalg.inv(frame0.key.pose) @ scan.pose, expected, atol=1e-9)


def test_ego_returns_are_removed_unless_asked(zod_tree: Any, zod_fixture: Any) -> None:
    lidar_from_ego = np.linalg.inv(zod_fixture.EGO_FROM_LIDAR)

    def ego_returns(frame: Any) -> int:
        p = frame.key.points[:, :3].astype(np.float64) @ lidar_from_ego[:3, :3].T + lidar_from_ego[:3, 3]
        return int(((np.abs(p[:, 0]) < 1.5) & (np.abs(p[:, 1]) < 3.0) & (p[:, 2] > -1.5) & (p[:, 2] < 0.5)).sum())

    assert ego_returns(_dataset(zod_tree.root, split="val")[0]) == 0
    assert ego_returns(_dataset(zod_tree.root, split="val", remove_ego_returns=False)[0]) == 6


def test_registered_and_validated(zod_tree: Any) -> None:
    load_builtins()
    ds = DATASETS.build({"type": "zod", "root": str(zod_tree.root), "version": "mini", "split": "val"})
    assert isinstance(ds, ZodDataset) and ds.config["type"] == "zod"
    assert DATASETS.preset_config("zod", "mini")["version"] == "mini"
    with pytest.raises(ConfigError, match=r"num_pasts.*num_past"):
        DATASETS.build({"type": "zod", "root": str(zod_tree.root), "num_pasts": 3})
    with pytest.raises(ConfigError, match="split"):
        DATASETS.build({"type": "zod", "root": str(zod_tree.root), "split": "test"})
    with pytest.raises(ConfigError, match=r"class_map\.Animal"):
        DATASETS.build({"type": "zod", "root": str(zod_tree.root), "class_map": {"Animal": "Cat"}})


# -- errors ---------------------------------------------------------------------------------------
def test_dataset_level_errors_name_the_path(zod_tree: Any, tmp_path: Path) -> None:
    with pytest.raises(ZodError, match=f"{tmp_path / 'nope'}: no such folder"):
        _dataset(tmp_path / "nope")
    with pytest.raises(ZodError, match=r"no trainval-frames-full\.json for version 'full'; found trainval-frames-mini"):
        ZodDataset(ZodConfig(root=str(zod_tree.root), version="full"))
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "trainval-frames-mini.json").write_text("{not json")
    with pytest.raises(ZodError, match=r"trainval-frames-mini\.json: cannot read the ZOD index"):
        _dataset(bad)


@pytest.fixture
def zod_copy(zod_tree: Any, tmp_path: Path) -> Path:
    root = tmp_path / "zod"
    shutil.copytree(zod_tree.root, root)
    return root


def _sweeps(root: Path, fid: str) -> list[Path]:
    return sorted((root / "single_frames" / fid / "lidar_velodyne").glob("*.npy"))


def test_frame_level_errors_name_the_frame_and_the_file(zod_copy: Path) -> None:
    oldest = _sweeps(zod_copy, "000001")[0]
    oldest.unlink()
    ds = _dataset(zod_copy, split="train")
    with pytest.raises(ZodFrameError, match=f"frame 000001: sweep file is missing \\({oldest}\\)"):
        ds[1]
    assert len(ds.frame(1, 2).past) == 1  # the missing sweep is not needed for 1 past scan
    sweep = _sweeps(zod_copy, "000000")[11]  # the keyframe (sorted by time: 11 before it)
    sweep.write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(ZodFrameError, match=f"frame 000000: cannot read the sweep .*\\({sweep}\\)"):
        ds[0]
    anno = zod_copy / "single_frames" / "000002" / "annotations" / "object_detection.json"
    anno.write_text("[{]")
    with pytest.raises(FrameError, match=f"frame 000002: cannot read the object annotation .*\\({anno}\\)"):
        _dataset(zod_copy, split="val")[0]


def test_ego_motion_that_misses_a_sweep_is_refused(zod_copy: Path) -> None:
    path = zod_copy / "single_frames" / "000002" / "ego_motion.json"
    motion = json.loads(path.read_text())
    keep = [i for i, t in enumerate(motion["timestamps"]) if t >= motion["timestamps"][-1] - 0.6]
    for key in ("poses", "velocities", "accelerations", "angular_rates", "timestamps"):
        motion[key] = [motion[key][i] for i in keep]
    path.write_text(json.dumps(motion))
    with pytest.raises(ZodFrameError, match=r"frame 000002: the ego motion covers .* not every sweep time"):
        _dataset(zod_copy, split="val")[0]


def test_non_finite_box_is_a_corrupt_annotation(zod_copy: Path) -> None:
    anno = zod_copy / "single_frames" / "000002" / "annotations" / "object_detection.json"
    objects = json.loads(anno.read_text())
    objects[0]["properties"]["size_3d_length"] = -1.0
    anno.write_text(json.dumps(objects))
    with pytest.raises(ZodFrameError, match=r"frame 000002: object uuid-0000: its 3D box size .* is not positive"):
        _dataset(zod_copy, split="val")[0]


def test_tp_viz_draws_a_zod_frame(zod_tree: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    from tp_plugin.cli.main import main

    out = tmp_path / "zod.png"
    assert main(["viz", "--data", "zod", "--root", str(zod_tree.root), "--preset", "mini", "--split", "val",
                 "--out", str(out)]) == 0
    assert out.stat().st_size > 1000
    assert "000002: keyframe + 2 past scans" in capsys.readouterr().out
    assert main(["viz", "--data", "synthetic", "--root", str(zod_tree.root), "--out", str(out)]) == 2
    assert "dataset 'synthetic' has no root option" in capsys.readouterr().err
    assert main(["viz", "--data", "zod", "--root", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert f"{tmp_path / 'none'}: no such folder" in capsys.readouterr().err
