"""`tp run`'s unsupported-box count: per frame, in the summary and in the library's FrameResult, checked
against shapely on the scan's own points; the boxes themselves are never filtered by it."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely import affinity
from shapely.geometry import box as shapely_box

from tp_plugin.cli.main import main
from tp_plugin.data.types import Boxes
from tp_plugin.eval.jsonl import read_boxes_jsonl

DRIVE = Path(__file__).resolve().parents[2] / "assets" / "real_lidar" / "os1_drive"
LINE = re.compile(r"^(\S+)  (?:carry|reset)  .*  boxes +(\d+) \((\d+) unsupported, (\d+) empty\)  prepare ")
SUMMARY = re.compile(r"(\d+) boxes, (\d+) unsupported \(fewer than 3 points of their scan inside; (\d+) with none\)$")


def shapely_counts(points: np.ndarray, boxes: Boxes) -> np.ndarray:
    """Points inside each box: shapely footprint (built by shapely.affinity) and the z interval."""
    xyz = points[:, :3].astype(np.float64)
    counts = []
    for (cx, cy, cz), (length, width, height), yaw in zip(boxes.center, boxes.size, boxes.yaw, strict=True):
        foot = affinity.rotate(shapely_box(-length / 2, -width / 2, length / 2, width / 2), yaw, origin=(0, 0),
                               use_radians=True)
        foot = affinity.translate(foot, cx, cy)
        in_z = np.abs(xyz[:, 2] - cz) <= height / 2
        counts.append(int((shapely.intersects_xy(foot, xyz[:, 0], xyz[:, 1]) & in_z).sum()))
    return np.array(counts, dtype=np.int64)


def raw_drive_points(name: str, height: float) -> np.ndarray:
    """A drive scan straight from its .npy, lifted into the ego frame by hand (sensor `height` m up)."""
    points = np.load(DRIVE / f"{name}.npy").astype(np.float64)
    points[:, 2] += height
    return points


@pytest.mark.parametrize("model", ["pointpillars", "timepillars"])
def test_run_on_the_ouster_drive_reports_unsupported_boxes_per_frame_and_in_total(model, exported, tmp_path, capsys):
    _, folder = exported(model)
    pred = tmp_path / "pred.jsonl"
    assert main(["run", str(folder), "--scans", str(DRIVE), "--sensor-height", "1.97", "--threads", "1",
                 "--out", str(pred)]) == 0
    out = capsys.readouterr().out
    lines = [m for m in map(LINE.match, out.splitlines()) if m]
    assert [m.group(1) for m in lines] == ["000000", "000001", "000002"]
    frames = read_boxes_jsonl(pred, "pred")
    totals = np.zeros(3, np.int64)
    for m in lines:
        boxes = frames[m.group(1)]
        counts = shapely_counts(raw_drive_points(m.group(1), 1.97), boxes)
        expected = (len(boxes), int((counts < 3).sum()), int((counts == 0).sum()))
        assert tuple(int(m.group(k)) for k in (2, 3, 4)) == expected
        totals += expected
    assert 0 < totals[1] < totals[0]  # supported and unsupported boxes both occur
    assert totals[2] > 0  # ... and empty ones: the written detections are not filtered by support
    summary = SUMMARY.search(out.splitlines()[-2])  # the summary, then the "wrote ..." line
    assert summary is not None and tuple(int(g) for g in summary.groups()) == tuple(totals)


def test_sensor_height_moves_the_points_the_count_uses(exported, tmp_path, capsys):
    """Counted in the ego frame the model saw: without --sensor-height the same boxes would hold other points."""
    _, folder = exported("pointpillars")
    pred = tmp_path / "pred.jsonl"
    assert main(["run", str(folder), "--scans", str(DRIVE), "--extrinsic", str(_extrinsic(tmp_path, 1.5)),
                 "--threads", "1", "--quiet", "--out", str(pred)]) == 0
    out = capsys.readouterr().out
    frames = read_boxes_jsonl(pred, "pred")
    counts = [shapely_counts(raw_drive_points(name, 1.5), frames[name]) for name in sorted(frames)]
    unlifted = [shapely_counts(raw_drive_points(name, 0.0), frames[name]) for name in sorted(frames)]
    summary = SUMMARY.search(out.splitlines()[-2])
    assert summary is not None
    assert int(summary.group(2)) == sum(int((c < 3).sum()) for c in counts)
    assert sum(int((c < 3).sum()) for c in unlifted) != int(summary.group(2))


def _extrinsic(tmp_path: Path, height: float) -> Path:
    path = tmp_path / "ext.json"
    path.write_text(json.dumps([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, height], [0, 0, 0, 1]]))
    return path


def test_library_stream_gives_frame_results_and_a_summary(exported):
    from tp_plugin.runtime import RunSummary, StreamingDetector, run_stream, synthetic_items
    from tp_plugin.runtime.sources import synthetic_sequence

    _, folder = exported("timepillars")
    detector = StreamingDetector(folder, threads=1)
    seq = synthetic_sequence(4, grid=detector.grid)
    results = list(run_stream(detector, synthetic_items(seq)))
    names = [r.frame_id for r in results]
    assert names == [f"{seq.sequence_id}-past0{k}" for k in (3, 2, 1)] + [seq.sequence_id]
    for r, scan, truth in zip(results, seq.scans, seq.boxes, strict=True):
        np.testing.assert_array_equal(r.support.counts, shapely_counts(scan.points, r.boxes))
        assert r.truth is truth and r.info.num_boxes == len(r.boxes) == r.support.boxes
    summary = RunSummary.of(detector, results)
    assert summary.frames == 4 and summary.model == "timepillars" and summary.recurrent
    assert summary.boxes == sum(len(r.boxes) for r in results)
    assert summary.unsupported == sum(int((r.support.counts < 3).sum()) for r in results)
    assert summary.empty == sum(int((r.support.counts == 0).sum()) for r in results)
    assert summary.resets == 1 and summary.min_points == 3
    with pytest.raises(ValueError, match="no frames"):
        RunSummary.of(detector, [])


def test_a_gap_item_resets_the_state(exported):
    from tp_plugin.runtime import StreamingDetector, StreamItem, run_stream
    from tp_plugin.runtime.sources import synthetic_sequence

    _, folder = exported("timepillars")
    detector = StreamingDetector(folder, threads=1)
    seq = synthetic_sequence(3, grid=detector.grid)
    items = [StreamItem(f"s{k}", scan, None, after_gap=(k == 2)) for k, scan in enumerate(seq.scans)]
    resets = [(r.info.reset, r.info.reason) for r in run_stream(detector, items)]
    assert resets == [(True, "start of stream"), (False, None), (True, "after a gap in the recording")]
