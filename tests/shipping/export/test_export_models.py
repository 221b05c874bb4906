"""Every registered model exports through the gate, and onnxruntime agrees with torch eager.

One test per built-in model of the registry (tiny presets): the two graphs with their documented
static I/O, opset 18, weights inside the files, no Expand/Tile in dense.onnx, a manifest whose
checksums match the files, and parity on fresh random inputs and on a 10-step synthetic sequence
that carries the hidden state.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np
import onnx
import pytest
import torch

from constraints.formats import report_to_text
from tp_plugin import __version__
from tp_plugin.export import read_manifest
from tp_plugin.export.graphs import example_inputs, is_recurrent
from tp_plugin.export.parity import check_parity, random_checks


def test_export_contract(builtin_model, exported):
    model, folder = exported(builtin_model)
    assert sorted(p.name for p in folder.iterdir()) == ["dense.onnx", "encoder.onnx", "manifest.json"]
    manifest = read_manifest(folder)
    assert manifest["model"] == builtin_model and manifest["preset"] == "tiny"
    assert manifest["config"] == model.config
    assert manifest["opset"] == 18 and manifest["target"] == "orin-dla-trt10"
    assert manifest["package_version"] == __version__
    assert manifest["lint"]["verdict"] == "pass" and manifest["lint"]["counts"]["error"] == 0
    umask = os.umask(0)
    os.umask(umask)
    assert (folder / "manifest.json").stat().st_mode & 0o777 == 0o666 & ~umask
    for name in ("encoder.onnx", "dense.onnx"):
        data = (folder / name).read_bytes()
        assert manifest["files"][name] == {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}

    recurrent = is_recurrent(model)
    grid, c = model.grid, model.encoder.out_channels
    enc = onnx.load(str(folder / "encoder.onnx"), load_external_data=False)
    dense = onnx.load(str(folder / "dense.onnx"), load_external_data=False)
    for graph in (enc, dense):
        assert {(i.domain or "ai.onnx"): i.version for i in graph.opset_import}["ai.onnx"] == 18
        assert all(t.data_location != onnx.TensorProto.EXTERNAL for t in graph.graph.initializer)
        assert sum(t.ByteSize() for t in graph.graph.initializer) > 0  # the weights are in the file
        for value in [*graph.graph.input, *graph.graph.output]:
            assert all(d.HasField("dim_value") for d in value.type.tensor_type.shape.dim), value.name
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim] for v in enc.graph.input}
    assert shapes == {"points": [1, model.n_points, model.point_dims], "mask": [1, model.n_points]}
    assert [v.name for v in enc.graph.output] == ["bev"]
    ins = [v.name for v in dense.graph.input]
    outs = [v.name for v in dense.graph.output]
    assert ins == (["bev", "h_prev", "motion_gates"] if recurrent else ["bev"])  # the tiny presets' conv motion
    if recurrent:  # the gate maps come from the host: the graph keeps only the shifts of h_prev
        mem, spec = model.memory_grid, model.dense.motion.host_gates()
        assert manifest["runtime"]["motion_gates"] == spec.to_json()
        gate_dims = [d.dim_value for d in dense.graph.input[2].type.tensor_type.shape.dim]
        assert gate_dims == [1, spec.channels, mem.nx, mem.ny]
        motion_ops = {n.op_type for n in dense.graph.node for p in n.metadata_props
                      if p.key == "pkg.torch.onnx.name_scopes" and "'dense.motion" in p.value}
        assert motion_ops == {"Conv", "Mul"}  # one-hot shifts, gate repeats, sums: no gate arithmetic (Relu, Add)
    assert outs == (["cls_logits", "box", "h_new"] if recurrent else ["cls_logits", "box"])
    dims = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim] for v in dense.graph.output}
    head = grid.downsampled(2)
    assert dims["cls_logits"] == [1, 4, head.nx, head.ny] and dims["box"] == [1, 8, head.nx, head.ny]
    assert [d.dim_value for d in dense.graph.input[0].type.tensor_type.shape.dim] == [1, c, grid.nx, grid.ny]
    assert not {"Expand", "Tile"} & {n.op_type for n in dense.graph.node}


def test_onnxruntime_matches_torch(builtin_model, exported):
    model, folder = exported(builtin_model)
    report = check_parity(model, folder, steps=10, threads=1)
    assert report.steps >= 10
    cases = {c.case for c in report.checks}
    assert {"random encoder", "random dense"} <= cases and "sequence step 9" in cases
    outputs = {c.output for c in report.checks}
    assert {"bev", "cls_logits", "box"} <= outputs
    if is_recurrent(model):
        assert "h_new" in outputs
    assert report.passed, report_to_text(report)
    assert report.worst.relative <= 1e-4
    # A single-pass model's dense outputs are measured against its float64 run, which torch FP32 itself misses
    # by its rounding; a recurrent model's stay against torch FP32 (its memory computes in float32).
    heads = [c for c in report.checks if c.output in ("cls_logits", "box")]
    if is_recurrent(model):
        assert all(c.rounding is None for c in heads)
    else:
        assert all(c.rounding is not None for c in heads) and max(c.rounding for c in heads) > 0


def test_parity_uses_fresh_inputs_and_can_fail(builtin_model, exported):
    """The random case is not the export's input, and a model that differs from the graphs fails."""
    model, folder = exported(builtin_model)
    (p_export, _), _ = example_inputs(model, seed=0)
    (p_check, _), _ = example_inputs(model, seed=1)
    assert not torch.equal(p_export, p_check)
    changed = {k: v.clone() for k, v in model.state_dict().items()}
    key = next(k for k in changed if k.startswith("dense.") and changed[k].dim() == 4)  # first dense conv
    changed[key] = -changed[key]
    original = {k: v.clone() for k, v in model.state_dict().items()}
    model.load_state_dict(changed)
    try:
        checks = random_checks(model, folder, seed=1, threads=1)
    finally:
        model.load_state_dict(original)
    worst = max(c.relative for c in checks if c.case == "random dense")
    assert worst > 100 * 1e-4 and np.isfinite(worst)


def test_compare_checks_shapes_and_scales():
    from tp_plugin.export.parity import compare

    with pytest.raises(ValueError, match="shape"):
        compare("case", "box", np.zeros((1, 2)), np.zeros((2, 1)))
    assert compare("case", "box", np.ones(3), np.ones(3) * (1 + 1e-6)).relative < 1e-5
    check = compare("case", "box", np.array([10.0, -20.0]), np.array([10.0, -19.99]))
    assert check.scale == 20.0 and check.relative == pytest.approx(0.01 / 20.0)


def test_against_float64_onnxruntime_may_be_as_far_as_twice_torch_fp32():
    """With the exact (float64) reference, an output passes within the tolerance of it or within twice torch
    FP32's own distance from it; an error beyond both fails, as does one beyond the tolerance without it."""
    from tp_plugin.export.parity import ROUNDING_FACTOR, TOLERANCE, compare

    exact = np.array([100.0, -50.0])
    torch32 = exact + np.array([0.008, 0.0])  # torch FP32 misses the exact result by 8e-5 of the scale
    close = compare("case", "cls_logits", torch32, exact + np.array([-0.012, 0.0]), exact)
    assert close.max_abs == pytest.approx(0.012) and close.rounding == pytest.approx(0.008)
    assert close.relative > TOLERANCE and close.passes(TOLERANCE)  # 0.012 <= 2 x 0.008
    assert close.allowed(TOLERANCE) == pytest.approx(ROUNDING_FACTOR * 0.008)
    far = compare("case", "cls_logits", torch32, exact + np.array([0.0, 0.02]), exact)
    assert not far.passes(TOLERANCE)
    # against torch FP32 alone the same close output is 0.02 away: 2e-4 of the scale, a fail
    assert not compare("case", "cls_logits", torch32, exact + np.array([-0.012, 0.0])).passes(TOLERANCE)
    assert not compare("case", "box", exact, exact + np.inf, exact).passes(TOLERANCE)
