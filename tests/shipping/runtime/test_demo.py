"""`tp demo`: the main job, run for real as a user would (a subprocess of the installed `tp`)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tp_plugin.cli import demo
from tp_plugin.cli.main import main
from tp_plugin.data.drive import RecordedDrive
from tp_plugin.eval.jsonl import read_boxes_jsonl
from tp_plugin.eval.metrics import EvalSettings, evaluate
from tp_plugin.eval.report import result_to_json
from tp_plugin.eval.support import box_support
from tp_plugin.export import read_manifest
from tp_plugin.pretrained_index import get_weights

TP = Path(sys.executable).parent / "tp"
REAL_DRIVE = Path(__file__).resolve().parents[2] / "assets" / "real_lidar" / "os1_drive"


def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    done = subprocess.run([str(TP), "demo", "--out", str(out), "--frames", "6"], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"wrote to {out}/:" in done.stdout and "bev.png" in done.stdout
    assert "dense.onnx passes orin-dla-trt10 lint (0 errors), onnxruntime parity ok" in done.stdout
    summary = json.loads((out / "summary.json").read_text())
    entry = get_weights(demo.WEIGHTS)
    assert summary["model"] == "timepillars" and summary["preset"] == entry.preset == "lite-120m-skip"
    assert summary["weights"] == entry.name and summary["sha256"] == entry.sha256
    assert summary["export"]["verdict"] == "pass" and summary["export"]["counts"]["error"] == 0
    assert summary["parity"]["passed"] and summary["parity"]["steps"] == 10
    assert summary["parity"]["worst_relative"] <= 1e-4
    manifest = read_manifest(out / "export")
    assert manifest["model"] == "timepillars" and manifest["lint"]["verdict"] == "pass"
    assert manifest["checkpoint"]["sha256"] == entry.sha256 and manifest["weights"] == entry.name
    png = (out / "bev.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    # the detector detects: the printed metrics are re-derived here from the written files
    gt = read_boxes_jsonl(out / "ground_truth.jsonl", "gt")
    assert len(gt) == 6
    for name, file in (("TimePillars", "predictions.jsonl"), ("PointPillars", "predictions_pointpillars.jsonl")):
        pred = read_boxes_jsonl(out / file, "pred")
        again = result_to_json(evaluate(gt, pred, EvalSettings()))
        shown = summary["metrics"][name]
        assert shown["mAP"] > 0.1 and shown["NDS"] > 0.1, (name, shown)
        assert abs(again["mAP"] - shown["mAP"]) < 1e-9 and abs(again["NDS"] - shown["NDS"]) < 1e-9
        assert set(shown["mAP_by_bin"]) == {"0-50", "50-100", "100-inf"}
        assert f"{name:<13} {shown['NDS']:>6.3f} {shown['mAP']:>6.3f}" in done.stdout
    assert "PASS" in (out / "lint_dense.txt").read_text()
    assert "# tp demo: timepillars (lite-120m-skip)" in (out / "summary.md").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo"]  # nothing written outside --out
    # step 7: the real Ouster drive of the checkout, its figures re-derived from the written detections
    real = summary["real_drive"]
    assert real["folder"] == str(REAL_DRIVE) and real["frames"] == 3 and real["score_threshold"] == 0.3
    drive = RecordedDrive(REAL_DRIVE, sensor_height=1.97)
    scans = {s.frame_id: s.scan for s in drive.scans()}
    pred = read_boxes_jsonl(out / "predictions_real.jsonl", "pred")
    assert sorted(pred) == sorted(scans)
    counts = [box_support(scans[f].points, pred[f]).counts for f in sorted(scans)]
    assert real["boxes"] == [len(c) for c in counts]
    assert real["unsupported"] == [int((c < 3).sum()) for c in counts]
    assert real["empty"] == [int((c == 0).sum()) for c in counts]
    assert all((b.score >= 0.3).all() for b in pred.values())
    assert (out / "bev_real.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"{sorted(scans)[-1]}: " in done.stdout and "On the real drive:" in done.stdout


def test_demo_refuses_a_foreign_folder(tmp_path, capsys):
    (tmp_path / "thesis.tex").write_text("mine")
    assert main(["demo", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tp demo: error: --out") and "thesis.tex" in err and len(err.splitlines()) == 1
    assert main(["demo", "--frames", "0", "--out", str(tmp_path / "new")]) == 2
    assert "--frames must be in [1, 200]" in capsys.readouterr().err
    assert main(["demo", "--weights", "timepillars-lite-120m-synth-v9", "--out", str(tmp_path / "new")]) == 2
    err = capsys.readouterr().err.strip()
    assert "timepillars-lite-120m-synth-v1" in err and len(err.splitlines()) == 1  # the close match
    assert main(["demo", "--weights", "pointpillars-lite-120m-synth-v1", "--out", str(tmp_path / "new")]) == 2
    err = capsys.readouterr().err.strip()
    assert "not timepillars" in err and "timepillars-lite-120m-synth-v1" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "new").exists()
    assert main(["demo", "--sensor-height", "1.5", "--out", str(tmp_path / "new")]) == 2
    assert "--sensor-height goes with --real-scans" in capsys.readouterr().err
    assert main(["demo", "--real-scans", str(tmp_path / "nope"), "--sensor-height", "1.5",
                 "--out", str(tmp_path / "new")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["demo", "--real-scans", str(REAL_DRIVE), "--out", str(tmp_path / "new")]) == 2
    assert "give --sensor-height" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()
    assert main(["demo", "--out", "/proc/tp-demo-x"]) == 2  # fails at once, before any work
    err = capsys.readouterr().err.strip()
    assert err.startswith("tp demo: error: --out") and "cannot create" in err and len(err.splitlines()) == 1
