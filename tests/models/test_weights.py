"""tp_plugin.models.weights: the .safetensors weights format, the strict loader and the init_from transfer."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from tp_plugin.models.weights import (
    CheckpointError,
    TransferReport,
    load_weights,
    read_weights,
    save_weights,
    transfer_weights,
)
from tp_plugin.registries import MODELS, load_builtins


def build(name: str = "pointpillars", seed: int = 0, **overrides: object) -> torch.nn.Module:
    load_builtins()
    cfg = MODELS.preset_config(name, "tiny")
    for dotted, value in overrides.items():
        *parents, leaf = dotted.split("__")
        node = cfg
        for key in parents:
            node = node[key]
        node[leaf] = value
    torch.manual_seed(seed)
    return MODELS.build(cfg)


def inputs(model: torch.nn.Module, seed: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    n = model.n_points
    xyz = torch.rand(1, n, 3, generator=gen) * torch.tensor([25.6, 25.6, 8.0]) + torch.tensor([0.0, -12.8, -3.0])
    points = torch.cat([xyz, torch.rand(1, n, 1, generator=gen)], dim=-1)
    return points, torch.rand(1, n, generator=gen) < 0.5


def one_line(exc: pytest.ExceptionInfo[BaseException]) -> str:
    text = str(exc.value)
    assert "\n" not in text, text
    return text


def test_round_trip_gives_identical_outputs(tmp_path: Path) -> None:
    model = build(seed=0)
    model.train()
    with torch.no_grad():
        model(*inputs(model))  # BatchNorm running stats and num_batches_tracked move away from their init
    path = save_weights(model, tmp_path / "pp.safetensors", metadata={"run": "r1"})
    assert path == tmp_path / "pp.safetensors" and sorted(p.name for p in tmp_path.iterdir()) == ["pp.safetensors"]
    fresh = build(seed=7)
    loaded = load_weights(fresh, path)
    assert loaded.config == model.config and loaded.metadata == {"run": "r1"}
    want, got = model.state_dict(), fresh.state_dict()
    assert list(got) == list(want) and any(k.endswith("num_batches_tracked") for k in got)
    assert all(torch.equal(got[k], want[k]) and got[k].dtype == want[k].dtype for k in want)
    model.eval(), fresh.eval()
    with torch.no_grad():
        a, b = model(*inputs(model)), fresh(*inputs(fresh))
    assert torch.equal(a.cls_logits, b.cls_logits) and torch.equal(a.box, b.box)


def test_file_is_safetensors_with_canonical_config(tmp_path: Path) -> None:
    from safetensors import safe_open

    model = build()
    wrapped = torch.nn.DataParallel(model)  # wrappers are unwrapped: no "module." prefix
    save_weights(wrapped, tmp_path / "w.safetensors")
    with safe_open(str(tmp_path / "w.safetensors"), framework="pt") as f:
        meta = f.metadata()
        assert set(f.keys()) == set(model.state_dict())
    assert meta["tp_plugin.format_version"] == "1"
    assert meta["tp_plugin.config"] == json.dumps(model.config, sort_keys=True, separators=(",", ":"))
    with pytest.raises(ValueError, match="reserved"):
        save_weights(model, tmp_path / "x.safetensors", metadata={"tp_plugin.config": "{}"})
    assert not (tmp_path / "x.safetensors").exists()


def test_pickle_file_is_refused_with_one_line_message(tmp_path: Path) -> None:
    model = build()
    torch.save(model.state_dict(), tmp_path / "pp.pt")
    with pytest.raises(CheckpointError) as exc:
        load_weights(model, tmp_path / "pp.pt")
    assert one_line(exc) == (f"checkpoint {tmp_path / 'pp.pt'} is not a safetensors file; tp-plugin weights are "
                             ".safetensors written by tp train or save_weights (it looks like a torch.save pickle)")


def test_unreadable_files(tmp_path: Path) -> None:
    cases = {"nope.safetensors": "does not exist", ".": "is a directory", "junk.bin": "not a safetensors file",
             "empty.safetensors": "not a safetensors file", "cut.safetensors": "corrupt or truncated"}
    (tmp_path / "junk.bin").write_bytes(b"not a checkpoint")
    (tmp_path / "empty.safetensors").write_bytes(b"")
    data = save_weights(build(), tmp_path / "full.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    for name, message in cases.items():
        with pytest.raises(CheckpointError) as exc:
            read_weights(tmp_path / name)
        assert message in one_line(exc), name


def test_nan_and_inf_are_refused(tmp_path: Path) -> None:
    model = build()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    state["encoder.linear.weight"][0, 0] = float("nan")
    state["dense.head.cls.bias"][0] = float("inf")
    save_file(state, str(tmp_path / "bad.safetensors"))
    with pytest.raises(CheckpointError) as exc:
        load_weights(model, tmp_path / "bad.safetensors")
    assert "2 tensor(s) hold NaN or inf, e.g. dense.head.cls.bias" in one_line(exc)
    with pytest.raises(CheckpointError, match="NaN or inf"):
        transfer_weights(model, tmp_path / "bad.safetensors")


def test_config_mismatch_names_the_differing_keys(tmp_path: Path) -> None:
    small = build(backbone__layer_nums=[1, 2, 2], n_points=8192)
    save_weights(small, tmp_path / "small.safetensors")
    with pytest.raises(CheckpointError) as exc:
        load_weights(build(), tmp_path / "small.safetensors")
    assert one_line(exc).endswith("model config differs from the checkpoint's (model vs file): "
                                  "backbone.layer_nums [3, 5, 5] vs [1, 2, 2]; n_points 16384 vs 8192")
    same_shapes = build(n_points=8192)  # the weights would fit: the config check alone refuses them
    save_weights(same_shapes, tmp_path / "n.safetensors")
    with pytest.raises(CheckpointError, match=r"n_points 16384 vs 8192$"):
        load_weights(build(), tmp_path / "n.safetensors")
    load_weights(build(), tmp_path / "n.safetensors", expected_config=same_shapes.config)  # told what to expect


def test_names_and_shapes_must_match(tmp_path: Path) -> None:
    model = build()
    state = dict(model.state_dict())
    del state["dense.head.cls.bias"], state["dense.head.loc.bias"]
    state["extra.weight"] = torch.zeros(1)
    save_file(state, str(tmp_path / "partial.safetensors"))  # no config: only names and shapes are checked
    with pytest.raises(CheckpointError) as exc:
        load_weights(model, tmp_path / "partial.safetensors")
    assert one_line(exc).endswith("does not fit the model: 2 missing (dense.head.cls.bias, dense.head.loc.bias); "
                                  "1 unexpected (extra.weight)")
    state = dict(model.state_dict(), **{"encoder.linear.weight": torch.zeros(3)})
    save_file(state, str(tmp_path / "shape.safetensors"))
    with pytest.raises(CheckpointError) as exc:
        load_weights(model, tmp_path / "shape.safetensors")
    assert "1 tensor(s) of the wrong shape, e.g. encoder.linear.weight [3] in the file vs [16, 9, 1]" in one_line(exc)


def test_transfer_from_pointpillars_to_timepillars(tmp_path: Path) -> None:
    pp = build("pointpillars", seed=1)
    save_weights(pp, tmp_path / "pp.safetensors")
    tp = build("timepillars", seed=2)
    with pytest.raises(CheckpointError, match="model config differs"):
        load_weights(tp, tmp_path / "pp.safetensors")
    report = transfer_weights(tp, tmp_path / "pp.safetensors")
    assert isinstance(report, TransferReport)
    prefixes = {k.split(".")[0] if k.startswith("encoder") else ".".join(k.split(".")[:2]) for k in report.transferred}
    assert prefixes == {"encoder", "dense.backbone", "dense.head"}  # the head's biases fit, its convs do not
    assert {k for k in tp.state_dict() if k.startswith(("encoder.", "dense.backbone."))} <= set(report.transferred)
    assert any(k.startswith("dense.memory.") for k in report.missing)
    assert any(k.startswith("dense.motion.") for k in report.missing) and not report.unexpected
    assert [n for n, _, _ in report.shape_mismatch] == [f"dense.head.{h}.weight" for h in ("cls", "loc", "size", "rot")]
    src, dst = pp.state_dict(), tp.state_dict()
    assert all(torch.equal(dst[k], src[k]) for k in report.transferred)
    summary = report.summary()
    assert "\n" not in summary and summary.startswith(f"transferred {len(report.transferred)} (encoder.")
    assert f"missing {len(report.missing)} (dense.memory." in summary and "shape mismatch 4 (dense.head.cls" in summary
    data = report.to_dict()
    assert json.loads(json.dumps(data)) == data
    assert data["shape_mismatch"][0] == {"name": "dense.head.cls.weight", "file_shape": [4, 96, 1, 1],
                                         "model_shape": [4, 16, 1, 1]}
    skipped = transfer_weights(build("timepillars", seed=2), pp.state_dict(), skip=["dense.head", "encoder.norm*"])
    assert not any(k.startswith(("dense.head.", "encoder.norm")) for k in skipped.transferred)
    assert "dense.head.cls.bias" in skipped.skipped and "encoder.norm.weight" in skipped.skipped
