"""`tp train` from the command line: shipped configs, --set overrides checked like the file, one-line errors."""

from __future__ import annotations

import json

import pytest

from tp_plugin.cli.main import main
from tp_plugin.train.config import apply_overrides, shipped_configs, validate_train_config

from .conftest import read_jsonl, small_config


def test_shipped_configs_validate_for_all_three_models_and_every_preset() -> None:
    names = shipped_configs()
    assert names == sorted(f"{m}-{p}" for m in ("mf_pointpillars", "pointpillars", "timepillars")
                           for p in ("lite-120m", "tiny", "zod-120m"))
    from tp_plugin.train.config import CONFIG_DIR

    for name in names:
        cfg = validate_train_config(json.loads((CONFIG_DIR / f"{name}.json").read_text()))
        assert cfg.model.type_name == name.rsplit("-", 2 if name.endswith("-120m") else 1)[0]
        data = {cfg.train_data.type_name, cfg.val_data.type_name}
        assert data == ({"zod"} if "zod" in name else {"synthetic"}), name


def test_set_overrides_are_checked_like_the_file() -> None:
    base = {"steps": 3}
    out = apply_overrides(base, ["optim.lr=0.01", "cycle.k_max=4", "data.augment.flip_y_prob=0", "eval.every=7"])
    cfg = validate_train_config(out)
    assert (cfg.optim.lr, cfg.cycle.k_max, cfg.data.augment.flip_y_prob, cfg.eval.every) == (0.01, 4, 0.0, 7)
    assert base == {"steps": 3}  # the caller's dict is never changed
    with pytest.raises(Exception, match=r"--set train\.optim\.lrr: unknown key 'lrr' \(did you mean 'lr'\?\)"):
        apply_overrides(base, ["optim.lrr=1"])
    with pytest.raises(Exception, match=r"train\.cycle: .*k_min \(5\) must be <= k_max \(2\)"):
        validate_train_config(apply_overrides(base, ["cycle.k_min=5", "cycle.k_max=2"]))


def test_tp_train_runs_from_the_cli_and_refuses_bad_input(tmp_path, train_cache, capsys) -> None:
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps(small_config("mf_pointpillars", train_cache, steps=2)))
    run = tmp_path / "run"
    assert main(["train", str(cfg_file), "--out", str(run), "--set", "steps=3", "--no-progress"]) == 0
    assert "trained 3 steps" in capsys.readouterr().out
    assert [r["step"] for r in read_jsonl(run / "metrics.jsonl") if r["kind"] == "eval"] == [3]
    assert (run / "loss_curve.png").stat().st_size > 1000
    assert main(["train", str(cfg_file), "--out", str(run), "--set", "stepz=3"]) == 2
    assert "unknown key 'stepz' (did you mean 'steps'?)" in capsys.readouterr().err
    assert main(["train", "pointpillars-lite", "--out", str(tmp_path / "x")]) == 2
    assert "did you mean 'pointpillars-lite-120m'" in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path / "nothing")]) == 2
    assert "no config.json there" in capsys.readouterr().err
    assert main(["train", str(cfg_file), "--out", str(tmp_path / "z"), "--set", 'transfer.freeze=["encodr"]']) == 2
    err = capsys.readouterr().err
    assert "no module 'encodr'" in err and "did you mean 'encoder'" in err and len(err.strip().splitlines()) == 1
    # the refused run left only its config.json: the same --out can be used again
    assert main(["train", str(cfg_file), "--out", str(tmp_path / "z"), "--set", "steps=1", "--no-progress"]) == 0
    capsys.readouterr()
    (tmp_path / "bad.json").write_text("{")
    assert main(["train", str(tmp_path / "bad.json"), "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err
    assert "not valid JSON" in err and len(err.strip().splitlines()) == 1
