"""tp_plugin.models.pretrained: the index of shipped weights, sha256 checks, fit checks and build_model.

A temporary index folder holds real tiny models' weights; the state dicts saved are the oracle.
The last test checks the index really shipped in the package (or that none is shipped).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from tp_plugin import pretrained_index
from tp_plugin.models.pretrained import (
    PretrainedError,
    build_model,
    check_fits,
    entry_for_file,
    get_weights,
    list_weights,
    read_index,
    write_index,
)
from tp_plugin.models.weights import load_weights, save_weights
from tp_plugin.registries import MODELS, load_builtins

ENTRIES = (("pp-tiny-test-v1", "pointpillars", 0), ("pp-tiny-test-v2", "pointpillars", 1),
           ("tp-tiny-test-v1", "timepillars", 2))
SHIPPED = {"pointpillars-lite-120m-synth-v4": ("pointpillars", "lite-120m"),
           "pointpillars-lite-120m-synth-v3": ("pointpillars", "lite-120m"),
           "pointpillars-lite-120m-synth-v2": ("pointpillars", "lite-120m"),
           "pointpillars-lite-120m-synth-v1": ("pointpillars", "lite-120m"),
           "mf_pointpillars-lite-120m-synth-v2": ("mf_pointpillars", "lite-120m"),
           "mf_pointpillars-lite-120m-synth-v1": ("mf_pointpillars", "lite-120m"),
           "timepillars-lite-120m-skip-synth-v3": ("timepillars", "lite-120m-skip"),
           "timepillars-lite-120m-synth-v2": ("timepillars", "lite-120m"),
           "timepillars-lite-120m-synth-v1": ("timepillars", "lite-120m")}


def entry_fields(name: str) -> dict[str, object]:
    return {"summary": f"{name}: test weights", "command": "tp train --config cfg.json --out runs/x",
            "train_config": {"steps": 1}, "metrics": {"NDS": 0.25, "mAP": 0.125},
            "evaluation": {"split": "test", "frames": 4, "past_scans": 10, "score_floor": 0.05,
                           "command": "tp eval --weights x --data synthetic --split test"}}


def make_index(folder: Path) -> dict[str, dict[str, torch.Tensor]]:
    """Weights of tiny models (seeds 0-2) and their index in `folder`; returns the saved state dicts."""
    load_builtins()
    folder.mkdir(parents=True, exist_ok=True)
    saved, entries = {}, []
    for name, model, seed in ENTRIES:
        torch.manual_seed(seed)
        net = MODELS.build(MODELS.preset_config(model, "tiny"))
        saved[name] = {k: v.detach().clone() for k, v in net.state_dict().items()}
        path = save_weights(net, folder / f"{name}.safetensors")
        entries.append(entry_for_file(name, model, "tiny", path, **entry_fields(name)))
    write_index(folder, entries)
    return saved


@pytest.fixture(scope="module")
def index_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, dict[str, dict[str, torch.Tensor]]]]:
    folder = tmp_path_factory.mktemp("pretrained")
    saved = make_index(folder)
    yield folder, saved


@pytest.fixture
def shipped(index_dir, monkeypatch) -> tuple[Path, dict[str, dict[str, torch.Tensor]]]:
    """DEFAULT_DIR pointed at the temporary index folder."""
    monkeypatch.setattr(pretrained_index, "DEFAULT_DIR", index_dir[0])
    return index_dir


def test_absent_index_means_no_weights(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained_index, "DEFAULT_DIR", tmp_path / "nothing")
    assert list_weights() == [] and list_weights("timepillars") == []
    with pytest.raises(PretrainedError, match="no pretrained weights are shipped"):
        get_weights("timepillars-lite-120m-synth-v1")


def test_list_filters_by_model_and_preset(shipped):
    folder, _ = shipped
    assert [e.name for e in list_weights()] == [name for name, _, _ in ENTRIES]
    assert [e.name for e in list_weights("pointpillars")] == ["pp-tiny-test-v1", "pp-tiny-test-v2"]
    assert [e.name for e in list_weights("timepillars", "tiny")] == ["tp-tiny-test-v1"]
    assert list_weights(preset="lite-120m") == [] and list_weights("mf_pointpillars") == []
    entry = get_weights("pp-tiny-test-v2")
    data = entry.path.read_bytes()
    assert entry.path == folder / "pp-tiny-test-v2.safetensors" and entry.bytes == len(data)
    assert entry.sha256 == hashlib.sha256(data).hexdigest() and entry.verify() == entry.path
    on_disk = json.loads((folder / "index.json").read_text())
    assert on_disk["format"] == 1 and [w["name"] for w in on_disk["weights"]] == [n for n, _, _ in ENTRIES]
    assert read_index(folder)[1].model_dump() == entry.model_dump()


def test_unknown_name_suggests_the_close_match(shipped):
    with pytest.raises(PretrainedError) as info:
        get_weights("pp-tiny-tset-v1")
    msg = str(info.value)
    assert "unknown weights 'pp-tiny-tset-v1' (did you mean 'pp-tiny-test-v1'?)" in msg
    assert msg.endswith("shipped: pp-tiny-test-v1, pp-tiny-test-v2, tp-tiny-test-v1")


@pytest.mark.parametrize("name,model", [(n, m) for n, m, _ in ENTRIES])
def test_build_model_loads_the_saved_tensors(shipped, name, model):
    _, saved = shipped
    net = build_model(model, weights=name)  # preset omitted: the entry's
    assert not net.training and net.config == MODELS.preset_config(model, "tiny")
    state = net.state_dict()
    assert state.keys() == saved[name].keys()
    for key, tensor in saved[name].items():
        assert torch.equal(state[key], tensor), key
    assert build_model(model, "tiny", weights=name).state_dict().keys() == state.keys()


def test_build_model_without_weights_is_the_untrained_preset():
    net = build_model("pointpillars", "tiny")
    assert not net.training and net.config == MODELS.preset_config("pointpillars", "tiny")
    assert build_model("pointpillars").config == MODELS.default_config("pointpillars")


def test_a_changed_file_is_refused_at_load(shipped, tmp_path, monkeypatch):
    copy = tmp_path / "copy"
    shutil.copytree(shipped[0], copy)
    monkeypatch.setattr(pretrained_index, "DEFAULT_DIR", copy)
    path = copy / "pp-tiny-test-v1.safetensors"
    data = bytearray(path.read_bytes())
    data[-4] ^= 0x01  # the low byte of the last value: still a valid, finite safetensors file
    path.write_bytes(bytes(data))
    load_weights(MODELS.build(MODELS.preset_config("pointpillars", "tiny")), path)  # only the sha256 catches it
    with pytest.raises(PretrainedError) as info:
        build_model("pointpillars", "tiny", weights="pp-tiny-test-v1")
    msg = str(info.value)
    assert msg.startswith(f"weights 'pp-tiny-test-v1': {path} has sha256 ") and "\n" not in msg
    assert "the file is corrupt or was changed; refusing to load it" in msg
    (copy / "pp-tiny-test-v2.safetensors").unlink()
    with pytest.raises(PretrainedError, match=r"weights 'pp-tiny-test-v2': file .* is missing"):
        get_weights("pp-tiny-test-v2").build()


def test_unfit_weights_name_the_ones_that_fit(shipped):
    with pytest.raises(PretrainedError) as info:
        check_fits("tp-tiny-test-v1", "pointpillars", "tiny")
    assert str(info.value) == ("weights 'tp-tiny-test-v1' are for timepillars tiny, not pointpillars tiny; "
                               "weights that fit pointpillars tiny: pp-tiny-test-v1, pp-tiny-test-v2")
    with pytest.raises(PretrainedError) as info:
        build_model("mf_pointpillars", weights="pp-tiny-test-v1")
    assert str(info.value) == ("weights 'pp-tiny-test-v1' are for pointpillars tiny, not mf_pointpillars; "
                               "none are shipped for mf_pointpillars")
    with pytest.raises(PretrainedError, match="lite-120m; none are shipped for pointpillars lite-120m"):
        check_fits("pp-tiny-test-v1", "pointpillars", "lite-120m")
    assert check_fits("pp-tiny-test-v2", "pointpillars").name == "pp-tiny-test-v2"


def _mutate(index: dict, how: str) -> str:
    """Break a valid index in one way; returns a fragment the error must contain."""
    first = index["weights"][0]
    if how == "format":
        index["format"] = 2
        return "format: format 2 is not supported (this tp-plugin reads 1)"
    if how == "sha256":
        first["sha256"] = "XYZ"
        return "weights[0] ('pp-tiny-test-v1'): sha256: String should match pattern"
    if how == "metrics":
        del index["weights"][1]["metrics"]["NDS"]
        return "weights[1] ('pp-tiny-test-v2'): metrics: needs 'NDS' as a finite number"
    if how == "extra":
        first["presett"] = "tiny"
        return "unknown key 'presett' (did you mean 'preset'?)"
    if how == "twice":
        index["weights"][1]["name"] = first["name"]
        return "names listed twice: pp-tiny-test-v1"
    if how == "path":
        first["file"] = "../elsewhere.safetensors"
        return "file: must be a .safetensors file name inside the index's folder"
    first.pop("evaluation")
    return "evaluation: Field required"


@pytest.mark.parametrize("how", ["format", "sha256", "metrics", "extra", "twice", "path", "missing"])
def test_an_invalid_index_is_one_clear_error(shipped, tmp_path, how):
    index = json.loads((shipped[0] / "index.json").read_text())
    fragment = _mutate(index, how)
    (tmp_path / "index.json").write_text(json.dumps(index))
    with pytest.raises(PretrainedError) as info:
        list_weights(directory=tmp_path)
    msg = str(info.value)
    assert msg.startswith(f"{tmp_path / 'index.json'}: invalid pretrained-weights index: ") and "\n" not in msg
    assert fragment in msg


def test_unreadable_index_names_the_file(tmp_path):
    (tmp_path / "index.json").write_text('{"format": 1, "weights": [')
    with pytest.raises(PretrainedError, match=r"index\.json: pretrained-weights index cannot be read"):
        list_weights(directory=tmp_path)
    (tmp_path / "index.json").write_text("[]")
    with pytest.raises(PretrainedError, match="must be a JSON object"):
        list_weights(directory=tmp_path)


def test_write_index_checks_the_files(shipped, tmp_path):
    entries = read_index(shipped[0])
    with pytest.raises(PretrainedError, match=r"pp-tiny-test-v1.*is missing"):
        write_index(tmp_path, entries)
    assert not (tmp_path / "index.json").exists()
    with pytest.raises(PretrainedError, match="names listed twice"):
        write_index(shipped[0], [entries[0], entries[0]])
    with pytest.raises(PretrainedError, match="weights 'x': metrics: needs 'mAP'"):
        entry_for_file("x", "pointpillars", "tiny", entries[0].path, **{**entry_fields("x"), "metrics": {"NDS": 1}})


def test_the_shipped_index():
    """Every shipped entry: its file exists, is <= 10 MB, matches its sha256 and loads into its model."""
    index = pretrained_index.DEFAULT_DIR / "index.json"
    assert index.is_file(), f"{index} is not shipped"
    entries = {e.name: e for e in list_weights()}
    assert set(entries) == set(SHIPPED), sorted(entries)
    for name, entry in entries.items():
        assert (entry.model, entry.preset) == SHIPPED[name], name
        assert entry.path.parent == index.parent and entry.path.is_file(), name
        assert entry.bytes == entry.path.stat().st_size <= 10 * 1024 * 1024, name
        assert entry.sha256 == hashlib.sha256(entry.path.read_bytes()).hexdigest(), name
        assert entry.evaluation["split"] == "test" and 0.0 <= entry.metrics["NDS"] <= 1.0, name
        net = entry.build()
        assert net.config == MODELS.preset_config(entry.model, entry.preset) and not net.training


def test_the_v1_weights_name_the_world_they_were_trained_on():
    """The v1 weights came from the first world; their recorded data configs must build it (the `v1` preset's
    scenes, sensor and returns), not the default world that came after them."""
    from tp_plugin.registries import DATASETS

    v1 = DATASETS.preset_config("synthetic", "v1")
    shipped_v1 = [e for e in list_weights() if e.name.endswith("-synth-v1")]
    assert len(shipped_v1) == 3
    for entry in shipped_v1:
        for key in ("train_data", "val_data"):
            built = DATASETS.build(entry.train_config[key]).config
            assert {k: built[k] for k in ("scenes", "sensors", "lidar", "road_users")} == \
                {k: v1[k] for k in ("scenes", "sensors", "lidar", "road_users")}, (entry.name, key)


def test_the_second_world_weights_name_it_less_the_held_out_sensor():
    """The v2, v3 and v4 weights trained on the default (second) world with one sensor preset left out, the one the
    study tests them on as the `heldout_sensor` split (benchmarks/study.py, docs/study.md)."""
    from tp_plugin.registries import DATASETS

    default = DATASETS.build(DATASETS.default_config("synthetic")).config
    second_world = [e for e in list_weights() if e.name.endswith(("-synth-v2", "-synth-v3", "-synth-v4"))]
    assert second_world and {e.name for e in second_world} <= set(SHIPPED)
    for entry in second_world:
        # v3 and later train on another mix of the same world (more clutter and empty scenes) and are validated and
        # tested on the default one: its val_data names the world, as for v2, whose val and train worlds are the same
        built = DATASETS.build(entry.train_config["val_data"]).config
        trained = DATASETS.build(entry.train_config["train_data"]).config
        assert [k["type"] for k in trained["scenes"]] == [k["type"] for k in built["scenes"]], entry.name
        assert trained["sensors"] == built["sensors"] and trained["lidar"] == built["lidar"], entry.name
        assert {k: built[k] for k in ("scenes", "lidar", "road_users")} == \
            {k: default[k] for k in ("scenes", "lidar", "road_users")}, entry.name
        presets = {s["preset"] for s in built["sensors"]}
        held_out = {s["preset"] for s in default["sensors"]} - presets
        assert presets < {s["preset"] for s in default["sensors"]} and len(held_out) == 1, entry.name
