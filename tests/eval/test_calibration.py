"""Score calibration: the Platt fit, the fold into the class conv, the matching it fits on, and `tp calibrate`."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from tp_plugin.cli.main import main
from tp_plugin.data.types import CLASS_NAMES, Boxes
from tp_plugin.eval.calibration import fold_calibration, platt_fit, reliability
from tp_plugin.eval.metrics import detection_outcomes
from tp_plugin.models.weights import read_weights


def _log_loss(a: float, b: float, z: np.ndarray, y: np.ndarray) -> float:
    q = np.clip(1 / (1 + np.exp(-(a * z + b))), 1e-12, 1 - 1e-12)
    return float(-(y * np.log(q) + (1 - y) * np.log(1 - q)).mean())


def test_platt_fit_recovers_the_generating_map_and_is_the_log_loss_minimum() -> None:
    rng = np.random.default_rng(0)
    z = rng.normal(0.5, 2.0, 200_000)
    y = rng.random(len(z)) < 1 / (1 + np.exp(-(1.7 * z - 2.3)))
    a, b = platt_fit(z, y, l2=0.0)
    assert a == pytest.approx(1.7, abs=0.03) and b == pytest.approx(-2.3, abs=0.03)
    # Oracle: no point of a fine grid around the fit has a lower log loss.
    best = _log_loss(a, b, z, y)
    grid = [(a + da, b + db) for da in np.linspace(-0.05, 0.05, 11) for db in np.linspace(-0.05, 0.05, 11)]
    assert best <= min(_log_loss(x, w, z, y) for x, w in grid) + 1e-12


def test_platt_fit_needs_both_outcomes() -> None:
    with pytest.raises(ValueError, match="both true and false"):
        platt_fit(np.zeros(4), np.ones(4))
    with pytest.raises(ValueError, match="3 logits but 2 outcomes"):
        platt_fit(np.zeros(3), np.ones(2))


def test_fold_maps_each_class_logit_difference_and_keeps_background() -> None:
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(6, 4, 1)
    x = torch.randn(2, 6, 5, 7)
    before = conv(x).detach().double()
    slopes, offsets = [2.0, 0.5, 1.25], [-3.0, 1.0, 0.0]
    fold_calibration(conv, slopes, offsets)
    after = conv(x).detach().double()
    torch.testing.assert_close(after[:, 0], before[:, 0])
    for c, (a, b) in enumerate(zip(slopes, offsets, strict=True), start=1):
        want = a * (before[:, c] - before[:, 0]) + b
        torch.testing.assert_close(after[:, c] - after[:, 0], want, atol=1e-5, rtol=1e-5)


def test_fold_refuses_a_map_that_is_not_monotone() -> None:
    conv = torch.nn.Conv2d(3, 4, 1)
    with pytest.raises(ValueError, match="slopes must be > 0"):
        fold_calibration(conv, [1.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="need 3 slopes"):
        fold_calibration(conv, [1.0], [0.0])


def test_reliability_by_hand() -> None:
    scores = np.array([0.95, 0.92, 0.35, 0.31, 0.05])
    true = np.array([True, False, True, True, False])
    r = reliability("Vehicle", scores, true)
    assert (r.at_03, r.true_at_03, r.at_05, r.true_at_05) == (4, 3, 2, 1)
    # bins: 0.9-1.0 holds 0.95, 0.92 (mean 0.935, precision 0.5); 0.3-0.4 holds 0.35, 0.31 (0.33, 1.0);
    # 0.0-0.1 holds 0.05 (precision 0).
    want = 0.4 * abs(0.935 - 0.5) + 0.4 * abs(0.33 - 1.0) + 0.2 * 0.05
    assert r.ece == pytest.approx(want)


def _boxes(xy: np.ndarray, label: np.ndarray, score: np.ndarray | None = None,
           ignore: np.ndarray | None = None) -> Boxes:
    n = len(xy)
    center = np.concatenate([xy, np.zeros((n, 1))], axis=1)
    return Boxes(center, np.tile([4.0, 1.8, 1.5], (n, 1)), np.zeros(n), label.astype(np.int64),
                 np.zeros(n, bool) if ignore is None else ignore, None, score)


def _brute_force(gt: dict[str, Boxes], pred: dict[str, Boxes], c: int, th: float) -> list[tuple[float, bool]]:
    """Per frame, by descending score, each prediction of class c takes the nearest free care GT within th."""
    out = []
    for name, p in pred.items():
        g = gt[name]
        care = [k for k in range(len(g)) if g.label[k] == c and not g.ignore[k]]
        free = set(care)
        for k in sorted((k for k in range(len(p)) if p.label[k] == c), key=lambda k: (-p.score[k], -k)):
            dist = {j: float(np.hypot(*(p.center[k, :2] - g.center[j, :2]))) for j in free}
            hit = min(dist, key=lambda j: (dist[j], j)) if dist else None
            if hit is not None and dist[hit] < th:
                free.discard(hit)
                out.append((float(p.score[k]), True))
                continue
            near_ignore = any(g.label[j] == c and g.ignore[j] and np.hypot(*(p.center[k, :2] - g.center[j, :2])) < th
                              for j in range(len(g)))
            if not near_ignore:
                out.append((float(p.score[k]), False))
    return sorted(out)


def test_detection_outcomes_equal_a_brute_force_greedy_match() -> None:
    rng = np.random.default_rng(3)
    gt, pred = {}, {}
    for f in range(6):
        n, m = int(rng.integers(0, 8)), int(rng.integers(0, 15))
        gxy = rng.uniform(5, 40, (n, 2))
        gt[f"f{f}"] = _boxes(gxy, rng.integers(0, 3, n), ignore=rng.random(n) < 0.2)
        pxy = np.concatenate([gxy[rng.integers(0, max(n, 1), m)] if n else rng.uniform(5, 40, (m, 2))]) \
            + rng.normal(0, 1.2, (m, 2))
        pred[f"f{f}"] = _boxes(pxy, rng.integers(0, 3, m), rng.random(m))
    outcomes = detection_outcomes(gt, pred, dist_th=2.0)
    assert len(outcomes) == len(CLASS_NAMES)
    for c, (scores, true, objects) in enumerate(outcomes):
        assert sorted(zip(scores.tolist(), true.tolist(), strict=True)) == _brute_force(gt, pred, c, 2.0)
        assert objects == sum(int(((g.label == c) & ~g.ignore).sum()) for g in gt.values())


@pytest.mark.parametrize("weights", ["pointpillars-lite-120m-synth-v1"])
def test_tp_calibrate_fits_the_shipped_weights_and_changes_only_the_class_conv(
        weights: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal.safetensors"
    argv = ["calibrate", "--weights", weights, "--data", "synthetic", "--data-preset", "v1", "--frames", "6",
            "--rounds", "1", "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}" in printed and "Vehicle" in printed
    report = json.loads(out.with_suffix(".json").read_text())
    vehicle = report["classes"]["Vehicle"]
    assert vehicle["fitted"] and vehicle["slope"] > 0
    # The v1 weights over-state their scores (the issue: 50 boxes a frame at 0.3 for 15 objects); after the fit
    # the boxes at 0.3 are fewer, a larger share of them true, and the scores state precision better.
    before, after = vehicle["before"], vehicle["after"]
    assert after["at_03"] < before["at_03"]
    assert after["true_at_03"] / max(after["at_03"], 1) > before["true_at_03"] / max(before["at_03"], 1)
    assert after["ece"] < before["ece"]
    from tp_plugin.pretrained_index import get_weights

    original = read_weights(get_weights(weights).path)
    calibrated = read_weights(out)
    assert json.loads(calibrated.metadata["calibration"])["classes"]["Vehicle"]["slope"] == vehicle["slope"]
    changed = sorted(k for k in original.state if not torch.equal(original.state[k], calibrated.state[k]))
    assert changed == ["dense.head.cls.bias", "dense.head.cls.weight"]


def test_tp_calibrate_run_dir_reads_the_runs_config_and_val_frames(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """A run folder brings its model, its val data (through the render cache) and best.safetensors."""
    import shutil

    from tp_plugin.pretrained_index import get_weights
    from tp_plugin.train.config import resolve_config_path

    run = tmp_path / "run"
    run.mkdir()
    config = json.loads(resolve_config_path("pointpillars-lite-120m").read_text())
    config["val_data"] = {"type": "synthetic", "split": "val", "num_frames": 8, "num_past": 0,
                          "sensors": [{"preset": "os1-128"}]}
    config["data"]["cache_dir"] = str(tmp_path / "cache")
    (run / "config.json").write_text(json.dumps(config))
    shutil.copyfile(get_weights("pointpillars-lite-120m-synth-v1").path, run / "best.safetensors")
    assert main(["calibrate", str(run), "--frames", "8", "--rounds", "1"]) == 0
    assert f"wrote {run / 'calibrated.safetensors'}" in capsys.readouterr().out
    report = json.loads((run / "calibration.json").read_text())
    assert report["frames"] == 8 and report["source"] == str(run / "best.safetensors")
    assert any((tmp_path / "cache").rglob("*")), "the val frames go through the run's render cache"


@pytest.mark.parametrize(("argv", "message"), [
    (["calibrate"], "give a RUN_DIR, or --model, --checkpoint and --data"),
    (["calibrate", "--weights", "pointpillars-lite-120m-synth-v1"], "give a RUN_DIR, or --model"),
    (["calibrate", "--weights", "pointpillars-lite-120m-synth-v1", "--data", "synthetic"], "give --out"),
    (["calibrate", "RUN", "--model", "pointpillars"], "RUN_DIR brings its own model and data: drop --model"),
    (["calibrate", "RUN"], "no config.json"),
    (["calibrate", "RUN", "--floor", "1.5"], "--floor must be in (0, 1)"),
    (["calibrate", "RUN", "--rounds", "0"], "--rounds must be >= 1"),
    (["calibrate", "--weights", "pointpillars-lite-120m-synth-v1", "--data", "synthetic", "--out", "W.json"],
     "--json and --out are the same file"),
    (["calibrate", "--weights", "pointpillars-lite-120m-synth-v1", "--data", "synthetic", "--out", "W.safetensors",
      "--device", "nosuch"], "--device: unknown torch device"),
])
def test_tp_calibrate_bad_input_is_one_line(argv: list[str], message: str, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    argv = [str(tmp_path / "run") if a == "RUN" else str(tmp_path / a) if a.startswith("W.") else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


@pytest.mark.parametrize("name", ["pointpillars", "mf_pointpillars", "timepillars"])
def test_every_detector_has_the_one_class_conv_calibration_folds_into(name: str) -> None:
    from tp_plugin import registries
    from tp_plugin.eval.calibration import class_conv

    registries.load_builtins()
    model = registries.MODELS.build(registries.MODELS.preset_config(name, "tiny"))
    conv = class_conv(model)
    assert conv.out_channels == 1 + len(CLASS_NAMES) and conv.kernel_size == (1, 1)
    with pytest.raises(ValueError, match="one AnchorFreeHead, found 0"):
        class_conv(torch.nn.Sequential(torch.nn.Conv2d(2, 4, 1)))


def test_the_cli_default_rounds_are_the_librarys() -> None:
    from tp_plugin.cli import calibrate_cmd
    from tp_plugin.eval import calibration

    assert calibrate_cmd.ROUNDS == calibration.ROUNDS


def test_platt_fit_converges_on_saturated_over_confident_scores() -> None:
    """Scores near 1 but mostly false (what calibration exists to fix): plain Newton from (1, 0) diverged here."""
    rng = np.random.default_rng(1)
    z = np.full(400, 13.8)
    y = rng.random(400) < 0.05
    a, b = platt_fit(z, y)
    q = 1 / (1 + np.exp(-(a * 13.8 + b)))
    assert abs(q - y.mean()) < 0.01
    z = np.concatenate([rng.uniform(3.0, 14.0, 1000), rng.normal(-2.0, 1.0, 1000)])
    y = rng.random(2000) < 0.1
    a, b = platt_fit(z, y)
    assert np.isfinite([a, b]).all() and abs(a) < 1.0
    best = _log_loss(a, b, z, y)
    assert best <= _log_loss(1.0, 0.0, z, y) and best <= _log_loss(0.0, np.log(y.mean() / (1 - y.mean())), z, y) + 1e-9


@pytest.mark.parametrize(("config", "message"), [
    ("{not json", "config.json: cannot read it"),
    ('{"model": {"type": "pointpillars"}}', "a training config with 'model' and 'val_data' objects is needed"),
    ('{"model": {"type": "pointpilars"}, "val_data": {"type": "synthetic"}}', "did you mean 'pointpillars'"),
])
def test_a_run_folder_that_cannot_be_calibrated_is_one_line(config: str, message: str, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """The library (tp_plugin.train.calibrate, the study's path) and `tp calibrate RUN_DIR` refuse alike."""
    from tp_plugin.train.calibrate import RunFolderError, load_run

    run = tmp_path / "run"
    run.mkdir()
    (run / "best.safetensors").write_bytes(b"")
    with pytest.raises(RunFolderError, match=r"no config\.json"):
        load_run(run, 1)
    (run / "config.json").write_text(config)
    with pytest.raises(RunFolderError, match=re.escape(message)) as caught:
        load_run(run, 1)
    assert "\n" not in str(caught.value)
    assert main(["calibrate", str(run)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
