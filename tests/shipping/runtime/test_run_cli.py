"""`tp run`: synthetic streams, the real Ouster drive end to end, bad files and gaps, bad input."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tp_plugin.cli.main import main
from tp_plugin.eval.jsonl import read_boxes_jsonl

TP = Path(sys.executable).parent / "tp"
DRIVE = Path(__file__).resolve().parents[2] / "assets" / "real_lidar" / "os1_drive"  # the shipped Ouster drive
STREAM_MODEL = os.environ.get("TP_TEST_STREAM_MODEL", "timepillars")
FRAME_LINE = re.compile(r"^(\S+)  (carry|reset)  points +\d+ \(\d+ in range\)  boxes +(\d+) \((\d+) unsupported, "
                        r"(\d+) empty\)  prepare +[\d.]+ ms  "
                        r"encoder +[\d.]+ ms  dense +[\d.]+ ms  post +[\d.]+ ms  total +[\d.]+ ms$")


@pytest.fixture
def drive_dir() -> Path:
    """The real Ouster OS-1-128 drive (3 scans, sensor frame, ground at z ~ -1.97 m), a test asset."""
    assert (DRIVE / "poses.jsonl").is_file(), DRIVE
    return DRIVE


def frame_lines(text: str) -> list[re.Match[str]]:
    return [m for m in map(FRAME_LINE.match, text.splitlines()) if m]


def test_synthetic_stream_prints_per_frame_latency_and_writes_jsonl(exported, tmp_path, capsys):
    _, folder = exported(STREAM_MODEL)
    pred, gt = tmp_path / "pred.jsonl", tmp_path / "gt.jsonl"
    assert main(["run", str(folder), "--data", "synthetic", "--frames", "5", "--threads", "1",
                 "--out", str(pred), "--gt", str(gt)]) == 0
    out = capsys.readouterr().out
    lines = frame_lines(out)
    assert [m.group(2) for m in lines] == ["reset", "carry", "carry", "carry", "carry"]
    assert "5 frames of timepillars (recurrent): latency median" in out
    boxes = read_boxes_jsonl(pred, "pred")
    assert sum(len(b) for b in boxes.values()) == sum(int(m.group(3)) for m in lines)
    assert set(read_boxes_jsonl(gt, "gt")) == {m.group(1) for m in lines}  # every frame has ground truth
    assert main(["eval", "--gt", str(gt), "--pred", str(pred)]) == 0  # the files are tp eval's format


def test_real_ouster_drive_streams_end_to_end(exported, drive_dir, tmp_path, capsys):
    _, folder = exported(STREAM_MODEL)
    pred = tmp_path / "pred.jsonl"
    assert main(["run", str(folder), "--scans", str(drive_dir), "--sensor-height", "1.97", "--threads", "1",
                 "--out", str(pred)]) == 0
    captured = capsys.readouterr()
    lines = frame_lines(captured.out)
    assert [(m.group(1), m.group(2)) for m in lines] == [("000000", "reset"), ("000001", "carry"),
                                                          ("000002", "carry")]
    assert "warning" not in captured.err
    frames = read_boxes_jsonl(pred, "pred")  # the reader checks every value is finite
    assert sum(len(b) for b in frames.values()) == sum(int(m.group(3)) for m in lines) > 0
    for boxes in frames.values():
        assert np.all(np.isfinite(boxes.center)) and np.all(boxes.size > 0)
        assert np.all(np.abs(boxes.center[:, 2]) < 10)


def test_state_is_carried_across_the_drive_in_the_ego_frame(exported, drive_dir):
    from tp_plugin.data.drive import RecordedDrive
    from tp_plugin.runtime import StreamingDetector

    _, folder = exported(STREAM_MODEL)
    detector = StreamingDetector(folder, threads=1)
    drive = RecordedDrive(drive_dir, sensor_height=1.97)
    states = []
    for item in drive.scans():
        ground = np.median(item.scan.points[np.hypot(*item.scan.points[:, :2].T) < 15, 2])
        assert abs(ground) < 0.5  # the ground now sits near z = 0
        out = detector.infer(item.scan)
        if states:
            np.testing.assert_array_equal(out["h_prev"], states[-1])
        states.append(out["h_new"])
        assert detector.last.reset == (item.index == 0)
    assert len(states) == 3 and not np.allclose(states[1], states[2])


def test_bad_files_and_gaps_are_reported_by_name_and_the_run_goes_on(exported, drive_dir, tmp_path, capsys):
    _, folder = exported(STREAM_MODEL)
    drive = tmp_path / "drive"
    shutil.copytree(drive_dir, drive)
    lines = (drive / "poses.jsonl").read_text().splitlines()
    rows = [json.loads(line) for line in lines]
    (drive / "000001.npy").write_bytes(b"not a numpy file")
    extra = []
    for k in range(3, 5):  # two more scans after a 2 s gap, reusing scan 2's points
        shutil.copy(drive / "000002.npy", drive / f"00000{k}.npy")
        extra.append({**rows[2], "file": f"00000{k}.npy", "timestamp": 2.0 + 0.1 * k})
    extra.append({**rows[2], "file": "000009.npy", "timestamp": 9.0})  # listed but missing
    (drive / "poses.jsonl").write_text("\n".join(lines + [json.dumps(r) for r in extra] + ["{oops"]) + "\n")
    pred = tmp_path / "pred.jsonl"
    assert main(["run", str(folder), "--scans", str(drive), "--sensor-height", "1.97", "--threads", "1",
                 "--out", str(pred)]) == 0
    captured = capsys.readouterr()
    err = captured.err
    assert "tp run: warning: 000001.npy: not a readable .npy array" in err
    assert "000003.npy: time gap" in err
    assert "000009.npy: file is missing" in err
    assert "poses.jsonl:7: not valid JSON" in err
    assert "Traceback" not in err
    got = [(m.group(1), m.group(2)) for m in frame_lines(captured.out)]
    assert got == [("000000", "reset"), ("000002", "reset"), ("000003", "reset"), ("000004", "carry")]
    assert "state reset (after a gap in the recording)" in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run", "{missing}", "--data", "synthetic"], "not a directory"),
        (["run", "{tmp}", "--data", "synthetic"], "no manifest.json"),
        (["run", "{export}", "--scans", "{missing}"], "not a folder"),
        (["run", "{export}", "--scans", "{tmp}"], "no poses.jsonl"),
        (["run", "{export}", "--data", "synthetic", "--sensor-height", "2"], "apply to --scans"),
        (["run", "{export}", "--scans", "{drive}", "--sensor-height", "-3"], "--sensor-height must be in"),
        (["run", "{export}", "--scans", "{drive}", "--extrinsic", "{badext}"], "--extrinsic"),
        (["run", "{export}", "--data", "synthetic", "--max-time-gap", "0"], "--max-time-gap: "),
        (["run", "{export}", "--data", "synthetic", "--frames", "0"], "--frames must be"),
        (["run", "{export}", "--data", "synthetic", "--out", "{tmp}"], "is a directory"),
        (["run", "{export}", "--data", "synthetic", "--out", "{nofolder}"], "does not exist"),
        (["run", "{export}", "--data", "synthetic", "--threads", "0"], "--threads must be >= 1"),
        (["run", "{export}", "--scans", "{drive}", "--gt", "{tmp}/gt.jsonl"], "--gt needs --data synthetic"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, message, exported, tmp_path, capsys):
    _, folder = exported(STREAM_MODEL)
    (tmp_path / "ext.json").write_text(json.dumps([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]))
    values = {"missing": str(tmp_path / "nope"), "tmp": str(tmp_path), "export": str(folder), "drive": str(DRIVE),
              "badext": str(tmp_path / "ext.json"), "nofolder": str(tmp_path / "no" / "p.jsonl")}
    assert main([a.format(**values) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tp run: error:") and len(err.splitlines()) == 1 and message in err, err


def test_tampered_export_is_refused(exported, tmp_path, capsys):
    _, folder = exported(STREAM_MODEL)
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    with open(copy / "encoder.onnx", "ab") as f:
        f.write(b"\0")
    assert main(["run", str(copy), "--data", "synthetic"]) == 2
    assert "sha256 does not match" in capsys.readouterr().err


def _bad_dense(folder: Path, manifest: dict) -> None:
    import hashlib

    (folder / "dense.onnx").write_bytes(b"junk")  # with a matching sha256: onnxruntime cannot load it
    manifest["files"]["dense.onnx"]["sha256"] = hashlib.sha256(b"junk").hexdigest()


@pytest.mark.parametrize(
    ("tamper", "message"),
    [
        (lambda d, m: m["graphs"]["dense.onnx"]["inputs"][0].update(shape=[1, 2]), "'bev' has shape"),
        (lambda d, m: m["runtime"].update(n_points=1024), "N_t = 1024"),
        (lambda d, m: m["runtime"].update(n_points=0), "runtime.n_points: Input should be greater than 0"),
        (lambda d, m: m["runtime"]["grid"].update(cell_size=0.4), "bev is"),
        (lambda d, m: m["runtime"]["grid"].update(cell_size=-1.0), "runtime.grid: cell_size must be > 0"),
        (lambda d, m: m["runtime"]["head_grid"].update(cell_size=0.8), "cls_logits is"),
        (_bad_dense, "onnxruntime cannot load it"),
    ],
)
def test_manifest_that_does_not_fit_the_graphs_is_exit_2(tamper, message, exported, tmp_path, capsys):
    """A manifest that passes its checksum (a buggy writer) but not the schema or the graphs: one line, no traceback."""
    from tp_plugin.export.manifest import canonical_sha256

    _, folder = exported(STREAM_MODEL)
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    tamper(copy, manifest)
    manifest["checksum"] = canonical_sha256(manifest)  # a hand edit is refused by the checksum first
    (copy / "manifest.json").write_text(json.dumps(manifest))
    assert main(["run", str(copy), "--data", "synthetic", "--frames", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tp run: error:") and len(err.splitlines()) == 1 and message in err, err


def test_unwritable_out_is_one_line_and_exit_2(exported, capsys):
    _, folder = exported(STREAM_MODEL)
    assert main(["run", str(folder), "--data", "synthetic", "--frames", "1", "--quiet",
                 "--out", "/proc/tp-pred.jsonl"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tp run: error: --out: cannot write") and len(err.splitlines()) == 1


def test_subprocess_run(exported):
    _, folder = exported(STREAM_MODEL)
    done = subprocess.run([str(TP), "run", str(folder), "--data", "synthetic", "--frames", "3", "--threads", "1",
                           "--quiet"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "3 frames of timepillars (recurrent)" in done.stdout and not frame_lines(done.stdout)
