"""The ship gate: a model the DLA cannot run is refused and nothing is written; staging is atomic."""

from __future__ import annotations

import json
import os

import pytest
import torch
from torch import nn

from constraints import LintError
from constraints.formats import report_to_text
from tp_plugin.export import DestinationError, ManifestError, export, read_manifest
from tp_plugin.export.staging import StagedDir
from tp_plugin.registries import MODELS, load_builtins


def padded_deconv_pointpillars() -> nn.Module:
    """PointPillars tiny whose second upsampling block is a 'same'-padded ConvTranspose (k4 s2 p1)."""
    load_builtins()
    torch.manual_seed(0)
    model = MODELS.build(MODELS.preset_config("pointpillars", "tiny")).eval()
    old = model.dense.backbone.deblocks[1][0]
    model.dense.backbone.deblocks[1][0] = nn.ConvTranspose2d(old.in_channels, old.out_channels, 4, stride=2,
                                                             padding=1, bias=False)
    return model


@pytest.fixture(scope="module")
def bad_model() -> nn.Module:
    return padded_deconv_pointpillars()


def test_bad_variant_is_refused_and_nothing_is_written(bad_model, tmp_path):
    out = tmp_path / "exports" / "bad"
    before = sorted(tmp_path.iterdir())
    with pytest.raises(LintError) as caught:
        export(bad_model, out, preset="tiny")
    report = caught.value.report
    assert report.verdict == "fail" and report.model == "dense.onnx"
    deconv = [f for f in report.errors if f.op_type == "ConvTranspose"]
    assert deconv and any("pad" in (f.limit + f.message).lower() for f in deconv)
    assert "ConvTranspose" in report_to_text(report)
    assert not out.exists() and not out.parent.exists()  # not even the parent it would have created
    assert sorted(tmp_path.iterdir()) == before  # no staging folder left behind


def test_a_refused_export_keeps_an_earlier_export(tmp_path):
    """export() stages in a StagedDir and raises before publish(): the earlier export stays as it was."""
    out = tmp_path / "ship"
    out.mkdir()
    (out / "manifest.json").write_text("{}")  # stands for an earlier export
    with pytest.raises(RuntimeError, match="gate"), StagedDir(out) as stage:
        (stage / "dense.onnx").write_bytes(b"new")
        raise RuntimeError("the gate refused it")
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]
    assert (out / "manifest.json").read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ship"]


def test_refuses_to_overwrite_foreign_folders_before_exporting(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "cat.jpg").write_bytes(b"meow")
    with pytest.raises(DestinationError, match="not empty"):
        export(nn.Identity(), folder)  # refused before anything is exported
    file = tmp_path / "file"
    file.write_text("x")
    with pytest.raises(DestinationError, match="not a directory"):
        export(nn.Identity(), file)
    assert (folder / "cat.jpg").read_bytes() == b"meow" and file.read_text() == "x"


def test_staged_dir_publishes_atomically_and_replaces_an_export(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    with StagedDir(out) as stage:
        assert stage.parent == out.parent and not out.exists()
        (stage / "manifest.json").write_text("1")
        with pytest.raises(RuntimeError):
            raise RuntimeError("export failed")
    # the block ended without publish(): the staging folder and the created parents are gone
    assert not (tmp_path / "a").exists()
    staged = StagedDir(out)
    with staged as stage:
        (stage / "manifest.json").write_text("1")
        staged.publish()
    assert (out / "manifest.json").read_text() == "1"
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o777 & ~umask  # not mkdtemp's private 0o700
    staged = StagedDir(out)
    with staged as stage:
        (stage / "manifest.json").write_text("2")
        staged.publish()
    assert (out / "manifest.json").read_text() == "2"
    assert sorted(p.name for p in out.parent.iterdir()) == ["out"]


def test_manifest_detects_tampered_and_missing_files(exported, tmp_path):
    import shutil

    _, folder = exported("pointpillars")
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    read_manifest(copy)
    data = bytearray((copy / "dense.onnx").read_bytes())
    data[-1] ^= 0xFF
    (copy / "dense.onnx").write_bytes(bytes(data))
    with pytest.raises(ManifestError, match="sha256"):
        read_manifest(copy)
    (copy / "dense.onnx").unlink()
    with pytest.raises(ManifestError, match=r"dense\.onnx is missing"):
        read_manifest(copy)
    (copy / "manifest.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ManifestError, match="not a tp-plugin-export manifest"):
        read_manifest(copy)
    with pytest.raises(ManifestError, match=r"no manifest\.json"):
        read_manifest(tmp_path)
