"""`tp data synthetic-drive`: the drive equals the dataset's scans, the ground truth the training
evaluation's keyframes, and `tp run` + `tp eval --gt-frames-only` reproduce the torch evaluation."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tp_plugin.cli.main import main
from tp_plugin.data.drive import RecordedDrive
from tp_plugin.eval.jsonl import read_boxes_jsonl

FRAMES, SCANS = 3, 3
SHIPPING_CONFTEST = Path(__file__).resolve().parents[1] / "shipping" / "conftest.py"
FRAME_LINE = re.compile(r"^(\S+)  (carry|reset)  points ")


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3-scene, 3-scans-per-scene drive of the test split with the fast LiDAR."""
    out = tmp_path_factory.mktemp("data") / "drive"
    assert main(["data", "synthetic-drive", "--out", str(out), "--lidar", "fast", "--frames", str(FRAMES),
                 "--scans-per-frame", str(SCANS), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def dataset() -> Any:
    """The dataset the drive should hold, built independently of tp data."""
    import tp_plugin.data.synthetic  # noqa: F401
    from tp_plugin.registries import DATASETS, load_builtins

    load_builtins()
    return DATASETS.build({**DATASETS.preset_config("synthetic", "fast"), "split": "test", "num_frames": FRAMES})


@pytest.fixture(scope="module")
def cache(dataset: Any, tmp_path_factory: pytest.TempPathFactory) -> Any:
    from tp_plugin.train.render_cache import RenderCache

    return RenderCache(dataset, tmp_path_factory.mktemp("cache"))


def test_drive_reads_back_as_the_dataset_scans(drive: Path, dataset: Any) -> None:
    rec = RecordedDrive(drive)
    items = list(rec.scans())
    assert len(items) == FRAMES * SCANS
    for k in range(FRAMES):
        expected = list(dataset.iter_sequence(k, SCANS))  # oldest first, ending at the keyframe
        for j, (scan, _) in enumerate(expected):
            item = items[k * SCANS + j]
            np.testing.assert_array_equal(item.scan.points, scan.points)
            np.testing.assert_array_equal(item.scan.pose, scan.pose)
            assert item.scan.timestamp == pytest.approx(100.0 * k + j * 0.1)
            assert item.after_gap == (j == 0 and k > 0)  # scenes are separated by a time gap
        assert items[k * SCANS + SCANS - 1].frame_id == dataset.frame_id(k)
    assert all("time gap" in issue.message for issue in rec.issues) and len(rec.issues) == FRAMES - 1
    info = json.loads((drive / "drive.json").read_text())
    assert info["split"] == "test" and info["seed"] == 0 and info["lidar"] == "fast"
    assert info["frames"] == FRAMES and info["scans_per_frame"] == SCANS and info["scans"] == FRAMES * SCANS
    assert info["world"] == {k: v for k, v in dataset.config.items() if k != "num_frames"}


def test_ground_truth_is_the_training_evaluations_keyframes(drive: Path, dataset: Any, cache: Any) -> None:
    gt = read_boxes_jsonl(drive / "ground_truth.jsonl", "gt")
    assert list(gt) == [dataset.frame_id(k) for k in range(FRAMES)]  # keyframes only, under tp run's ids
    short_rule_differs = False
    for k in range(FRAMES):
        cached = cache.frame(k, 1 + dataset.settings.num_past).frame  # what evaluate_model scores
        for ref in (cached.boxes, dataset[k].boxes):
            for attr in ("center", "size", "yaw", "label", "ignore"):
                np.testing.assert_array_equal(getattr(gt[cached.frame_id], attr), getattr(ref, attr))
        window = list(dataset.iter_sequence(k, SCANS))[-1][1].ignore  # the rule over only S scans
        short_rule_differs |= not np.array_equal(window, gt[cached.frame_id].ignore)
    assert short_rule_differs  # the flags follow the 1 + num_past rule, not the scans written


def test_refuses_bad_input(drive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("x")
    cases = [
        (["--out", str(drive)], "is not empty"),
        (["--out", str(tmp_path / "file")], "is not a folder"),
        (["--out", str(tmp_path / "no" / "d")], "does not exist"),
        (["--out", str(tmp_path / "d"), "--frames", "0"], "--frames must be >= 1"),
        (["--out", str(tmp_path / "d"), "--scans-per-frame", "12", "--lidar", "fast"], "must be in [1, 11]"),
        (["--out", str(tmp_path / "d"), "--start", "-1"], "must be >= 0"),
    ]
    for argv, message in cases:
        assert main(["data", "synthetic-drive", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("tp data: error: ") and message in err and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # nothing left behind
    assert main(["data"]) == 2  # no action: help


def test_writes_into_an_empty_folder_with_one_scan_per_scene(tmp_path: Path, dataset: Any) -> None:
    out = tmp_path / "d"
    out.mkdir()
    assert main(["data", "synthetic-drive", "--out", str(out), "--lidar", "fast", "--frames", "2", "--start", "1",
                 "--scans-per-frame", "1", "--quiet"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]  # no temp folder left next to it
    names = [json.loads(line)["file"] for line in (out / "poses.jsonl").read_text().splitlines()]
    assert names == [f"{dataset.frame_id(1)}.npy", f"{dataset.frame_id(2)}.npy"]
    assert list(read_boxes_jsonl(out / "ground_truth.jsonl", "gt")) == [dataset.frame_id(1), dataset.frame_id(2)]


def _spread_weights(model: torch.nn.Module) -> torch.nn.Module:
    """The shipping tests' spread_weights: an untrained model whose outputs depend on its input."""
    spec = importlib.util.spec_from_file_location("_shipping_conftest", SHIPPING_CONFTEST)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.spread_weights(model)


def _assert_close(got: Any, want: Any, where: str = "") -> None:
    if isinstance(want, dict):
        assert set(got) == set(want), where
        for key in want:
            _assert_close(got[key], want[key], f"{where}.{key}")
    elif isinstance(want, float):
        assert got == pytest.approx(want, abs=1e-4), where
    else:
        assert got == want, where


def test_run_and_eval_reproduce_the_torch_evaluation(drive: Path, dataset: Any, cache: Any, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from tp_plugin.models.weights import save_weights
    from tp_plugin.registries import MODELS, load_builtins
    from tp_plugin.train.evaluate import evaluate_model

    load_builtins()
    torch.manual_seed(0)
    model = _spread_weights(MODELS.build(MODELS.preset_config("timepillars", "tiny")).eval())
    weights, exp, pred, metrics = (tmp_path / "w.safetensors", tmp_path / "exp", tmp_path / "pred.jsonl",
                                   tmp_path / "m.json")
    save_weights(model, weights)
    assert main(["export", "timepillars", "--preset", "tiny", "--checkpoint", str(weights), "--out", str(exp)]) == 0
    capsys.readouterr()
    assert main(["run", str(exp), "--scans", str(drive), "--out", str(pred), "--score-threshold", "0.05",
                 "--threads", "1"]) == 0
    states = [m.group(2) for m in map(FRAME_LINE.match, capsys.readouterr().out.splitlines()) if m]
    assert states == ["reset", "carry", "carry"] * FRAMES  # warm over each scene, reset between scenes
    assert main(["eval", "--gt", str(drive / "ground_truth.jsonl"), "--pred", str(pred), "--gt-frames-only",
                 "--json", str(metrics)]) == 0
    err = capsys.readouterr().err
    assert f"{FRAMES * (SCANS - 1)} prediction frame(s) not in the ground truth left out" in err
    assert "count as false positives" not in err

    expected = evaluate_model(model, cache, FRAMES, 0.05, SCANS - 1, 1, "cpu")
    _assert_close(json.loads(metrics.read_text()), expected)
    onnx = read_boxes_jsonl(pred, "pred")
    from tp_plugin.eval.inference import predict_frames
    from tp_plugin.postprocess.pipeline import PostprocessConfig

    _, torch_pred = predict_frames(model, (cache.frame(k, 11).frame for k in range(FRAMES)),
                                   PostprocessConfig(score_threshold=0.05), past_scans=SCANS - 1)
    for frame_id, boxes in torch_pred.items():  # every keyframe is covered, with the torch detections
        assert len(onnx[frame_id]) == len(boxes) > 0
        np.testing.assert_allclose(np.sort(onnx[frame_id].score), np.sort(boxes.score), atol=1e-4)
