"""`tp export` from the command line: what it writes and prints, the gate's exit 1, bad input's exit 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tp_plugin.cli.main import main
from tp_plugin.export import read_manifest
from tp_plugin.models.weights import save_weights
from tp_plugin.registries import MODELS, load_builtins

TP = Path(sys.executable).parent / "tp"


def test_export_writes_the_directory_and_says_so(tmp_path, capsys):
    import hashlib

    import numpy as np
    import onnxruntime as ort
    import torch

    load_builtins()
    torch.manual_seed(5)
    trained = MODELS.build(MODELS.preset_config("pointpillars", "tiny")).eval()
    checkpoint = save_weights(trained, tmp_path / "weights.safetensors")
    out = tmp_path / "pp"
    assert main(["export", "pointpillars", "--preset", "tiny", "--checkpoint", str(checkpoint),
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"exported pointpillars (preset tiny) to {out}" in printed
    assert "encoder.onnx  points (1, 16384, 4), mask (1, 16384) -> bev (1, 16, 128, 128)" in printed
    assert "dense.onnx    bev (1, 16, 128, 128) -> cls_logits (1, 4, 64, 64), box (1, 8, 64, 64)" in printed
    assert "lint dense.onnx for orin-dla-trt10: pass (0 errors" in printed
    manifest = read_manifest(out)
    assert manifest["config"] == MODELS.preset_config("pointpillars", "tiny") and manifest["preset"] == "tiny"
    assert manifest["checkpoint"] == {"file": "weights.safetensors",
                                      "sha256": hashlib.sha256(checkpoint.read_bytes()).hexdigest()}
    assert sorted(p.name for p in out.iterdir()) == ["dense.onnx", "encoder.onnx", "manifest.json"]
    bev = np.random.default_rng(0).random((1, 16, 128, 128), dtype=np.float32)
    got = ort.InferenceSession(str(out / "dense.onnx")).run(["box"], {"bev": bev})[0]
    with torch.no_grad():
        want = trained.dense(torch.from_numpy(bev)).box.numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)  # the checkpoint's weights are the ones shipped


def test_gate_refuses_grid_sample_motion_with_exit_1_unless_gpu_fallback(tmp_path, capsys):
    """TimePillars with `interpolation` motion puts GridSample into dense.onnx: not DLA."""
    from tp_plugin.models.detectors.timepillars import variant_config

    load_builtins()
    config = _config_file(tmp_path, variant_config("tiny", "interpolation"))
    out = tmp_path / "exports" / "interp"
    assert main(["export", "timepillars", "--config", config, "--out", str(out)]) == 1
    captured = capsys.readouterr()
    assert "FAIL" in captured.out and "GridSample" in captured.out  # the lint report is printed
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and "refused: dense.onnx fails orin-dla-trt10" in err
    assert f"nothing written to {out}" in err
    assert not out.exists() and not out.parent.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cfg.json"]

    assert main(["export", "timepillars", "--config", config, "--out", str(out), "--allow-gpu-fallback"]) == 0
    assert "pass (0 errors" in capsys.readouterr().out
    manifest = read_manifest(out)
    assert manifest["allow_gpu_fallback"] is True and manifest["preset"] is None
    assert manifest["config"]["motion"]["type"] == "interpolation"
    assert any(f["op_type"] == "GridSample" for f in manifest["lint"]["findings"])  # recorded, not hidden
    assert manifest["lint"]["summary"]["placement"]["gpu"] >= 1
    # a recurrent model without host gates keeps the ego map as its motion input, and the runtime feeds it
    assert [t["name"] for t in manifest["graphs"]["dense.onnx"]["inputs"]] == ["bev", "h_prev", "ego_map"]
    assert "motion_gates" not in manifest["runtime"]
    assert main(["run", str(out), "--data", "synthetic", "--frames", "2", "--threads", "1"]) == 0


def _config_file(tmp_path: Path, cfg: object, name: str = "cfg.json") -> str:
    path = tmp_path / name
    path.write_text(json.dumps(cfg))
    return str(path)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["export", "nosuchmodel", "--out", "{out}"], "unknown model type 'nosuchmodel'"),
        (["export", "pointpillars", "--preset", "huge", "--out", "{out}"], "huge"),
        (["export", "pointpillars", "--target", "xavier-dla", "--out", "{out}"], "xavier-dla"),
        (["export", "pointpillars", "--opset", "17", "--out", "{out}"], "opset >= 18"),
        (["export", "pointpillars", "--opset", "99", "--out", "{out}"], "knows opsets up to"),
        (["export", "pointpillars", "--config", "{missing}", "--out", "{out}"], "no such file"),
        (["export", "pointpillars", "--config", "{badjson}", "--out", "{out}"], "not valid JSON"),
        (["export", "pointpillars", "--config", "{other}", "--out", "{out}"], "is for model 'mf_pointpillars'"),
        (["export", "pointpillars", "--config", "{typo}", "--out", "{out}"], "n_pionts"),
        (["export", "pointpillars", "--checkpoint", "{missing}", "--out", "{out}"], "does not exist"),
        (["export", "pointpillars", "--checkpoint", "{badjson}", "--out", "{out}"], "not a safetensors file"),
        (["export", "pointpillars", "--out", "{file}"], "not a directory"),
        (["export", "pointpillars", "--out", "{foreign}"], "refusing to overwrite"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, message, tmp_path, capsys):
    (tmp_path / "bad.json").write_text("{nope")
    (tmp_path / "file").write_text("x")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    values = {
        "out": str(tmp_path / "out"), "missing": str(tmp_path / "missing.json"), "badjson": str(tmp_path / "bad.json"),
        "other": _config_file(tmp_path, {"type": "mf_pointpillars"}, "other.json"),
        "typo": _config_file(tmp_path, {"type": "pointpillars", "n_pionts": 5}, "typo.json"),
        "file": str(tmp_path / "file"), "foreign": str(tmp_path / "foreign"),
    }
    assert main([a.format(**values) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tp export: error:") and len(err.splitlines()) == 1 and message in err
    assert not (tmp_path / "out").exists()
    assert (tmp_path / "foreign" / "notes.txt").read_text() == "mine"


def test_mismatched_checkpoint_is_refused(tmp_path, capsys):
    import torch
    from safetensors.torch import save_file

    path = tmp_path / "w.safetensors"
    save_file({"encoder.linear.weight": torch.zeros(3)}, str(path))  # one key of the wrong shape
    assert main(["export", "pointpillars", "--preset", "tiny", "--checkpoint", str(path),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "does not fit the model" in err and not (tmp_path / "o").exists()
    load_builtins()
    model = MODELS.build(MODELS.preset_config("pointpillars", "tiny"))
    state = model.state_dict()
    state["encoder.linear.weight"] = torch.zeros(3)
    save_file(state, str(path))
    assert main(["export", "pointpillars", "--preset", "tiny", "--checkpoint", str(path),
                 "--out", str(tmp_path / "o")]) == 2
    assert "wrong shape, e.g. encoder.linear.weight [3] in the file" in capsys.readouterr().err


def test_preset_and_config_are_exclusive(tmp_path):
    done = subprocess.run([str(TP), "export", "pointpillars", "--preset", "tiny", "--config", "c.json",
                           "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].startswith("tp export: error: argument --config")
    assert "Traceback" not in done.stderr


def test_unwritable_out_and_non_finite_checkpoint_are_exit_2(tmp_path, capsys):
    """/proc refuses mkdir even for root (where os.access says yes); NaN weights would ship silently."""
    import torch

    assert main(["export", "pointpillars", "--preset", "tiny", "--out", "/proc/tp-no-such/x"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tp export: error:") and len(err.splitlines()) == 1 and "cannot be written" in err
    load_builtins()
    model = MODELS.build(MODELS.preset_config("pointpillars", "tiny"))
    with torch.no_grad():
        model.encoder.linear.weight.fill_(float("nan"))
    save_weights(model, tmp_path / "nan.safetensors")
    assert main(["export", "pointpillars", "--preset", "tiny", "--checkpoint", str(tmp_path / "nan.safetensors"),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "NaN or inf, e.g. encoder.linear.weight" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()
