"""manifest.json as one pydantic model: written by the export, read with validation, sealed by its checksum."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from tp_plugin.data.types import BevGrid
from tp_plugin.export.manifest import (
    FORMAT_VERSION,
    ExportManifest,
    ManifestError,
    RuntimeSpec,
    canonical_sha256,
    load_manifest,
    read_manifest,
)

Tamper = Callable[[dict[str, Any]], None]

DOCUMENTED_KEYS = {"format", "format_version", "model", "preset", "config", "checkpoint", "weights", "untrained",
                   "init_seed", "opset", "target", "allow_gpu_fallback", "lint", "encoder_lint", "files", "graphs",
                   "runtime", "package_version", "versions", "created", "parity", "checksum"}
INT8_KEYS = {"precision", "calibration"}
"""Written by INT8 exports only (tests/shipping/export/test_int8_export.py)."""


def copy_export(exported: Callable[[str], Any], tmp_path: Path, name: str = "timepillars") -> Path:
    _, folder = exported(name)
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    return copy


def rewrite(folder: Path, tamper: Tamper, resign: bool) -> None:
    """Edit FOLDER/manifest.json; `resign` recomputes the checksum (a buggy writer, not a hand edit)."""
    path = folder / "manifest.json"
    data = json.loads(path.read_text())
    tamper(data)
    if resign and "checksum" in data:
        data["checksum"] = canonical_sha256(data)
    path.write_text(json.dumps(data, indent=2))


def runtime(**changes: Any) -> Tamper:
    return lambda m: m["runtime"].update(changes)


def grid(**changes: Any) -> Tamper:
    return lambda m: m["runtime"]["grid"].update(changes)


def drop(*keys: str) -> Tamper:
    def tamper(m: dict[str, Any]) -> None:
        node = m
        for key in keys[:-1]:
            node = node[key]
        del node[keys[-1]]
    return tamper


def v1(m: dict[str, Any]) -> None:
    """What a folder exported before the checksum looks like."""
    m["format_version"] = 1
    del m["checksum"]


def v2(m: dict[str, Any]) -> None:
    """What a TimePillars folder exported before the host gates looks like (dense.onnx took ego_map)."""
    m["format_version"] = 2
    del m["runtime"]["motion_gates"]
    inputs = m["graphs"]["dense.onnx"]["inputs"]
    inputs[2] = {**inputs[2], "name": "ego_map", "shape": [*inputs[2]["shape"][:1], 8, *inputs[2]["shape"][2:]]}


def gates(**values: Any) -> Tamper:
    return lambda m: m["runtime"]["motion_gates"].update(values)


# --- the written file ------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["pointpillars", "timepillars"])
def test_manifest_round_trips(name, exported, tmp_path):
    model, folder = exported(name)
    on_disk = json.loads((folder / "manifest.json").read_text())
    assert set(on_disk) == DOCUMENTED_KEYS and on_disk["format_version"] == FORMAT_VERSION == 3
    assert on_disk["checksum"] == canonical_sha256(on_disk)
    manifest = load_manifest(folder)
    assert isinstance(manifest, ExportManifest) and manifest.to_json() == on_disk == read_manifest(folder)
    assert manifest.checksum == on_disk["checksum"]
    assert ExportManifest.from_json(manifest.to_json()) == manifest
    again = tmp_path / "again"
    again.mkdir()
    manifest.write(again)
    assert json.loads((again / "manifest.json").read_text()) == on_disk  # written then read: the same model
    assert manifest.runtime.grid == model.grid and manifest.runtime.head_grid == model.head_grid
    spec = on_disk["runtime"]
    if name == "pointpillars":  # keys of a stateful model are not written for a single-pass one
        assert manifest.runtime.memory_grid is None
        assert not {"state_shape", "memory_grid", "window", "motion_gates"} & set(spec)
    else:
        assert manifest.runtime.memory_grid == model.memory_grid and spec["state"] == "hidden"
        assert spec["state_shape"] == list(model.zero_state(1).shape) and "window" not in spec
        assert manifest.runtime.motion_gates == model.dense.motion.host_gates()  # the conv motion's record


def test_every_written_key_is_documented():
    """docs/export.md's manifest table names exactly the keys the export writes."""
    import re

    doc = (Path(__file__).parents[3] / "docs" / "export.md").read_text()
    table = doc.split("### manifest.json", 1)[1].split("| key | content |", 1)[1].split("\n\n", 1)[0]
    documented = {key for row in table.splitlines()[2:] for key in re.findall(r"`([a-z_]+)`", row.split("|")[1])}
    assert documented == DOCUMENTED_KEYS | INT8_KEYS == set(ExportManifest.model_fields) | {"checksum"}


def test_streaming_detector_takes_its_grids_from_the_model(exported):
    from tp_plugin.runtime import StreamingDetector
    from tp_plugin.runtime.sources import synthetic_sequence

    model, folder = exported("timepillars")
    detector = StreamingDetector(folder, threads=1)
    manifest = load_manifest(folder)
    assert detector.manifest == manifest and detector.spec == manifest.runtime
    assert detector.grid == manifest.runtime.grid == model.grid
    assert detector.head_grid == manifest.runtime.head_grid and detector.memory_grid == manifest.runtime.memory_grid
    assert isinstance(detector.grid, BevGrid)
    scans = synthetic_sequence(2, seed=3, grid=detector.grid).scans
    for scan in scans:
        detector.step(scan)
    assert detector.last is not None and detector.last.index == 1 and not detector.last.reset


# --- refused manifests -----------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("tamper", "resign", "message"),
    [
        (lambda m: m.update(extra=1), True, "extra: unknown key"),
        (runtime(stride=2), True, "runtime.stride: unknown key"),
        (grid(z=1.0), True, "runtime.grid: grid has unknown key 'z'"),
        (drop("runtime", "n_points"), True, "runtime.n_points: missing key"),
        (drop("files", "dense.onnx", "sha256"), True, "files.dense.onnx.sha256: missing key"),
        (drop("checksum"), False, "checksum: missing key"),
        (runtime(n_points="16384"), True, "runtime.n_points: Input should be a valid integer"),
        (runtime(n_points=0), True, "runtime.n_points: Input should be greater than 0"),
        (runtime(time_lag=0), True, "runtime.time_lag: Input should be a valid boolean"),
        (runtime(state="stateful"), True, "runtime.state: Input should be 'none', 'hidden' or 'window'"),
        (runtime(state="none"), True, "runtime: recurrent True does not fit state 'none'"),
        (grid(cell_size="0.2"), True, "runtime.grid: cell_size must hold finite numbers, got '0.2'"),
        (grid(cell_size=-1.0), True, "runtime.grid: cell_size must be > 0"),
        (grid(x_range=[10.0, 0.0]), True, "runtime.grid: x_range must have low < high"),
        (lambda m: m.update(untrained=True), True, "untrained True needs init_seed exactly when true"),
        (drop("graphs", "dense.onnx"), True, "graphs must list exactly encoder.onnx, dense.onnx"),
        (runtime(n_points=1024), False, "the manifest was edited after export"),
        (grid(cell_size=0.4), False, "the manifest was edited after export"),
        (lambda m: m.update(weights="timepillars-lite-120m-synth-v1"), False, "the manifest was edited after export"),
        (lambda m: m["lint"].update(verdict="fail"), False, "the manifest was edited after export"),
        (lambda m: m.update(format="onnx"), False, "not a tp-plugin-export manifest"),
        (lambda m: m.update(format_version=4), True, "format_version 4 is not supported (this tp-plugin reads 3)"),
        (v1, False, "format_version 1 (exported before manifests carried a checksum) is no longer read; "
                    "export the model again with `tp export`"),
        (v2, True, "format_version 2 (exported before TimePillars' motion gates moved to the host) is no longer "
                   "read; export the model again with `tp export`"),
        (gates(displacement_x=[0.0]), True, "runtime.motion_gates: displacement_x has 1 weights, "
                                            "the features are 39"),
        (gates(stages=[[1, 3], [4, 1]]), True, "the last with step 1"),
        (gates(box_ramp=0.0), True, "runtime.motion_gates.box_ramp: Input should be greater than 0"),
    ],
)
def test_a_wrong_manifest_is_refused_in_one_line(tamper, resign, message, exported, tmp_path):
    folder = copy_export(exported, tmp_path)
    rewrite(folder, tamper, resign)
    with pytest.raises(ManifestError) as caught:
        load_manifest(folder, verify=False)
    text = str(caught.value)
    assert text.startswith(f"{folder / 'manifest.json'}: ") and message in text and "\n" not in text, text


def test_only_formatting_may_change(exported, tmp_path):
    """The checksum is over canonical JSON: re-indenting or reordering the keys is no edit."""
    folder = copy_export(exported, tmp_path)
    data = json.loads((folder / "manifest.json").read_text())
    (folder / "manifest.json").write_text(json.dumps(dict(reversed(data.items())), separators=(",", ":")))
    assert load_manifest(folder) == load_manifest(exported("timepillars")[1])


def test_an_edited_grid_with_a_valid_checksum_is_still_refused_by_the_detector(exported, tmp_path):
    """A grid that passes the schema but does not fit the graphs (a buggy writer) is refused at load."""
    from tp_plugin.runtime import StreamingDetector

    folder = copy_export(exported, tmp_path)
    rewrite(folder, grid(cell_size=0.4), resign=True)
    assert load_manifest(folder).runtime.grid.cell_size == 0.4
    with pytest.raises(ManifestError, match=r"bev is \(128, 128\) cells, the runtime grid gives \(64, 64\)") as caught:
        StreamingDetector(folder, threads=1)
    assert str(folder) in str(caught.value) and "\n" not in str(caught.value)


def test_tp_run_refuses_an_edited_manifest_and_a_v1_folder(exported, tmp_path, capsys):
    from tp_plugin.cli.main import main

    folder = copy_export(exported, tmp_path)
    rewrite(folder, runtime(n_points=1024), resign=False)
    assert main(["run", str(folder), "--data", "synthetic", "--frames", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tp run: error:") and len(err.splitlines()) == 1 and "edited after export" in err
    shutil.rmtree(folder)
    folder = copy_export(exported, tmp_path)
    rewrite(folder, v1, resign=False)
    assert main(["run", str(folder), "--data", "synthetic", "--frames", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "format_version 1" in err and "export the model again" in err


def test_the_weights_cache_exports_a_v1_folder_again(exported, tmp_path):
    """`tp run --weights` reuses a cached export only while it loads: a v1 or edited folder is made again."""
    from tp_plugin.cli.weights_cmd import _reusable

    entry = SimpleNamespace(sha256=None)  # the fixture export loaded no checkpoint
    folder = copy_export(exported, tmp_path)
    assert _reusable(folder, entry)
    rewrite(folder, v1, resign=False)
    assert not _reusable(folder, entry)


# --- the model without an export -----------------------------------------------------------------

def test_runtime_spec_window_mode_and_its_state_keys():
    g = BevGrid((0.0, 25.6), (-12.8, 12.8), (-3.0, 5.0), 0.2)
    base = {"grid": g, "head_grid": g.downsampled(2), "n_points": 16, "point_dims": 4, "input_scans": 1,
            "time_lag": False, "recurrent": True, "state": "window", "state_shape": [1, 16, 64, 64],
            "memory_grid": g.downsampled(2), "window": 3}
    spec = RuntimeSpec(**base)
    assert RuntimeSpec.model_validate(json.loads(json.dumps(spec.model_dump(mode="json")))) == spec
    assert spec.model_dump(mode="json")["grid"] == g.to_json()
    with pytest.raises(ValueError, match="window is given exactly for state 'window'"):
        RuntimeSpec(**{**base, "window": None})
    with pytest.raises(ValueError, match="needs state_shape and memory_grid"):
        RuntimeSpec(**{**base, "memory_grid": None})


def test_bev_grid_json_pair():
    g = BevGrid((0.0, 120.0), (-40.0, 40.0), (-3.0, 5.0), 0.2)
    assert g.to_json() == {"x_range": [0.0, 120.0], "y_range": [-40.0, 40.0], "z_range": [-3.0, 5.0],
                           "cell_size": 0.2}
    assert BevGrid.from_json(json.loads(json.dumps(g.to_json()))) == g
    assert BevGrid.from_json({"x_range": [0, 120], "y_range": [-40, 40], "z_range": [-3, 5], "cell_size": 1}).nx == 120
    good = g.to_json()
    for bad, message in [
        ([1, 2], "a grid is an object with x_range, y_range, z_range, cell_size, got list"),
        ({**good, "cells": 3}, "grid has unknown key 'cells'"),
        ({k: v for k, v in good.items() if k != "z_range"}, "grid misses key 'z_range'"),
        ({**good, "x_range": [0.0]}, "x_range must be [low, high], got [0.0]"),
        ({**good, "y_range": [0.0, True]}, "y_range must hold finite numbers, got True"),
        ({**good, "z_range": [0.0, float("nan")]}, "z_range must hold finite numbers, got nan"),
        ({**good, "cell_size": 0}, "cell_size must be > 0, got 0"),
        ({**good, "cell_size": 500.0}, "cell_size 500 is larger than the grid's extent"),
    ]:
        with pytest.raises(ValueError) as caught:
            BevGrid.from_json(bad)
        assert str(caught.value) == message
    assert np.isclose(BevGrid.from_json(good).cell_size, 0.2)
