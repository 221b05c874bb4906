"""benchmarks/study.py: every variant's config is a valid `tp train` config with the study's protocol."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from tp_plugin.pretrained_index import get_weights
from tp_plugin.registries import MODELS, load_builtins
from tp_plugin.train.config import resolve_config_path, train_config_dict, validate_train_config

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


@pytest.fixture(scope="module")
def study():
    sys.path.insert(0, str(BENCH))
    try:
        spec = importlib.util.spec_from_file_location("study_under_test", BENCH / "study.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses look their module up
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop("study_under_test", None)
        sys.path.remove(str(BENCH))


def resolved(study, name: str, root: Path, seed: int = 0) -> dict:
    return train_config_dict(validate_train_config(study.train_config(study.BY_NAME[name], seed, root)))


def test_every_variant_is_a_valid_train_config(study, tmp_path):
    load_builtins()
    names = [v.name for v in study.VARIANTS]
    assert len(set(names)) == len(names) == 29
    for name in names:
        cfg = resolved(study, name, tmp_path)
        assert cfg["steps"] == study.BY_NAME[name].steps and cfg["train_data"]["split"] == "train"


def test_pointpillars_is_the_shipped_config(study, tmp_path):
    shipped = json.loads(resolve_config_path("pointpillars-lite-120m").read_text())
    assert shipped.get("threads") is None  # the shipped config leaves torch's threads to the machine
    # the study pins the thread count of its machine, a run-time setting that changes nothing learnt
    shipped["threads"] = study.STUDY_THREADS
    assert resolved(study, "pointpillars_base", tmp_path) == train_config_dict(validate_train_config(shipped))
    # the main PointPillars is a third cosine of the same config; the second starts from the first one's best
    # weights and the third from the second's, both at the lower peak rate and with sparse boxes as background
    for name, start, steps in (("pointpillars_c2", "pointpillars_base", study.PP_MORE_STEPS),
                               ("pointpillars", "pointpillars_c2", study.PP_MEDIA_STEPS)):
        more = {**shipped, "seed": 1, "steps": steps, "max_minutes": study.BY_NAME[name].max_minutes,
                "transfer": {"init_from": str(tmp_path / f"{start}-s1" / "best.safetensors"), "freeze": []},
                "data": {**shipped["data"], "sparse_boxes": "background"},
                "optim": {**shipped["optim"], "lr": 0.001}}
        assert resolved(study, name, tmp_path, seed=1) == train_config_dict(validate_train_config(more))
    assert study.lineage("pointpillars") == ["pointpillars_base", "pointpillars_c2", "pointpillars"]
    assert study.lineage("timepillars_conv") == ["pointpillars_base", "pointpillars_c2", "pointpillars",
                                                 "timepillars_c1", "timepillars_conv"]
    # MF PointPillars starts from the main PointPillars too (the first layer of its encoder does not fit)
    assert study.lineage("mf_pointpillars") == ["pointpillars_base", "pointpillars_c2", "pointpillars",
                                                "mf_pointpillars"]
    mf = resolved(study, "mf_pointpillars", tmp_path, seed=1)
    assert mf["transfer"] == {"init_from": str(tmp_path / "pointpillars-s1" / "best.safetensors"), "freeze": [],
                              "widen": []}
    assert mf["data"]["sparse_boxes"] == "background" and mf["optim"]["lr"] == 0.001


def test_a_variant_starts_from_shipped_weights_and_trains_on_its_own_world(study, tmp_path):
    from tp_plugin.registries import DATASETS

    load_builtins()
    neg = resolved(study, "pointpillars_neg", tmp_path)
    shipped = get_weights("pointpillars-lite-120m-synth-v2")
    # the file, not a lost run folder
    assert neg["transfer"] == {"init_from": str(shipped.path), "freeze": [], "widen": []}
    # its lineage goes through the variant those weights were shipped from
    assert study.lineage("pointpillars_neg") == [*study.lineage("pointpillars"), "pointpillars_neg"]
    train, val = DATASETS.build(neg["train_data"]).settings, DATASETS.build(neg["val_data"]).settings
    assert train.clutter == 1.5 and {k.empty for k in train.scenes} == {0.15}
    main = resolved(study, "pointpillars", tmp_path)
    assert val == DATASETS.build(main["val_data"]).settings  # val (and so test) keep the main models' world
    assert train.sensors == val.sensors and [k.type_name for k in train.scenes] == [k.type_name for k in val.scenes]
    # the test splits are drawn from the val world: the same scenes as the main PointPillars' test
    assert study.split_configs(neg["val_data"], neg["train_data"]) == study.split_configs(main["val_data"])
    # the long cosine continues it on the same world over more scenes
    long = resolved(study, "pointpillars_long", tmp_path)
    assert long["transfer"] == {"init_from": str(tmp_path / "pointpillars_neg" / "best.safetensors"), "freeze": [],
                              "widen": []}
    assert {**long["train_data"], "num_frames": 0} == {**neg["train_data"], "num_frames": 0}
    assert long["train_data"]["num_frames"] == 8000 and long["val_data"] == neg["val_data"]
    mf = resolved(study, "mf_pointpillars_neg", tmp_path)
    assert mf["transfer"] == {"init_from": str(tmp_path / "pointpillars_neg" / "best.safetensors"), "freeze": [],
                              "widen": []}
    assert {**mf["train_data"], "num_frames": 0} == {**neg["train_data"], "num_frames": 0}
    # the MF from the shipped PointPillars v3: its encoder's first layer widened by the time lag's column
    pp3 = resolved(study, "mf_pointpillars_pp3", tmp_path)
    assert pp3["transfer"] == {"init_from": str(get_weights("pointpillars-lite-120m-synth-v3").path), "freeze": [],
                               "widen": ["encoder.linear@4"]}
    assert pp3["train_data"] == mf["train_data"] and pp3["val_data"] == neg["val_data"]
    thin = resolved(study, "pointpillars_thin", tmp_path)  # PointPillars v3 again, on the long cosine's world
    assert thin["transfer"]["init_from"] == pp3["transfer"]["init_from"] and thin["transfer"]["widen"] == []
    assert thin["train_data"] == long["train_data"] and thin["data"]["sparse_boxes"] == "background"
    mp6 = resolved(study, "pointpillars_mp6", tmp_path)  # the same cosine with the sparse rule at 6 points
    assert mp6["data"]["min_points"] == 6 and thin["data"]["min_points"] == 3
    assert {k: v for k, v in mp6["data"].items() if k != "min_points"} == {
        k: v for k, v in thin["data"].items() if k != "min_points"}
    assert mp6["train_data"] == thin["train_data"] and mp6["transfer"] == thin["transfer"]
    bg = resolved(study, "pointpillars_bg", tmp_path)  # the same cosine, background weighed more by the focal loss
    assert bg["loss"]["alpha"] == 0.25 and thin["loss"]["alpha"] == 0.5
    assert bg["data"] == thin["data"] and bg["train_data"] == thin["train_data"]
    assert study.lineage("mf_pointpillars_pp3") == [*study.lineage("pointpillars_long"), "mf_pointpillars_pp3"]


def test_timepillars_variants_follow_the_protocol(study, tmp_path):
    load_builtins()
    main = resolved(study, "timepillars_conv", tmp_path, seed=1)
    preset = MODELS.validate({"type": "timepillars", **MODELS.preset_config("timepillars", "lite-120m")})
    assert MODELS.validate(main["model"]) == preset  # the shipped weights fit `--preset lite-120m`
    for name in [v.name for v in study.VARIANTS if v.model == "timepillars"]:
        cfg = resolved(study, name, tmp_path, seed=1)
        # every TimePillars starts from the main PointPillars, the main one's second cosine from its first
        # and the third cosine from the second (the one that also trains the backbone's blocks)
        start = {"timepillars_conv": "timepillars_c1", "timepillars_c3": "timepillars_conv",
                 "timepillars_pplong": "pointpillars_long"}.get(name, "pointpillars")
        if name == "timepillars_c3":  # the shipped file of timepillars_conv's weights (its run folder was lost)
            assert cfg["transfer"]["init_from"] == str(get_weights("timepillars-lite-120m-synth-v2").path)
            assert study.SHIPPED["timepillars-lite-120m-synth-v2"][0] == start
        elif name.startswith("timepillars_skip"):  # the shipped PointPillars v3, its head widened for the memory
            assert cfg["transfer"]["init_from"] == str(get_weights("pointpillars-lite-120m-synth-v3").path)
            assert cfg["transfer"]["widen"] == ["dense.head"] and cfg["model"]["head_skip"] is True
            assert cfg["model"]["head"]["in_channels"] == 96 + cfg["model"]["memory"]["hidden_channels"]
        else:
            assert cfg["transfer"]["widen"] == [] and not cfg["model"].get("head_skip")
            assert cfg["transfer"]["init_from"] == str(tmp_path / f"{start}-s1" / "best.safetensors")
        frozen = {"timepillars_c3": ["encoder"], "timepillars_skip_frozen": ["encoder", "dense.backbone"],
                  "timepillars_skip_open": ["encoder"]}.get(
            name, ["encoder", "dense.backbone.blocks"])
        assert cfg["transfer"]["freeze"] == frozen, name
        # trained for streams that do not end (the shipped cycle, k in [0, 10]; the first cosine as it was
        # trained, without cold starts), tested over the paper's 3 scans
        k_min = 1 if name == "timepillars_c1" else 0
        assert (cfg["cycle"]["k_min"], cfg["cycle"]["k_max"], cfg["eval"]["past_scans"]) == (k_min, 10, 2)
    assert resolved(study, "timepillars_conv", tmp_path)["optim"]["lr"] == 0.001
    # the memory trained to write: the keyframe's loss reaches back through 3 scans; the others cut at the warm-up
    assert {n: resolved(study, n, tmp_path)["cycle"]["grad_steps"] for n in
            ("timepillars_skip", "timepillars_skip_bptt", "timepillars_conv")} == {
        "timepillars_skip": 1, "timepillars_skip_bptt": 3, "timepillars_conv": 1}
    assert resolved(study, "timepillars_c3", tmp_path)["optim"]["lr"] == 0.0005
    narrow = resolved(study, "timepillars_skip_m8", tmp_path)["model"]  # the state, its warp and the head's columns
    widths = (narrow["memory"]["hidden_channels"], narrow["motion"]["channels"], narrow["head"]["in_channels"])
    assert widths == (8, 8, 104)
    MODELS.validate(narrow)
    assert study.lineage("timepillars_c3")[-3:] == ["timepillars_c1", "timepillars_conv", "timepillars_c3"]
    motion = {n: resolved(study, n, tmp_path)["model"]["motion"] for n in
              ("abl_conv", "abl_conv_noaux", "abl_conv_nowarp", "abl_conv_nowarp_noaux")}
    assert [(m["aux_head"], m["init_cell_size"]) for m in motion.values()] == [
        (True, 0.8), (False, 0.8), (True, None), (False, None)]
    assert resolved(study, "abl_before_backbone", tmp_path)["model"]["memory_placement"] == "before_backbone"
    assert resolved(study, "abl_interpolation", tmp_path)["model"]["motion"]["type"] == "interpolation"
    preprocessing = resolved(study, "abl_preprocessing", tmp_path)["model"]  # the window is the model's num_scans
    assert preprocessing["num_scans"] == 3 and preprocessing["motion"] == {"type": "preprocessing", "channels": 16}
    ablations = {v.steps for v in study.VARIANTS if v.name.startswith("abl_")}
    assert ablations == {study.ABLATION_STEPS}  # one equal budget inside the ablation group


def test_evaluation_splits_hold_a_sensor_out_and_reach_the_first_world(study, tmp_path):
    from tp_plugin.registries import DATASETS

    load_builtins()
    for name in ("pointpillars", "mf_pointpillars", "timepillars_conv"):
        cfg = resolved(study, name, tmp_path)
        train_data = cfg["train_data"]
        splits = study.split_configs(cfg["val_data"], train_data)
        assert set(splits) == {"test", "heldout_sensor", "v1_world"}
        test, held, v1 = (DATASETS.build(splits[k]) for k in ("test", "heldout_sensor", "v1_world"))
        assert test.settings.split == held.settings.split == v1.settings.split == "test"
        trained = {c.preset for c in DATASETS.build(train_data).settings.sensors}
        assert study.HELDOUT_SENSOR not in trained and len(trained) == 3
        assert {held.sensor_config(held.scene_id(i)).preset for i in range(5)} == {study.HELDOUT_SENSOR}
        assert test.scene_id(3) == held.scene_id(3)  # the same scenes, another sensor
        assert [k.type_name for k in v1.settings.scenes] == ["corridor"] and not v1.settings.sensors
    held_out = {"type": "synthetic", "split": "train", "sensors": [{"preset": study.HELDOUT_SENSOR}]}
    for val, train in ((held_out, None), ({"type": "synthetic", "split": "val"}, held_out)):
        with pytest.raises(SystemExit, match="no sensor is held out"):
            study.split_configs(val, train)


def _result(nds: float, bins: dict) -> dict:
    classes = {c: {"AP": nds, "ATE": 0.1, "ASE": 0.1, "AOE": 0.1} for c in ("Vehicle", "VulnerableVehicle",
                                                                           "Pedestrian")}
    return {"NDS": nds, "mAP": nds, "mATE": 0.1, "mASE": 0.1, "mAOE": 0.1, "classes": classes, "bins": bins,
            "training": {"steps": 10, "elapsed_min": 1.0}}


def test_report_cells_seeds_and_empty_bins(study):
    import study_report

    bins = {"0-50": {"Vehicle": 0.5, "VulnerableVehicle": 0.3, "Pedestrian": None},
            "50-100": {"Vehicle": None, "VulnerableVehicle": None, "Pedestrian": None},
            "100-inf": {"Vehicle": 0.2, "VulnerableVehicle": 0.0, "Pedestrian": 0.1}}
    one, two = _result(0.4, bins), _result(0.5, bins)
    assert study_report.cell([one], ("NDS",)) == "0.400"
    assert study_report.cell([one, two], ("NDS",)) == "0.450 ± 0.100"  # mean ± (max - min) over seeds
    assert study_report.cell([one], ("bins", "50-100", "Vehicle")) == "—"  # no ground truth in the bin
    assert study_report.bin_map([one], "0-50") == [0.4]  # the classes with ground truth only
    assert study_report.bin_map([one], "50-100") == []
    lines = study_report.table4({"pointpillars": [one, two]}, {"pointpillars": "PointPillars"})
    assert lines[-1] == ("| PointPillars (2 seeds) | 0.500 ± 0.000 | — | 0.200 ± 0.000 | 0.300 ± 0.000 | — "
                         "| 0.000 ± 0.000 | — | — | 0.100 ± 0.000 | 0.400 | — | 0.100 |")


def test_out_of_distribution_table(study):
    import study_report

    bins = {b: {c: 0.1 for c in study_report.CLASSES} for b in study_report.BINS}
    one = _result(0.4, bins)
    one["splits"] = {"test": {"mAP": 0.41, "NDS": 0.40}, "heldout_sensor": {"mAP": 0.30, "NDS": 0.31},
                     "v1_world": {"mAP": 0.20, "NDS": 0.22}}
    lines = study_report.table_ood({"pointpillars": [one]}, {"pointpillars": "PointPillars"}, "vlp32c")
    assert "`vlp32c`" in lines[0]
    assert lines[-1] == "| PointPillars | 0.410 | 0.300 | 0.200 | 0.400 | 0.310 | 0.220 |"
    assert study_report.table_ood({"pointpillars": [_result(0.4, bins)]}, {"pointpillars": "PP"}, "x") == []


def test_a_run_that_max_minutes_stopped_short_is_not_trained(study, tmp_path, train_cache):
    """tp train writes last.safetensors also when max_minutes stops it; the study then resumes the run (the
    protocol: a slowed run takes longer, not fewer steps) instead of calibrating and testing it."""
    from tp_plugin.train.trainer import train

    from .conftest import small_config

    short = tmp_path / "short"
    train(small_config("pointpillars", train_cache, steps=4, max_minutes=1e-6), short, progress=False)
    assert (short / "last.safetensors").is_file()
    assert study.training_record(short)["steps"] == 1 and not study.trained(short, 4)
    whole = tmp_path / "whole"
    train(small_config("pointpillars", train_cache, steps=2), whole, progress=False)
    assert study.trained(whole, 2) and not study.trained(whole, 3)
    assert not study.trained(tmp_path / "missing", 1)


def test_a_finished_run_is_read_while_another_process_holds_its_lock(study, tmp_path):
    """Two study processes share a lineage's finished parents: the second one reads a parent's test.json while
    the first holds that run's lock (checking it), instead of stopping; an unfinished run stays exclusive."""
    import fcntl

    variant = study.BY_NAME["pointpillars_base"]
    name = variant.run_name(0)
    (tmp_path / name).mkdir()
    (tmp_path / name / "test.json").write_text(json.dumps({"NDS": 0.5, "mAP": 0.4}))
    with open(tmp_path / f".{name}.lock", "w") as other:  # another open file: flock conflicts as between processes
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert study.run_variant(variant, 0, tmp_path, progress=False) == {"NDS": 0.5, "mAP": 0.4}
        (tmp_path / name / "test.json").unlink()
        with pytest.raises(SystemExit, match="another study process holds"):
            study.run_variant(variant, 0, tmp_path, progress=False)


def test_run_seconds_adds_the_segments_of_old_resumes(study):
    """Runs resumed before tp train carried elapsed_s over restart it at 0; the study sums the segments."""
    rows = [{"step": 1, "elapsed_s": 10.0}, {"step": 2, "elapsed_s": 20.0}, {"step": 3, "elapsed_s": 4.0},
            {"step": 4, "elapsed_s": 9.0}, {"step": 5}]
    assert study.run_seconds(rows) == 29.0
    assert study.run_seconds([{"step": 1, "elapsed_s": 5.0}, {"step": 2, "elapsed_s": 7.5}]) == 7.5  # carried over
    assert study.run_seconds([]) == 0.0


def test_table3_budget_adds_the_variants_a_model_starts_from(study):
    """Table 3's budget cell: the variant's own steps / minutes, then the totals over its lineage."""
    import study_report

    bins = {b: {c: 0.1 for c in study_report.CLASSES} for b in study_report.BINS}
    res = {name: [_result(0.4, bins)] for name in ("pointpillars_base", "pointpillars_c2", "pointpillars")}
    res["pointpillars_base"][0]["training"] = {"steps": 6000, "elapsed_min": 150.5}
    res["pointpillars_c2"][0]["training"] = {"steps": 6000, "elapsed_min": 120.0}
    res["pointpillars"][0]["training"] = {"steps": 4000, "elapsed_min": 100.25}
    def pp_row(*lineage):
        rows = study_report.table3(res, {"pointpillars": "PointPillars"}, {}, *lineage)
        return next(line for line in rows if line.startswith("| PointPillars |"))

    assert pp_row(study.lineage).endswith("| 4000 / 100.25 (16000 / 370.8 with its starts) |")
    assert pp_row().endswith("| 4000 / 100.25 |")
    del res["pointpillars_c2"]  # an unfinished start: no total rather than a short one
    assert pp_row(study.lineage).endswith("| 4000 / 100.25 |")


def test_the_study_records_in_git_stand_in_for_lost_run_folders(study, tmp_path):
    """A tested run's record (test.json, config, calibration, curves) is written beside the package; the report
    reads a run folder first and the record where the folder is gone, as after a machine was lost."""
    import study_archive
    import study_report

    root, archive = tmp_path / "runs" / "study-x", tmp_path / "records"
    bins = {b: {c: 0.1 for c in study_report.CLASSES} for b in study_report.BINS}
    for name, nds in (("pointpillars", 0.4), ("mf_pointpillars", 0.3)):
        run = root / name
        run.mkdir(parents=True)
        (run / "test.json").write_text(json.dumps(_result(nds, bins)))
        (run / "config.json").write_text(json.dumps({"steps": 10}))
        rows = [{"kind": "train", "step": 5, "loss_mean": 2.0}, {"kind": "train", "step": 10, "loss_mean": 1.5},
                {"kind": "eval", "step": 10, "NDS": nds, "mAP": nds - 0.01}]
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        path = study_archive.archive_run(run, root, archive)
        assert path == archive / "study-x" / f"{name}.json"
    record = study_archive.read_record(root, "pointpillars", archive)
    assert record["config"] == {"steps": 10} and "calibration" not in record
    assert record["curves"] == {"train": [[5, 2.0], [10, 1.5]], "eval": [[10, 0.4, 0.39]]}
    # the folder of one run is gone, the other's test.json changed since: the folder wins where it exists
    import shutil

    shutil.rmtree(root / "pointpillars")
    (root / "mf_pointpillars" / "test.json").write_text(json.dumps(_result(0.35, bins)))
    res = study_report.load_results(root, study.VARIANTS, archive)
    assert sorted(res) == ["mf_pointpillars", "pointpillars"]
    assert res["pointpillars"][0]["NDS"] == 0.4 and res["mf_pointpillars"][0]["NDS"] == 0.35
    assert study_archive.archived_runs(root, archive) == ["mf_pointpillars", "pointpillars"]
    assert study_report.load_results(root, study.VARIANTS, tmp_path / "none") == {
        "mf_pointpillars": [_result(0.35, bins)]}
    # a recovered record carries its lineage's totals when the runs it started from are gone too
    res["pointpillars"][0]["lineage_training"] = {"steps": 16000, "elapsed_min": 387.6}
    rows = study_report.table3(res, {"pointpillars": "PointPillars", "mf_pointpillars": "MF"}, {}, study.lineage)
    assert next(r for r in rows if r.startswith("| PointPillars |")).endswith(
        "| 10 / 1 (16000 / 387.6 with its starts) |")


def test_variants_outside_the_paper_tables_get_a_table_of_their_own(study):
    import study_report

    bins = {b: {c: 0.1 for c in study_report.CLASSES} for b in study_report.BINS}
    res = {name: [_result(nds, bins)] for name, nds in (("pointpillars", 0.4), ("pointpillars_neg", 0.45))}
    res["pointpillars_neg"][0]["splits"] = {"heldout_sensor": {"mAP": 0.3}, "v1_world": {"mAP": 0.2}}
    lines = study_report.table_more(res, study.VARIANTS)
    rows = [line for line in lines if line.startswith("| ") and not line.startswith(("| Model", "| ---"))]
    assert rows == [f"| {study.BY_NAME['pointpillars_neg'].label} (`pointpillars_neg`) | 0.450 | 0.450 | 0.100 "
                    "| 0.450 | 0.450 | 0.450 | 0.300 | 0.200 | 10 / 1 |"]


def test_every_study_record_in_git_holds_a_valid_config_and_a_test_result(study):
    """The records that stand in for lost run folders are read by the report: each names a variant of the study,
    its config is a valid training config and its test result has the metrics the tables read."""
    import study_archive

    root = Path(study.__file__).resolve().parents[1] / "runs" / "study-v2"
    names = study_archive.archived_runs(root)
    assert {"pointpillars", "mf_pointpillars", "timepillars_conv"} <= set(names)  # the shipped v2 weights' runs
    for name in names:
        record = study_archive.read_record(root, name)
        assert name.split("-s")[0] in study.BY_NAME, name
        cfg = train_config_dict(validate_train_config(record["config"]))
        assert cfg["model"]["type"] == study.BY_NAME[name.split("-s")[0]].model, name
        test = record["test"]
        assert {"NDS", "mAP", "mAOE", "classes", "bins", "training", "splits"} <= set(test), name
        assert set(test["splits"]) == {"test", "heldout_sensor", "v1_world"}, name
