"""StreamingDetector on exported tiny models: boxes, carried state, resets, past-scan windows."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tp_plugin.data.types import CLASS_NAMES, Scan
from tp_plugin.export.manifest import load_manifest
from tp_plugin.runtime import BreakPolicy, StreamingDetector
from tp_plugin.runtime.sources import synthetic_sequence


@pytest.fixture(scope="module")
def scans() -> list[Scan]:
    from tp_plugin.data.types import BevGrid

    return synthetic_sequence(6, seed=3, grid=BevGrid((0.0, 25.6), (-12.8, 12.8))).scans


def check_boxes(boxes) -> None:
    assert boxes.score is not None
    for arr in (boxes.center, boxes.size, boxes.yaw, boxes.score):
        assert np.all(np.isfinite(arr))
    assert np.all(boxes.size > 0) and np.all((boxes.score >= 0) & (boxes.score <= 1))
    assert np.all((boxes.label >= 0) & (boxes.label < len(CLASS_NAMES)))


def test_streams_a_sequence_with_state_carried(builtin_model, exported, scans):
    _, folder = exported(builtin_model)
    detector = StreamingDetector(folder, threads=1)
    total = 0
    previous_state = None
    for k, scan in enumerate(scans):
        out = detector.infer(scan)
        info = detector.last
        assert info.reset == (k == 0) and info.index == k
        assert set(info.latency_ms) >= {"prepare", "encoder", "dense"}
        if detector.recurrent:
            if k == 0:
                assert not out["h_prev"].any()  # a reset feeds the zero state
            else:
                np.testing.assert_array_equal(out["h_prev"], previous_state)  # carried, untouched
            previous_state = detector.state
            assert previous_state is out["h_new"] and np.abs(previous_state).max() > 0
        else:
            assert detector.state is None
    detector.reset()
    for scan in scans:
        boxes = detector.step(scan)
        check_boxes(boxes)
        total += len(boxes)
        assert set(detector.last.latency_ms) == {"prepare", "encoder", "dense", "postprocess", "total"}
    assert total > 0  # the spread-weight test model does fire


def test_breaks_reset_the_state(builtin_model, exported, scans):
    _, folder = exported(builtin_model)
    detector = StreamingDetector(folder, threads=1, breaks=BreakPolicy(max_time_gap_s=0.15))
    detector.infer(scans[0])
    detector.infer(scans[1])
    assert not detector.last.reset
    late = Scan(scans[2].points, scans[2].timestamp + 0.2, scans[2].pose)  # 0.3 s after scans[1]
    out = detector.infer(late)
    assert detector.last.reset and "time gap" in detector.last.reason
    if detector.recurrent:
        assert not out["h_prev"].any()
    jumped = scans[3].pose.copy()
    jumped[0, 3] += 50.0
    out = detector.infer(Scan(scans[3].points, late.timestamp + 0.1, jumped))
    assert detector.last.reset and "pose jump" in detector.last.reason
    out = detector.infer(Scan(scans[4].points, late.timestamp + 0.2, jumped), force_reset="skipped file")
    assert detector.last.reset and detector.last.reason == "skipped file"


def test_past_scan_window_follows_the_stream(exported, scans):
    """mf_pointpillars aggregates the current scan with its 2 predecessors, only within a sequence."""
    _, folder = exported("mf_pointpillars")
    detector = StreamingDetector(folder, threads=1)
    counts = []
    for scan in scans[:3]:
        out = detector.infer(scan)
        lags = out["points"][0, out["mask"][0], 4]
        counts.append(len(np.unique(np.round(lags, 3))))
    assert counts == [1, 2, 3]
    np.testing.assert_allclose(np.unique(np.round(lags, 3)), [0.0, 0.1, 0.2], atol=1e-3)
    detector.infer(Scan(scans[3].points, scans[3].timestamp + 5.0, scans[3].pose))  # a gap: window restarts
    out = detector.infer(Scan(scans[4].points, scans[4].timestamp + 5.0, scans[4].pose))
    assert len(np.unique(np.round(out["points"][0, out["mask"][0], 4], 3))) == 2


def test_aggregated_inputs_equal_the_reference_path(exported, scans):
    """mf_pointpillars: the runtime's filtered aggregation (aggregate_in_range) gives, scan by scan, the very
    encoder inputs of frame_points + prepare_points (the data loaders' and the torch model's path)."""
    from tp_plugin.data.types import Frame
    from tp_plugin.models.inputs import frame_points
    from tp_plugin.models.pillars import prepare_points

    _, folder = exported("mf_pointpillars")
    detector = StreamingDetector(folder, threads=1)
    for k, scan in enumerate(scans):
        past = [scans[j] for j in range(k - 1, max(k - 3, -1), -1)]
        cloud = frame_points(Frame(key=scan, past=past), 3, True)
        points, mask = prepare_points(cloud, detector.grid, detector.n_points, detector.point_dims)
        out = detector.infer(scan)
        np.testing.assert_array_equal(out["points"][0], points)
        np.testing.assert_array_equal(out["mask"][0], mask)
        assert 0 < mask.sum() < len(cloud)  # some points filtered, some kept


def test_state_changes_the_output(builtin_model, exported, scans):
    """The carried state matters: the same scan after a history differs from the same scan after a reset."""
    model, folder = exported(builtin_model)
    detector = StreamingDetector(folder, threads=1)
    for scan in scans[:4]:
        carried = detector.infer(scan)
    detector.reset()
    fresh = detector.infer(scans[3])
    change = np.abs(carried["cls_logits"] - fresh["cls_logits"]).max()
    if getattr(model, "recurrent", False) or getattr(model, "num_scans", 1) > 1:
        assert change > 1e-3  # hidden state or past-scan window
    else:
        assert change == 0.0  # single scan, no memory: a reset changes nothing


def test_default_thinning_is_not_written(exported):
    """An export of a model with the default subsample writes no runtime.subsample (it reads back as on disk)."""
    _, folder = exported("pointpillars")
    on_disk = json.loads((folder / "manifest.json").read_text())
    assert "subsample" not in on_disk["runtime"]
    manifest = load_manifest(folder)
    assert manifest.subsample == "random" and manifest.to_json() == on_disk


def test_the_runtime_thins_as_the_model_evaluates(tmp_path, scans):
    """A model trained with subsample 'range_aware': its manifest says so and the runtime thins a cloud above N_t
    as the model's own `prepare` does in evaluation (the runtime used the even stride for every model before)."""
    import torch

    from tp_plugin.data.types import Frame
    from tp_plugin.export import export
    from tp_plugin.export.manifest import ExportManifest, canonical_sha256
    from tp_plugin.models.pillars import prepare_points
    from tp_plugin.registries import MODELS

    from ..conftest import spread_weights

    torch.manual_seed(0)
    config = {**MODELS.preset_config("pointpillars", "tiny"), "n_points": 2048, "subsample": "range_aware"}
    model = spread_weights(MODELS.build(config).eval())
    export(model, tmp_path / "ra", preset="tiny")
    on_disk = json.loads((tmp_path / "ra" / "manifest.json").read_text())
    assert on_disk["runtime"]["subsample"] == "range_aware"
    assert load_manifest(tmp_path / "ra").subsample == "range_aware"
    # a folder written before the key existed: the model config's mode, and the manifest reads back as on disk
    del on_disk["runtime"]["subsample"]
    on_disk["checksum"] = canonical_sha256(on_disk)
    old = ExportManifest.from_json(on_disk)
    assert old.runtime.subsample == "random" and old.subsample == "range_aware" and old.to_json() == on_disk
    detector = StreamingDetector(tmp_path / "ra", threads=1)
    for scan in scans[:2]:
        expected = model.prepare([Frame(key=scan)])
        out = detector.infer(scan)
        assert out["mask"].all()  # more points in range than N_t: thinned
        np.testing.assert_array_equal(out["points"], expected.points.numpy())
        stride, _ = prepare_points(scan.points, detector.grid, 2048, 4, mode="random")
        assert not np.array_equal(stride, out["points"][0])  # the two modes do differ on this scan
