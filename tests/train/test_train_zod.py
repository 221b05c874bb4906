"""ZOD end to end on the fabricated tree: `tp train` with a zod data section, a bad frame skipped and
counted, `tp eval --data zod`, and `tp data zod-to-scans` -> `tp export` -> `tp run` -> `tp eval`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tp_plugin.cli.main import main
from tp_plugin.eval.jsonl import read_boxes_jsonl

from .conftest import read_jsonl, small_config

pytest.importorskip("zod", reason="the ZOD devkit is part of the dev extra")


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Any:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def zod_config(model: str, root: Path, cache: Path, steps: int = 3) -> dict[str, Any]:
    """small_config with ZOD train/val data cropped to the tiny model's grid."""
    cfg = small_config(model, cache, steps=steps)
    grid = cfg["model"]["encoder"]
    data = {"type": "zod", "root": str(root), "version": "mini", "x_range": grid["x_range"],
            "y_range": grid["y_range"], "num_past": 2}
    cfg.update(train_data={**data, "split": "train"}, val_data={**data, "split": "val"},
               eval={"every": steps, "frames": 1, "past_scans": 2, "batch_size": 1}, prior_frames=2)
    return cfg


@pytest.fixture(scope="module")
def pp_run(zod_tree: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A PointPillars run trained by `tp train CONFIG` on the fabricated tree."""
    folder = tmp_path_factory.mktemp("zod_pp")
    config = folder / "pp_zod.json"
    config.write_text(json.dumps(zod_config("pointpillars", zod_tree.root, folder / "cache")))
    assert main(["train", str(config), "--out", str(folder / "run"), "--no-progress"]) == 0
    return folder / "run"


def test_tp_train_runs_on_zod_and_evaluates_on_its_val_split(pp_run: Path) -> None:
    records = read_jsonl(pp_run / "metrics.jsonl")
    train = [r for r in records if r.get("kind") == "train"]
    evals = [r for r in records if r.get("kind") == "eval"]
    assert [r["step"] for r in train] == [1, 2, 3] and all(np.isfinite(r["loss"]) for r in train)
    assert train[-1]["skipped_frames"] == 0
    assert len(evals) == 1 and 0.0 <= evals[0]["NDS"] <= 1.0
    assert (pp_run / "best.safetensors").is_file()
    assert json.loads((pp_run / "config.json").read_text())["train_data"]["type"] == "zod"


def test_timepillars_trains_on_zod_with_its_recurrent_cycle(zod_tree: Any, tmp_path: Path) -> None:
    from tp_plugin.train import train

    result = train(zod_config("timepillars", zod_tree.root, tmp_path / "cache", steps=2), tmp_path / "run",
                   progress=False)
    records = read_jsonl(tmp_path / "run" / "metrics.jsonl")
    assert result["step"] == 2 and {r["k"] for r in records if r.get("kind") == "train"} <= {1, 2}


def test_a_bad_frame_is_skipped_and_counted(zod_tree: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "zod"
    shutil.copytree(zod_tree.root, root)
    key_sweep = sorted((root / "single_frames" / "000001" / "lidar_velodyne").glob("*.npy"))[-1]
    key_sweep.write_bytes(b"not a numpy file")
    config = tmp_path / "cfg.json"
    config.write_text(json.dumps(zod_config("pointpillars", root, tmp_path / "cache", steps=2)))
    assert main(["train", str(config), "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    train = [r for r in read_jsonl(tmp_path / "run" / "metrics.jsonl") if r.get("kind") == "train"]
    assert train[-1]["skipped_frames"] >= 1  # every batch of 2 holds frame 000001: replaced by 000000
    assert "skipped unreadable frame(s) 000001" in capsys.readouterr().err


def test_tp_eval_data_zod_prints_the_table(pp_run: Path, zod_tree: Any, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    metrics = tmp_path / "m.json"
    argv = ["eval", "--model", "pointpillars", "--checkpoint", str(pp_run / "best.safetensors"),
            "--data", "zod", "--data-preset", "mini", "--root", str(zod_tree.root), "--json", str(metrics)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "NDS" in out and "mAP" in out
    result = json.loads(metrics.read_text())
    # the tiny grid (25.6 m) holds no clear Vehicle of the val frame, but its cyclist and pedestrian
    assert result["classes"]["Vehicle"] is None
    assert result["classes"]["Pedestrian"] is not None and result["classes"]["VulnerableVehicle"] is not None
    assert main([*argv[:-2], "--root", str(tmp_path / "missing")]) == 2
    assert f"{tmp_path / 'missing'}: no such folder" in capsys.readouterr().err
    assert main(["eval", "--gt", "a.jsonl", "--pred", "b.jsonl", "--root", str(zod_tree.root)]) == 2


def test_zod_to_scans_streams_and_scores_with_the_exported_graphs(pp_run: Path, zod_tree: Any, zod_fixture: Any,
                                                                   tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from tp_plugin.data.drive import RecordedDrive
    from tp_plugin.data.zod import ZodConfig, ZodDataset

    drive = tmp_path / "drive"
    assert main(["data", "zod-to-scans", "--root", str(zod_tree.root), "--version", "mini", "--split", "train",
                 "--frame", "0", "--frame", "000001", "--past", "2", "--out", str(drive)]) == 0
    names = [json.loads(line)["file"] for line in (drive / "poses.jsonl").read_text().splitlines()]
    assert names == ["000000-past02.npy", "000000-past01.npy", "000000.npy",
                     "000001-past02.npy", "000001-past01.npy", "000001.npy"]
    scans = [s.scan for s in RecordedDrive(drive).scans()]
    fab = zod_tree.frames["000000"]
    times = [*fab.past_ts()[:2][::-1], fab.key_t]
    for scan, t in zip(scans[:3], times, strict=True):  # the drive reader's poses, against the fabricated motion
        expected = np.linalg.inv(zod_fixture.world_from_ego(fab.key_t)) @ zod_fixture.world_from_ego(t)
        np.testing.assert_allclose(np.linalg.inv(scans[2].pose) @ scan.pose, expected, atol=1e-6)
    truth = read_boxes_jsonl(drive / "ground_truth.jsonl", "gt")
    frame = ZodDataset(ZodConfig(root=str(zod_tree.root), version="mini", split="train", num_past=2))[0]
    assert sorted(truth) == ["000000", "000001"]
    np.testing.assert_allclose(truth["000000"].center, frame.boxes.center, atol=1e-6)
    assert truth["000000"].ignore.tolist() == frame.boxes.ignore.tolist()
    assert json.loads((drive / "drive.json").read_text())["source"] == "zod"

    exp, pred = tmp_path / "exp", tmp_path / "pred.jsonl"
    assert main(["export", "pointpillars", "--checkpoint", str(pp_run / "best.safetensors"),
                 "--out", str(exp)]) == 0
    assert main(["run", str(exp), "--scans", str(drive), "--out", str(pred), "--threads", "1"]) == 0
    capsys.readouterr()
    assert main(["eval", "--gt", str(drive / "ground_truth.jsonl"), "--pred", str(pred), "--gt-frames-only"]) == 0
    assert "NDS" in capsys.readouterr().out


def test_zod_to_scans_errors(zod_tree: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["data", "zod-to-scans", "--root", str(zod_tree.root), "--version", "mini"]
    cases = [
        ([*base, "--frame", "999", "--out", str(tmp_path / "a")], "--frame 999: no frame 000999 in the val split"),
        ([*base, "--past", "11", "--out", str(tmp_path / "b")], "--past must be in [0, 10]"),
        (["data", "zod-to-scans", "--root", str(tmp_path / "none"), "--out", str(tmp_path / "c")], "no such folder"),
        ([*base[:-2], "--out", str(tmp_path / "d")], "no trainval-frames-full.json"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        assert message in capsys.readouterr().err, argv
    assert list(tmp_path.iterdir()) == []  # nothing left behind
