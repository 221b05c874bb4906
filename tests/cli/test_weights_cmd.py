"""`tp weights` and `--weights NAME` on `tp export`, `tp eval` and `tp run`: output, checks, exit codes.

A temporary index folder holds real tiny models' weights; torch runs on one thread (tests/conftest.py).
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tp_plugin import pretrained_index
from tp_plugin.cli.main import main
from tp_plugin.export import read_manifest
from tp_plugin.models.pretrained import entry_for_file, get_weights, write_index
from tp_plugin.models.weights import save_weights
from tp_plugin.registries import MODELS, load_builtins

ENTRIES = (("pp-tiny-test-v1", "pointpillars", 0), ("pp-tiny-test-v2", "pointpillars", 1),
           ("tp-tiny-test-v1", "timepillars", 2))
JSON_KEYS = {"name", "model", "preset", "file", "bytes", "sha256", "summary", "command", "train_config",
             "metrics", "evaluation", "path"}


@pytest.fixture(scope="module")
def index_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, torch.nn.Module]]:
    """Weights of tiny models (seeds 0-2) and their index; returns the folder and the models saved."""
    load_builtins()
    folder = tmp_path_factory.mktemp("pretrained")
    models, entries = {}, []
    for i, (name, model, seed) in enumerate(ENTRIES):
        torch.manual_seed(seed)
        models[name] = MODELS.build(MODELS.preset_config(model, "tiny")).eval()
        path = save_weights(models[name], folder / f"{name}.safetensors")
        entries.append(entry_for_file(
            name, model, "tiny", path, summary=f"{name}: test weights", command="tp train --config cfg.json",
            train_config={"steps": 1}, metrics={"NDS": 0.25 + i / 10, "mAP": 0.125},
            evaluation={"split": "test", "frames": 4, "past_scans": 10, "score_floor": 0.05, "command": "tp eval"}))
    write_index(folder, entries)
    return folder, models


@pytest.fixture
def shipped(index_dir, monkeypatch) -> tuple[Path, dict[str, torch.nn.Module]]:
    monkeypatch.setattr(pretrained_index, "DEFAULT_DIR", index_dir[0])
    return index_dir


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], code: int = 2) -> str:
    assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"tp {argv[0]}: error: ") and "\n" not in err and "Traceback" not in err, err
    return err


def test_weights_table_and_json(shipped, capsys):
    assert main(["weights"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["name", "model", "preset", "MB", "test", "NDS", "mAP", "sha256", "summary"]
    sha = get_weights("tp-tiny-test-v1").sha256[:12]
    assert lines[3].split()[:7] == ["tp-tiny-test-v1", "timepillars", "tiny", "1.3", "0.450", "0.125", sha]
    assert main(["weights", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == [name for name, _, _ in ENTRIES]
    for row, (name, model, _) in zip(rows, ENTRIES, strict=True):
        path = shipped[0] / f"{name}.safetensors"
        assert set(row) == JSON_KEYS and (row["model"], row["preset"], row["file"]) == (model, "tiny", path.name)
        assert row["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest() and row["bytes"] == path.stat().st_size
        assert row["metrics"]["mAP"] == 0.125 and row["evaluation"]["split"] == "test" and Path(row["path"]) == path
    assert main(["weights", "--json", "--model", "pointpillars"]) == 0
    assert [r["name"] for r in json.loads(capsys.readouterr().out)] == ["pp-tiny-test-v1", "pp-tiny-test-v2"]
    assert main(["weights", "--model", "pointpillars", "--preset", "lite-120m"]) == 0
    assert capsys.readouterr().out.startswith("no shipped weights fit pointpillars lite-120m; shipped: "
                                              "pp-tiny-test-v1 (pointpillars tiny)")


def test_no_weights_shipped(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(pretrained_index, "DEFAULT_DIR", tmp_path)
    assert main(["weights"]) == 0
    assert capsys.readouterr().out.startswith("no pretrained weights are shipped with this tp-plugin")
    assert main(["weights", "--json"]) == 0 and json.loads(capsys.readouterr().out) == []
    (tmp_path / "index.json").write_text('{"format": 1, "weights": [{"name": "x"}]}')
    assert str(tmp_path / "index.json") in one_line_error(capsys, ["weights"])


def test_weights_lists_without_importing_torch():
    code = ("import sys; from tp_plugin.cli.main import main; rc = main(['weights', '--json']); "
            "assert rc == 0, rc; assert 'torch' not in sys.modules, 'torch imported'")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert isinstance(json.loads(done.stdout), list)


def test_export_with_weights_records_them(shipped, tmp_path, capsys):
    import numpy as np
    import onnxruntime as ort

    entry = get_weights("pp-tiny-test-v1")
    out = tmp_path / "pp"
    assert main(["export", "pointpillars", "--weights", entry.name, "--out", str(out)]) == 0  # preset: the entry's
    assert f"exported pointpillars (preset tiny) with weights {entry.name} to {out}" in capsys.readouterr().out
    manifest = read_manifest(out)
    assert manifest["checkpoint"] == {"file": entry.file, "sha256": entry.sha256}
    assert manifest["weights"] == entry.name and manifest["preset"] == "tiny"
    bev = np.random.default_rng(0).random((1, 16, 128, 128), dtype=np.float32)
    got = ort.InferenceSession(str(out / "dense.onnx")).run(["box"], {"bev": bev})[0]
    with torch.no_grad():
        want = shipped[1][entry.name].dense(torch.from_numpy(bev)).box.numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)  # the shipped weights are the ones exported

    err = one_line_error(capsys, ["run", str(out), "--weights", "pp-tiny-test-v2", "--data", "synthetic"])
    other = get_weights("pp-tiny-test-v2").sha256[:12]
    assert (f"{out} was exported from checkpoint {entry.file} (sha256 {entry.sha256[:12]}), not from weights "
            f"'pp-tiny-test-v2' (sha256 {other})") in err
    assert main(["run", str(out), "--weights", entry.name, "--data", "synthetic", "--frames", "2", "--quiet",
                 "--threads", "1"]) == 0
    assert "2 frames of pointpillars (single-pass)" in capsys.readouterr().out


def test_export_refuses_weights_that_do_not_fit(shipped, tmp_path, capsys):
    out = tmp_path / "x"
    err = one_line_error(capsys, ["export", "pointpillars", "--preset", "tiny", "--weights", "tp-tiny-test-v1",
                                  "--out", str(out)])
    assert err.endswith("weights 'tp-tiny-test-v1' are for timepillars tiny, not pointpillars tiny; "
                        "weights that fit pointpillars tiny: pp-tiny-test-v1, pp-tiny-test-v2")
    assert "did you mean 'pp-tiny-test-v1'" in one_line_error(
        capsys, ["export", "pointpillars", "--weights", "pp-tiny-tset-v1", "--out", str(out)])
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(MODELS.preset_config("pointpillars", "tiny")))
    assert "--weights cannot be combined with --config" in one_line_error(
        capsys, ["export", "pointpillars", "--config", str(cfg), "--weights", "pp-tiny-test-v1", "--out", str(out)])
    assert main(["export", "pointpillars", "--checkpoint", "w.safetensors", "--weights", "pp-tiny-test-v1",
                 "--out", str(out)]) == 2
    assert "not allowed with argument" in capsys.readouterr().err
    assert not out.exists()


def test_run_needs_dir_or_weights(capsys):
    err = one_line_error(capsys, ["run", "--data", "synthetic"])
    assert err.endswith("give DIR (a `tp export` directory) or --weights NAME (shipped weights, see `tp weights`)")


def test_run_weights_exports_once_into_the_cache(shipped, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    entry = get_weights("tp-tiny-test-v1")
    argv = ["run", "--weights", entry.name, "--data", "synthetic", "--frames", "3", "--quiet", "--threads", "1"]
    folder = tmp_path / "cache" / "tp-plugin" / "exports" / f"{entry.name}-{entry.sha256[:12]}"
    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert f"exporting weights {entry.name} to {folder}" in err and "3 frames of timepillars (recurrent)" in out
    manifest = read_manifest(folder)
    assert manifest["checkpoint"]["sha256"] == entry.sha256 and manifest["weights"] == entry.name
    assert main(argv) == 0  # the second run reuses the export
    out, err = capsys.readouterr()
    assert "exporting" not in err and "3 frames of timepillars" in out
    # no staging folders left behind; the lock file that serialises concurrent runs stays
    assert sorted(p.name for p in folder.parent.iterdir()) == [folder.name, folder.name + ".lock"]
    dense = folder / "dense.onnx"
    dense.write_bytes(dense.read_bytes() + b"\0")  # a changed graph: its manifest no longer verifies
    assert main(argv) == 0
    assert "exporting weights" in capsys.readouterr().err
    read_manifest(folder)


def test_eval_with_weights(shipped, tmp_path, capsys):
    metrics = tmp_path / "m.json"
    assert main(["eval", "--weights", "pp-tiny-test-v2", "--data", "synthetic", "--frames", "1",
                 "--json", str(metrics)]) == 0
    assert "running pointpillars/tiny on 1 synthetic val frame(s)" in capsys.readouterr().err
    assert {"NDS", "mAP"} <= set(json.loads(metrics.read_text()))
    err = one_line_error(capsys, ["eval", "--model", "timepillars", "--weights", "pp-tiny-test-v1",
                                  "--data", "synthetic"])
    assert err.endswith("not timepillars; weights that fit timepillars: tp-tiny-test-v1")
    assert main(["eval", "--model", "pointpillars", "--checkpoint", "w.safetensors", "--weights",
                 "pp-tiny-test-v1", "--data", "synthetic"]) == 2
    assert "not allowed with argument" in capsys.readouterr().err
    assert "missing --data" in one_line_error(capsys, ["eval", "--weights", "pp-tiny-test-v1"])
    err = one_line_error(capsys, ["eval", "--weights", "pp-tiny-test-v1", "--preset", "zod-120m", "--data",
                                  "synthetic"])  # a preset the weights are not for, without --model
    assert "not preset zod-120m" in err and "pointpillars tiny" in err
