"""`tp-lint MODEL --fix -o FIXED.onnx` / `constraints.fix`: every rewrite unit on a hand-built graph (opsets
17 and 18), checked against onnxruntime (original vs fixed outputs on inputs the tests draw themselves)
and against the linter (the node's error is gone); the refusals; the parity gate that writes nothing;
the CLI; torch exports of a ResNet-like and a MobileNet-V2-like net that reach 100% DLA."""

from __future__ import annotations

import contextlib
import io
import json
import os
import warnings
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch  # a project dependency; the linter itself (constraints/) never imports it
from onnx import helper

import constraints.rewrites as rewrites_module
from constraints import FixError, ModelInputError, fix, lint
from constraints.cli import main
from constraints.fix_report import render_fix
from constraints.rewrites import REWRITES, RewriteUnit, pool_factors


def _outputs(model: Any, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, feeds)


def _feeds(model: Any, seed: int = 11, spread: float = 6.0) -> dict[str, np.ndarray]:
    """Inputs drawn here (not the fixer's): uniform in [-spread, spread], so every clip saturates."""
    rng = np.random.default_rng(seed)
    weights = {t.name for t in model.graph.initializer}
    return {vi.name: rng.uniform(-spread, spread, [d.dim_value for d in vi.type.tensor_type.shape.dim])
            .astype(np.float32) for vi in model.graph.input if vi.name not in weights}


def _ops(model: Any) -> list[str]:
    return [n.op_type for n in model.graph.node]


def fixed(model: Any, tmp_path: Any, name: str = "m", **kw: Any) -> tuple[Any, Any]:
    """fix() the model through files; check that it was written, keeps its inputs and outputs (names,
    types, shapes) and computes what the original computes (onnxruntime, the tests' own inputs)."""
    source, target = tmp_path / f"{name}.onnx", tmp_path / f"{name}.dla.onnx"
    onnx.save(model, source)
    result = fix(str(source), str(target), **kw)
    assert result.written and result.output == str(target) and not result.failure, result.failure
    out = onnx.load(str(target))
    onnx.checker.check_model(out, full_check=True)
    if "input_shapes" not in kw:
        assert [vi.SerializeToString() for vi in out.graph.input] == [vi.SerializeToString()
                                                                    for vi in model.graph.input]
    assert [vi.SerializeToString() for vi in out.graph.output] == [vi.SerializeToString()
                                                                 for vi in model.graph.output]
    feeds = _feeds(out)
    for want, got in zip(_outputs(model, feeds), _outputs(out, feeds), strict=True):
        assert want.shape == got.shape
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * max(1.0, float(np.abs(want).max())))
    assert result.parity is not None and result.parity.ok
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]  # written atomically
    return result, out


@pytest.mark.parametrize(("size", "kernels"), [(1, ()), (7, (7,)), (14, (7, 2)), (16, (8, 2)), (64, (8, 8)),
                                               (96, (8, 6, 2)), (11, None), (22, None)])
def test_pool_factors(size, kernels):
    assert pool_factors(size) == kernels


@pytest.mark.parametrize("opset", [17, 18])
def test_global_pools_become_pool_chains(builder, tmp_path, opset):
    b = builder(opset=opset)
    x = b.input("x", [1, 8, 14, 7])
    y = b.node("Relu", [x], "y", name="relu")
    b.node("GlobalAveragePool", [y], "avg", name="gap")
    b.node("GlobalMaxPool", [b.node("Relu", [b.input("z", [1, 4, 16, 16])], "z1", name="relu_z")], "max", name="gmp")
    model = b.output("avg", "max").build()
    assert {"OPS001"} <= {f.rule for f in lint(model).errors if f.node == "gap"}
    result, out = fixed(model, tmp_path)
    became = {r.node: r.became for r in result.rewrites}
    assert became == {"gap": "AveragePool 7x7 + AveragePool 2x1", "gmp": "MaxPool 8x8 + MaxPool 2x2"}
    pools = [n for n in out.graph.node if n.op_type.endswith("Pool")]
    assert [list(n.attribute[0].ints) for n in pools] == [[7, 7], [2, 1], [8, 8], [2, 2]]
    assert all(helper.get_attribute_value(a) == helper.get_attribute_value(n.attribute[0]) for n in pools
               for a in n.attribute if a.name == "strides")  # stride = kernel
    assert result.after is not None and result.after.passed and not result.after.findings
    assert result.verdict_before == "fail" and result.verdict_after == "pass" and result.dla_share_after == 1.0


def test_a_map_that_does_not_factor_is_left_as_is(builder, tmp_path, capsys):
    b = builder(opset=17)
    b.node("GlobalAveragePool", [b.node("Relu", [b.input("x", [1, 8, 11, 11])], "y", name="relu")], "avg",
           name="gap")
    model = b.output("avg").build()
    result, out = fixed(model, tmp_path)
    assert not result.rewrites and [(r.node, r.reason) for r in result.refusals] == [
        ("gap", "11 does not factor into kernels <= 8")]
    assert "GlobalAveragePool" in _ops(out) and result.exit_code() == 1  # written, still fails the lint
    assert "left as is: gap [GlobalAveragePool]: 11 does not factor into kernels <= 8" in render_fix(result)


@pytest.mark.parametrize("opset", [17, 18])
def test_spatial_reduce_mean_and_max(builder, tmp_path, opset):
    b = builder(opset=opset)
    x = b.node("Relu", [b.input("x", [1, 6, 16, 14])], "x1", name="relu")

    def reduce(op: str, axes: list[int], out: str, keepdims: int = 1) -> None:
        if opset >= 18:
            b.node(op, [x, b.init(f"{out}_axes", axes, np.int64)], out, name=out, keepdims=keepdims)
        else:
            b.node(op, [x], out, name=out, axes=axes, keepdims=keepdims)

    reduce("ReduceMean", [2, 3], "mean")
    reduce("ReduceMax", [-2, -1], "max")
    reduce("ReduceMean", [2, 3], "flat", keepdims=0)
    reduce("ReduceMean", [3], "rows")
    reduce("ReduceMean", [1], "channels")
    model = b.output("mean", "max", "flat", "rows", "channels").build()
    result, out = fixed(model, tmp_path)
    became = {r.node: r.became for r in result.rewrites}
    assert became == {"mean": "AveragePool 8x7 + AveragePool 2x2", "max": "MaxPool 8x7 + MaxPool 2x2",
                      "flat": "AveragePool 8x7 + AveragePool 2x2 + Reshape to 1x6", "rows": "AveragePool 1x7 + "
                      "AveragePool 1x2"}
    assert [(r.node, r.reason) for r in result.refusals] == [
        ("channels", "it reduces axes [1] of 1x6x16x14; only the spatial axes (H, W) = [2, 3] become pooling")]
    after = result.after
    assert after is not None and {f.node for f in after.errors} == {"channels"}
    assert _ops(out).count("ReduceMean") == 1


def test_flatten_squeeze_unsqueeze_become_one_reshape(builder, tmp_path):
    b = builder(opset=18)
    x = b.node("Relu", [b.input("x", [1, 8, 1, 1])], "x1", name="relu")
    s = b.node("Squeeze", [x, b.init("sq_axes", [2, 3], np.int64)], "s", name="squeeze")
    u = b.node("Unsqueeze", [s, b.init("un_axes", [2, 3], np.int64)], "u", name="unsqueeze")
    b.node("Flatten", [u], "flat", name="flatten", axis=1)
    model = b.output("flat").build()
    before = lint(model)
    assert {f.node for f in before.errors} == {"squeeze", "unsqueeze", "flatten"}
    result, out = fixed(model, tmp_path)
    assert [r.became for r in result.rewrites] == ["Reshape to 1x8", "Reshape to 1x8x1x1", "Reshape to 1x8"]
    assert _ops(out) == ["Relu", "Reshape"] and result.cleanup.merged_reshapes == 2
    assert result.after is not None and result.after.passed and not result.after.errors
    assert {f.rule for f in result.after.warnings} == {"LIM108"}  # a 2-D output is a soft Shuffle warning


def _gemm_model(builder: Any, opset: int, **given: Any) -> Any:
    attrs, rng = dict(given), np.random.default_rng(3)
    b = builder(opset=opset)
    x = b.node("Relu", [b.input("x", [2, 12])], "x1", name="relu")
    shape = (5, 12) if attrs.get("transB") else (12, 5)
    bias = b.init("c", rng.standard_normal(attrs.pop("bias_shape", (5,))))
    b.node("Gemm", [x, b.init("w", rng.standard_normal(shape)), bias], "y", name="fc", **attrs)
    b.node("MatMul", [x, b.init("m", rng.standard_normal((12, 3)))], "z", name="mm")
    return b.output("y", "z").build()


@pytest.mark.parametrize(("opset", "attrs"), [(17, {"transB": 1, "alpha": 0.5, "beta": 2.0}),
                                              (18, {"bias_shape": (1, 5)})])
def test_gemm_and_matmul_with_constant_weights_become_1x1_convs(builder, tmp_path, opset, attrs):
    result, out = fixed(_gemm_model(builder, opset, **attrs), tmp_path)
    assert {r.node: r.became for r in result.rewrites} == {
        "fc": "Reshape to 2x12x1x1 + Conv 1x1 (12 -> 5 channels) + Reshape to 2x5",
        "mm": "Reshape to 2x12x1x1 + Conv 1x1 (12 -> 3 channels) + Reshape to 2x3"}
    assert _ops(out).count("Conv") == 2 and "Gemm" not in _ops(out) and "MatMul" not in _ops(out)
    conv = next(n for n in out.graph.node if n.op_type == "Conv" and n.name.startswith("fc/"))
    weight = next(t for t in out.graph.initializer if t.name == conv.input[1])
    assert list(weight.dims) == [5, 12, 1, 1] and len(conv.input) == 3


def test_a_view_before_the_gemm_merges_and_its_shape_arithmetic_goes(builder, tmp_path):
    """TorchScript's `x.view(x.size(0), -1)`: Shape -> Gather -> Unsqueeze -> Concat -> Reshape. The Unsqueeze
    computes a build-time constant (no layer: not rewritten); the Reshape merges with the Gemm's, the pair is
    a Reshape to its own shape, and the shape arithmetic is dead."""
    b = builder(opset=17)
    x = b.node("Relu", [b.input("x", [1, 8, 1, 1])], "x1", name="relu")
    n = b.node("Gather", [b.node("Shape", [x], "shape", name="shape"), b.init("zero", 0, np.int64)], "n",
               name="gather", axis=0)
    dims = b.node("Concat", [b.node("Unsqueeze", [n, b.init("ax", [0], np.int64)], "n1", name="unsqueeze"),
                             b.init("rest", [-1], np.int64)], "dims", name="concat", axis=0)
    flat = b.node("Reshape", [x, dims], "flat", name="view")
    b.node("Gemm", [flat, b.init("w", np.linspace(-1, 1, 24).reshape(3, 8)), b.init("c", [0.1, 0.2, 0.3])], "y",
           name="fc", transB=1)
    result, out = fixed(b.output("y").build(), tmp_path)
    assert [r.node for r in result.rewrites] == ["fc"] and not result.refusals
    assert _ops(out) == ["Relu", "Conv", "Reshape"]
    assert (result.cleanup.merged_reshapes, result.cleanup.removed_reshapes) == (1, 1)
    assert result.after is not None and not result.after.errors


def test_gemm_refusals_name_the_run_time_operand(builder, tmp_path):
    b = builder(opset=17)
    x = b.node("Relu", [b.input("x", [1, 12])], "x1", name="relu")
    w = b.node("Relu", [b.input("w", [12, 4])], "w1", name="relu_w")
    b.node("MatMul", [x, w], "y", name="qk")
    b.node("Gemm", [x, b.weight("w2", (12, 4)), b.input("bias", [4])], "z", name="fc_bias")
    b.node("MatMul", [b.node("Relu", [b.input("t", [1, 3, 12])], "t1", name="relu_t"), b.weight("w3", (12, 4))],
           "v", name="mm3d")
    model = b.output("y", "z", "v").build()
    result, _ = fixed(model, tmp_path)
    assert not result.rewrites
    assert {r.node: r.reason for r in result.refusals} == {
        "qk": "B 'w1' is computed at run time, not a constant: a product of two activations has no DLA form",
        "fc_bias": "its bias C 'bias' is computed at run time",
        "mm3d": "its input 't1' is 3-D 1x3x12; only an (N, C) input becomes a 1x1 Conv"}
    assert result.after is not None and "LIM111" in {f.rule for f in result.after.errors if f.node == "qk"}


@pytest.mark.parametrize("opset", [17, 18])
def test_hard_sigmoid_and_hard_swish_become_mul_add_clip(builder, tmp_path, opset):
    b = builder(opset=opset)
    x = b.node("Relu", [b.input("x", [1, 4, 8, 8])], "x1", name="relu")
    b.node("HardSigmoid", [x], "hs", name="hsig", alpha=0.3, beta=0.4)
    b.node("HardSwish", [b.input("y", [1, 4, 8, 8])], "hw", name="hswish")
    model = b.output("hs", "hw").build()
    assert {f.node for f in lint(model).errors} == {"hsig", "hswish"}
    result, out = fixed(model, tmp_path)
    assert {r.node: r.became for r in result.rewrites} == {
        "hsig": "Mul 0.3 + Add 0.4 + Clip [0, 1]", "hswish": "Mul 1/6 + Add 0.5 + Clip [0, 1] + Mul by the input"}
    assert _ops(out) == ["Relu", "Mul", "Add", "Clip", "Mul", "Add", "Clip", "Mul"]
    assert result.after is not None and result.after.passed and not result.after.findings
    exported = model.SerializeToString()
    api = fix(model)  # a ModelProto in, nothing written, the fixed model in the result
    assert not api.written and api.fixed is not None and _ops(api.fixed) == _ops(out)
    assert api.exit_code() == 0 and model.SerializeToString() == exported  # the caller's model is untouched


def test_identity_and_one_input_concat_are_removed(builder, tmp_path):
    b = builder(opset=17)
    x = b.node("Relu", [b.input("x", [1, 4, 8, 8])], "x1", name="relu")
    c = b.node("Concat", [b.node("Identity", [x], "i1", name="ident")], "c", name="cat1", axis=1)
    b.node("Identity", [b.node("Relu", [c], "r2", name="relu2")], "out", name="ident_out")  # feeds a graph output
    b.node("Identity", [b.input("p", [1, 4, 8, 8])], "passed", name="ident_io")  # graph input -> graph output
    b.node("Concat", [x, x], "two", name="cat2", axis=1)  # not the pattern: untouched, not reported
    model = b.output("out", "passed", "two").build()
    assert "LIM115" in {f.rule for f in lint(model).errors if f.node == "cat1"}
    result, out = fixed(model, tmp_path)
    assert {r.node for r in result.rewrites} == {"ident", "cat1", "ident_out"}
    assert [(r.node, r.reason) for r in result.refusals] == [
        ("ident_io", "its output 'passed' is a graph output and its input 'p' is a graph input, so one of them "
                     "would be renamed")]
    assert _ops(out) == ["Relu", "Relu", "Identity", "Concat"]
    assert next(n for n in out.graph.node if n.name == "relu2").output[0] == "out"
    assert result.after is not None and not result.after.errors


def test_parity_failure_writes_nothing(builder, tmp_path, monkeypatch, capsys):
    b = builder(opset=17)
    b.node("HardSigmoid", [b.node("Relu", [b.input("x", [1, 4, 8, 8])], "x1", name="relu")], "hs", name="hsig")
    model = b.output("hs").build()
    source, target = tmp_path / "m.onnx", tmp_path / "m.dla.onnx"
    onnx.save(model, source)

    def wrong(edit: Any, node: Any) -> Any:  # a slope 1% off
        nodes = rewrites_module._hard_sigmoid(edit, node, node.input[0], 0.202, 0.5, node.output[0])
        return rewrites_module.Replacement(tuple(nodes), "wrong")

    monkeypatch.setitem(REWRITES, "HardSigmoid", RewriteUnit("wrong", ("HardSigmoid",), wrong))
    result = fix(str(source), str(target))
    assert not result.written and result.after is None and result.exit_code() == 1
    assert result.parity is not None and not result.parity.ok
    assert result.failure.startswith("parity check failed: output 'hs' max abs error ")
    assert f"nothing written: {result.failure}" in render_fix(result)
    assert not target.exists() and sorted(os.listdir(tmp_path)) == ["m.onnx"]
    assert main([str(source), "--fix", "-o", str(target)]) == 1
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and captured.err.startswith("tp-lint: error: parity check failed")
    assert captured.err.rstrip().endswith("; nothing written")
    assert "rewrote hsig [HardSigmoid]: wrong" in captured.out and not target.exists()


def test_a_fixed_graph_that_fails_the_checker_writes_nothing(builder, tmp_path, monkeypatch):
    b = builder(opset=17)
    b.node("HardSwish", [b.node("Relu", [b.input("x", [1, 4, 8, 8])], "x1", name="relu")], "hw", name="hswish")
    source, target = tmp_path / "m.onnx", tmp_path / "m.dla.onnx"
    onnx.save(b.output("hw").build(), source)

    def dangling(edit: Any, node: Any) -> Any:
        return rewrites_module.Replacement((helper.make_node("Relu", ["nowhere"], [node.output[0]], name="bad"),),
                                           "dangling")

    monkeypatch.setitem(REWRITES, "HardSwish", RewriteUnit("dangling", ("HardSwish",), dangling))
    result = fix(str(source), str(target))
    assert result.failure.startswith("the fixed graph fails onnx.checker: ") and result.parity is None
    assert not result.written and not target.exists() and result.exit_code() == 1


def test_input_shapes_are_honoured_and_required(builder, tmp_path, capsys):
    b = builder(opset=17)
    b.node("GlobalAveragePool", [b.node("Relu", [b.input("x", ["N", 8, "H", "W"])], "y", name="relu")], "avg",
           name="gap")
    model = b.output("avg").build()
    source = tmp_path / "dyn.onnx"
    onnx.save(model, source)
    with pytest.raises(ModelInputError, match=r"graph input 'x' has no static shape .*give --input-shape x:DIMS"):
        fix(str(source), str(tmp_path / "out.onnx"))
    assert main([str(source), "--fix", "-o", str(tmp_path / "out.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--input-shape" in err and not (tmp_path / "out.onnx").exists()
    result, out = fixed(model, tmp_path, name="dyn", input_shapes={"x": (1, 8, 16, 16)})
    assert [r.became for r in result.rewrites] == ["AveragePool 8x8 + AveragePool 2x2"]
    dims = [d.dim_value for d in out.graph.input[0].type.tensor_type.shape.dim]
    assert out.graph.input[0].name == "x" and dims == [1, 8, 16, 16]
    assert result.after is not None and result.after.summary.input_shapes == {"x": (1, 8, 16, 16)}


def test_external_weights_are_read_and_written_into_one_file(builder, tmp_path):
    b = builder(opset=17)
    x = b.node("Relu", [b.input("x", [1, 64])], "x1", name="relu")
    b.node("Gemm", [x, b.init("w", np.linspace(-1, 1, 64 * 32).reshape(64, 32))], "y", name="fc")
    model = b.output("y").build()
    onnx.save(model, tmp_path / "ext.onnx", save_as_external_data=True, all_tensors_to_one_file=True,
              location="ext.onnx.data", size_threshold=0)
    data = (tmp_path / "ext.onnx.data").read_bytes()
    with pytest.raises(FixError, match="holds the input model's external weights"):
        fix(str(tmp_path / "ext.onnx"), str(tmp_path / "ext.onnx.data"))
    assert (tmp_path / "ext.onnx.data").read_bytes() == data
    result = fix(str(tmp_path / "ext.onnx"), str(tmp_path / "ext.dla.onnx"))
    assert result.written and result.parity is not None and result.parity.ok
    out = onnx.load(str(tmp_path / "ext.dla.onnx"), load_external_data=False)
    assert not [t.name for t in out.graph.initializer if t.data_location == onnx.TensorProto.EXTERNAL]


def test_cli_fix_writes_and_prints_the_rewrites(builder, tmp_path, capsys):
    b = builder(opset=17)
    b.node("GlobalAveragePool", [b.node("Relu", [b.input("x", [1, 8, 7, 7])], "y", name="relu")], "avg",
           name="gap")
    source, target = tmp_path / "m.onnx", tmp_path / "m.dla.onnx"
    onnx.save(b.output("avg").build(), source)
    assert main([str(source), "--fix", "-o", str(target)]) == 0
    text = capsys.readouterr().out.splitlines()
    assert text[0] == f"tp-lint --fix: {source} -> {target} on orin-dla-trt10"
    assert "rewrote gap [GlobalAveragePool]: AveragePool 7x7" in text
    assert text[-3].startswith("before: FAIL, 1 error(s), 0 warning(s); 50.0% of compute nodes on DLA (1 of 2)")
    assert text[-2] == "after : PASS, 0 error(s), 0 warning(s); 100.0% of compute nodes on DLA (2 of 2)"
    assert text[-1] == f"wrote {target}" and target.exists()
    assert main([str(source), "--fix", "-o", str(target), "--format", "json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["written"] and data["rewrites"][0]["node"] == "gap" and data["parity"]["ok"]
    assert (data["before"]["verdict"], data["after"]["verdict"], data["after"]["dla_share"]) == ("fail", "pass", 1.0)


@pytest.mark.parametrize(("extra", "words"), [
    ([], "--fix needs -o FIXED.onnx"),
    (["-o", "{source}"], "is the input model; --fix never overwrites it"),
    (["-o", "{dir}"], "is a directory"),
    (["-o", "{dir}/no/x.onnx"], "does not exist"),
    (["-o", "{dir}/x.onnx", "--format", "sarif"], "--fix prints text or json, not sarif"),
])
def test_cli_fix_usage_errors_are_one_line(builder, tmp_path, capsys, extra, words):
    b = builder(opset=17)
    b.node("Relu", [b.input("x", [1, 8, 7, 7])], "y", name="relu")
    source = tmp_path / "m.onnx"
    onnx.save(b.output("y").build(), source)
    before = source.read_bytes()
    args = [a.format(source=source, dir=tmp_path) for a in extra]
    assert main([str(source), "--fix", *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1 and words in captured.err
    assert "Traceback" not in captured.err and source.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["m.onnx"]
    if "-o" in extra and "{source}" in extra:
        with pytest.raises(FixError):
            fix(str(source), str(source))


# -- torch exports ---------------------------------------------------------------------------------------
class Block(torch.nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        nn = torch.nn
        self.body = nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(),
                                  nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout))
        self.short = (nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
                      if stride != 1 or cin != cout else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.body(x) + self.short(x))


class ResNetLike(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        nn = torch.nn
        self.stem = nn.Sequential(nn.Conv2d(3, 16, 7, 2, 3, bias=False), nn.BatchNorm2d(16), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        self.layers = nn.Sequential(Block(16, 16, 1), Block(16, 32, 2), Block(32, 64, 2), Block(64, 64, 2))
        self.pool, self.fc = nn.AdaptiveAvgPool2d(1), nn.Linear(64, 10)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(torch.flatten(self.pool(self.layers(self.stem(x))), 1))


class InvertedResidual(torch.nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, expand: int, se: bool = False) -> None:
        super().__init__()
        nn, hidden = torch.nn, cin * expand
        act = nn.Hardswish if se else nn.ReLU6
        layers: list[torch.nn.Module] = [
            nn.Conv2d(cin, hidden, 1, bias=False), nn.BatchNorm2d(hidden), act(),
            nn.Conv2d(hidden, hidden, 3, stride, 1, groups=hidden, bias=False), nn.BatchNorm2d(hidden), act()]
        self.se = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(hidden, hidden // 4, 1), nn.ReLU(),
                                nn.Conv2d(hidden // 4, hidden, 1), nn.Hardsigmoid()) if se else None
        self.body = nn.Sequential(*layers)
        self.project = nn.Sequential(nn.Conv2d(hidden, cout, 1, bias=False), nn.BatchNorm2d(cout))
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.body(x)
        if self.se is not None:
            y = y * self.se(y)
        y = self.project(y)
        return x + y if self.residual else y


class MobileNetV2Like(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        nn = torch.nn
        self.stem = nn.Sequential(nn.Conv2d(3, 16, 3, 2, 1, bias=False), nn.BatchNorm2d(16), nn.Hardswish())
        self.blocks = nn.Sequential(InvertedResidual(16, 16, 1, 1), InvertedResidual(16, 24, 2, 4),
                                    InvertedResidual(24, 24, 1, 4), InvertedResidual(24, 40, 2, 4, se=True),
                                    InvertedResidual(40, 40, 1, 4, se=True), InvertedResidual(40, 64, 2, 4))
        self.head = nn.Sequential(nn.Conv2d(64, 128, 1, bias=False), nn.BatchNorm2d(128), nn.Hardswish())
        self.pool, self.fc = nn.AdaptiveAvgPool2d(1), nn.Linear(128, 10)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(torch.flatten(self.pool(self.head(self.blocks(self.stem(x)))), 1))


@pytest.fixture(scope="module")
def torch_exports(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fix_exports")
    torch.manual_seed(0)
    paths = {}
    for name, module in (("resnet", ResNetLike()), ("mobilenet", MobileNetV2Like())):
        # BatchNorm statistics of one batch, so activations stay O(1) and the logits depend on the input
        # (with the initial statistics a random MobileNet's logits are its fc bias to 1e-4: no parity test)
        for layer in module.modules():
            if isinstance(layer, torch.nn.BatchNorm2d):
                layer.momentum = 1.0
        with torch.no_grad():
            module.train()(torch.randn(4, 3, 112, 112) * 2)
        path = folder / f"{name}.onnx"
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.onnx.export(module.eval(), (torch.randn(1, 3, 112, 112),), str(path), dynamo=False,
                              input_names=["images"], output_names=["logits"], opset_version=17)
        paths[name] = path
    return paths


@pytest.mark.parametrize(("name", "fixed_ops"), [
    ("resnet", {"GlobalAveragePool", "Flatten", "Gemm"}),
    ("mobilenet", {"GlobalAveragePool", "Flatten", "Gemm", "HardSigmoid", "HardSwish"})])
def test_torch_exports_reach_100_percent_dla(torch_exports, tmp_path, name, fixed_ops):
    model = onnx.load(str(torch_exports[name]))
    logits = [_outputs(model, _feeds(model, seed=k, spread=2.0))[0] for k in (1, 2)]
    assert np.abs(logits[0] - logits[1]).max() > 1e-2 * np.abs(logits[0]).max()  # the parity can see a change
    result, out = fixed(model, tmp_path, name=name)
    assert result.verdict_before == "fail" and result.dla_share_before < 1.0
    assert {r.op_type for r in result.rewrites} - {"Identity"} == fixed_ops and not result.refusals
    after = result.after
    assert after is not None and after.passed and after.summary.dla_share == 1.0 and after.summary.placement.gpu == 0
    assert not (fixed_ops | {"Identity"}) & set(_ops(out)) and result.exit_code() == 0
    assert result.parity is not None and result.parity.worst is not None
    assert result.parity.worst.relative_error <= 1e-4


# -- the parity gate: relative error, or within the graph's own float32 noise ------------------------------
def _ocr_like(builder: Any, offset: np.ndarray | None = None, seed: int = 0, gain: float = 1e3) -> Any:
    """A detector-like net: 3 stages of Conv/Relu with a squeeze-excitation gate (GlobalAveragePool, 1x1 Conv,
    HardSigmoid), a 1x1 head with a gain of 1e3, a per-pixel offset, then Sigmoid. The offset puts every logit
    at -8 on the parity's seeded inputs, so the probability map is 3e-4 everywhere, as PP-OCR's detector is
    on random inputs: there one rounding step of onnxruntime's Sigmoid (6e-8 absolute) is 2e-4 of the output
    scale, and any rounding difference before the head shows at the output."""
    rng = np.random.default_rng(seed)
    b = builder(opset=17)
    y, cin, c = b.input("x", [1, 3, 14, 14]), 3, 8
    for k in range(3):
        w = rng.standard_normal((c, cin, 3, 3)) / np.sqrt(cin * 9)
        y = b.node("Relu", [b.node("Conv", [y, b.init(f"w{k}", w)], f"c{k}", name=f"conv{k}", pads=[1, 1, 1, 1])],
                   f"r{k}", name=f"relu{k}")
        pooled = b.node("GlobalAveragePool", [y], f"p{k}", name=f"gap{k}")
        s = b.node("Conv", [pooled, b.init(f"se{k}", rng.standard_normal((c, c, 1, 1)) * 0.3)], f"s{k}",
                   name=f"se{k}")
        y = b.node("Mul", [y, b.node("HardSigmoid", [s], f"g{k}", name=f"gate{k}")], f"m{k}", name=f"scale{k}")
        cin = c
    head = b.node("Conv", [y, b.init("wh", np.full((1, c, 1, 1), gain))], "head", name="head")
    if offset is None:  # the head's values on the gate's own inputs, to place the offset
        from constraints.parity import seeded_inputs

        probe = b.output(head).build()
        (values,) = _outputs(probe, seeded_inputs(probe))
        return _ocr_like(builder, -values - np.float32(8.0), seed, gain)
    logit = b.node("Add", [head, b.init("offset", offset)], "logit", name="offset")
    b.node("Sigmoid", [logit], "prob", name="prob")
    return b.output("prob").build()


def _in_float64(model: Any, expose: tuple[str, ...] = ()) -> Any:
    """`model` with every float tensor (inputs, outputs, initializers) in float64, and the tensors `expose` as
    more graph outputs."""
    copy = onnx.ModelProto()
    copy.CopyFrom(model)
    graph = copy.graph
    graph.output.extend(helper.make_tensor_value_info(t, onnx.TensorProto.FLOAT, None) for t in expose)
    for vi in list(graph.input) + list(graph.output) + list(graph.value_info):
        if vi.type.tensor_type.elem_type == onnx.TensorProto.FLOAT:
            vi.type.tensor_type.elem_type = onnx.TensorProto.DOUBLE
    for k, t in enumerate(graph.initializer):
        if t.data_type == onnx.TensorProto.FLOAT:
            graph.initializer[k].CopyFrom(onnx.numpy_helper.from_array(onnx.numpy_helper.to_array(t).astype(np.float64),
                                                                       t.name))
    return copy


def _exact(model: Any, feeds: dict[str, np.ndarray], tensor: str) -> np.ndarray:
    """`tensor` computed in float64 arithmetic (onnx's reference evaluator): rounding 2**29 times finer."""
    from onnx.reference import ReferenceEvaluator

    evaluator = ReferenceEvaluator(_in_float64(model, (tensor,)))
    with np.errstate(all="ignore"):  # the Sigmoid after it overflows exp in float64 for large logits
        return evaluator.run([tensor], {k: v.astype(np.float64) for k, v in feeds.items()})[0]


def test_an_exact_rewrite_of_a_tiny_sigmoid_map_passes_within_the_noise_floor(builder, tmp_path):
    from constraints.parity import seeded_inputs

    model = _ocr_like(builder)
    source, target = tmp_path / "det.onnx", tmp_path / "det.dla.onnx"
    onnx.save(model, source)
    result = fix(str(source), str(target))
    assert result.written and not result.failure, result.failure
    out = onnx.load(str(target))
    for feeds in (seeded_inputs(model), _feeds(model)):  # the rewrite is exact: the same logits in float64
        want, got = _exact(model, feeds, "logit"), _exact(out, feeds, "logit")
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * float(np.abs(want).max()))
    assert {r.op_type for r in result.rewrites} == {"GlobalAveragePool", "HardSigmoid"} and len(result.rewrites) == 6
    assert not {"GlobalAveragePool", "HardSigmoid"} & set(_ops(out))
    parity = result.parity
    assert parity is not None and parity.ok
    (prob,) = parity.outputs
    assert prob.scale < 1e-3 and prob.max_abs_error > 0  # a tiny map; the rewrites round differently
    assert prob.relative_error > 1e-4  # the relative criterion alone refuses this exact rewrite
    assert prob.criterion == "noise" and prob.noise_floor is not None
    assert 0 < prob.noise_floor <= 1e-2 * prob.scale and prob.max_abs_error <= 4 * prob.noise_floor
    text = render_fix(result)
    assert f"relative {prob.relative_error:.2g} > 0.0001; error <= 4 x noise floor {prob.noise_floor:.3g}" in text
    data = json.loads(render_fix(result, "json"))["parity"]
    assert data["outputs"][0]["criterion"] == "noise" and data["noise_factor"] == 4.0 and data["noise_cap"] == 0.01


def test_a_pool_with_the_wrong_kernel_still_fails_and_writes_nothing(builder, tmp_path, monkeypatch, capsys):
    model = _ocr_like(builder)
    source, target = tmp_path / "det.onnx", tmp_path / "det.dla.onnx"
    onnx.save(model, source)

    def wrong_kernel(edit: Any, node: Any) -> Any:  # 6x6 windows every 7: the right output shape, a wrong mean
        mid = edit.fresh(f"{node.output[0]}/half")
        edit.declare(mid, 1, (1, 8, 2, 2))
        nodes = (helper.make_node("AveragePool", [node.input[0]], [mid], name=edit.fresh("bad0"), kernel_shape=[6, 6],
                                  strides=[7, 7]),
                 helper.make_node("AveragePool", [mid], [node.output[0]], name=edit.fresh("bad1"), kernel_shape=[2, 2],
                                  strides=[2, 2]))
        return rewrites_module.Replacement(nodes, "AveragePool 6x6 + AveragePool 2x2")

    monkeypatch.setitem(REWRITES, "GlobalAveragePool", RewriteUnit("wrong", ("GlobalAveragePool",), wrong_kernel))
    result = fix(str(source), str(target))
    assert not result.written and result.after is None and not target.exists()
    (prob,) = result.parity.outputs if result.parity is not None else ()
    assert not prob.ok and prob.noise_floor is not None and prob.max_abs_error > 4 * prob.noise_floor
    assert result.failure.startswith("parity check failed: output 'prob' max abs error ")
    assert main([str(source), "--fix", "-o", str(target)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "x noise floor" in err and not target.exists()


def _scaled_output(model: Any, factor: float) -> Any:
    """`model` with its (only) output multiplied by `factor`: a 'fixed' graph that is wrong by factor - 1."""
    wrong = onnx.ModelProto()
    wrong.CopyFrom(model)
    out = wrong.graph.output[0].name
    for node in wrong.graph.node:
        node.output[:] = [f"{t}/pre" if t == out else t for t in node.output]
    wrong.graph.initializer.append(onnx.numpy_helper.from_array(np.array(factor, np.float32), "factor"))
    wrong.graph.node.append(helper.make_node("Mul", [f"{out}/pre", "factor"], [out], name="wrong_by"))
    return wrong


def test_an_output_wrong_by_1e_3_fails_despite_the_noise_rule(builder):
    from constraints.parity import compare

    b = builder(opset=17)
    w = b.init("w", np.random.default_rng(2).standard_normal((4, 3, 3, 3)))
    y = b.node("Conv", [b.input("x", [1, 3, 14, 14]), w], "y", name="conv", pads=[1, 1, 1, 1])
    b.node("GlobalAveragePool", [b.node("Relu", [y], "r", name="relu")], "out", name="gap")
    model = b.output("out").build()
    assert compare(model, model).ok
    parity = compare(model, _scaled_output(model, 1.001))
    (out,) = parity.outputs
    assert not parity.ok and 0.9e-3 < out.relative_error < 1.1e-3
    assert out.noise_floor is not None and out.max_abs_error > 4 * out.noise_floor  # measured, far below the error
    # on the detector-like map, a head 1e-3 off moves the logits by ~10: far outside the noise too
    det = _ocr_like(builder)
    wrong = onnx.ModelProto()
    wrong.CopyFrom(det)
    head = next(t for t in wrong.graph.initializer if t.name == "wh")
    head.CopyFrom(onnx.numpy_helper.from_array(onnx.numpy_helper.to_array(head) * np.float32(1.001), "wh"))
    assert compare(det, det).ok and not compare(det, wrong).ok


def test_outputs_whose_own_noise_exceeds_one_percent_cannot_pass_by_it(builder):
    from constraints.parity import compare

    b = builder(opset=17)
    x = b.input("x", [1, 64])
    b.node("Sin", [b.node("Mul", [x, b.init("k", 1e7)], "big", name="amplify")], "out", name="wave")  # chaotic
    model = b.output("out").build()
    (out,) = compare(model, _scaled_output(model, 1.001)).outputs
    assert out.relative_error > 1e-4 and out.max_abs_error <= 4 * out.noise_floor  # would pass by the factor
    assert out.noise_floor is not None and out.noise_floor > 1e-2 * out.scale
    assert not out.ok and "a floor over 0.01 of the scale" in out.describe(1e-4)


# -- maps and sequences --------------------------------------------------------------------------------------
def _classifier(coefficients: list[float] | None = None, labels: tuple[int, ...] = (0, 1, 2)) -> Any:
    """onnxruntime's logistic-regression test model in miniature (ai.onnx.ml LinearClassifier -> Normalizer ->
    ZipMap: a sequence of maps), plus a sequence of tensors."""
    coefficients = coefficients or [0.4, 1.4, -2.1, -1.0, 0.6, -1.7, 0.5, -1.4, -1.7, -1.2, 2.2, 2.4]
    nodes = [helper.make_node("LinearClassifier", ["x"], ["label", "p"], domain="ai.onnx.ml", name="lc",
                              classlabels_ints=list(labels), coefficients=coefficients,
                              intercepts=[0.25, 0.58, -0.94], post_transform="LOGISTIC"),
             helper.make_node("Normalizer", ["p"], ["pn"], domain="ai.onnx.ml", name="norm", norm="L1"),
             helper.make_node("ZipMap", ["pn"], ["probabilities"], domain="ai.onnx.ml", name="zip",
                              classlabels_int64s=list(labels)),
             helper.make_node("Relu", ["x"], ["r"], name="relu"),
             helper.make_node("SequenceConstruct", ["x", "r"], ["pair"], name="pair")]
    seq_map = helper.make_value_info("probabilities", helper.make_sequence_type_proto(
        helper.make_map_type_proto(onnx.TensorProto.INT64, helper.make_tensor_type_proto(onnx.TensorProto.FLOAT, []))))
    pair = helper.make_value_info("pair", helper.make_sequence_type_proto(
        helper.make_tensor_type_proto(onnx.TensorProto.FLOAT, [2, 4])))
    graph = helper.make_graph(nodes, "iris", [helper.make_tensor_value_info("x", 1, [2, 4])],
                              [helper.make_tensor_value_info("label", onnx.TensorProto.INT64, [2]), seq_map, pair])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("ai.onnx.ml", 1)])
    model.ir_version = 8
    return model


def test_maps_and_sequences_are_compared_by_structure_and_value(tmp_path, capsys):
    from constraints.parity import compare, seeded_inputs

    model = _classifier()
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    _, maps, pair = session.run(None, seeded_inputs(model))
    assert isinstance(maps, list) and isinstance(maps[0], dict) and isinstance(pair, list)  # not arrays
    same = compare(model, model)
    assert same.ok and [o.criterion for o in same.outputs] == ["equal", "relative", "relative"]
    assert same.outputs[1].scale == max(max(m.values()) for m in maps)  # the float values inside the maps
    relabelled = compare(model, _classifier(labels=(0, 1, 5)))
    assert [o.ok for o in relabelled.outputs] == [False, False, True]
    assert relabelled.outputs[1].reason.startswith("differs in structure")
    nudged = compare(model, _classifier([0.4, 1.4, -2.1, -1.0, 0.6, -1.7, 0.5, -1.4, -1.7, -1.2, 2.2, 2.5]))
    assert not nudged.outputs[1].ok and nudged.outputs[1].relative_error > 1e-4 and nudged.outputs[2].ok
    assert "\n" not in nudged.failure() and nudged.failure().startswith("parity check failed: output 'probabilities'")
    source, target = tmp_path / "iris.onnx", tmp_path / "iris.dla.onnx"
    onnx.save(model, source)
    assert main([str(source), "--fix", "-o", str(target)]) == 1  # written; the ML ops still fail the lint
    captured = capsys.readouterr()
    assert "internal error" not in captured.err and "Traceback" not in captured.err and target.exists()
    assert "parity: 3 output(s) match on onnxruntime" in captured.out


def test_a_value_the_gate_cannot_compare_is_refused_in_one_line(builder, monkeypatch):
    import constraints.parity as parity_module

    b = builder(opset=17)
    b.node("Relu", [b.input("x", [1, 4])], "y", name="relu")
    model = b.output("y").build()
    real = parity_module.run
    calls: list[int] = []

    def odd(m: Any, feeds: Any, optimized: bool = False) -> dict[str, Any]:
        calls.append(1)
        return real(m, feeds, optimized) if len(calls) == 1 else {"y": {1, 2}}

    monkeypatch.setattr(parity_module, "run", odd)
    (out,) = parity_module.compare(model, model).outputs
    assert not out.ok
    assert out.reason == "is a set, which the parity gate cannot compare (onnxruntime's value of the fixed graph)"


def test_the_rounded_evaluation_moves_run_time_tensors_by_an_ulp_and_leaves_shape_arithmetic(builder):
    """Paddle2ONNX computes Resize sizes and Reshape targets in float (Shape -> Cast -> Mul -> Cast): moving
    those by an ulp would change shapes, not rounding (PP-OCRv4's detector then fails to broadcast 39 by 40)."""
    from constraints.parity import rounded_everywhere, run, seeded_inputs

    b = builder(opset=17)
    x = b.input("x", [1, 4, 6, 10])
    y = b.node("Relu", [x], "y", name="relu")
    half = b.node("Mul", [b.node("Cast", [b.node("Shape", [y], "s", name="shape")], "sf", name="to_float", to=1),
                          b.init("scale", [1.0, 1.0, 0.5, 0.5])], "half_f", name="halve")
    sizes = b.node("Cast", [b.node("Floor", [half], "half_fl", name="floor")], "sizes", name="to_int", to=7)
    b.node("Resize", [y, "", "", sizes], "out", name="resize", mode="nearest")
    model = b.output("out").build()
    rounded = rounded_everywhere(model, seed=3)
    assert rounded is not None
    moved = {n.output[0] for n in rounded.graph.node if n.op_type == "Mul" and n.name == ""}
    assert moved == {"y", "out"}  # the run-time tensors, not sf / half_f / half_fl
    feeds = seeded_inputs(model)
    want = run(model, feeds)["out"]
    moves = []
    for seed in range(4):  # two tensors moved up or down: by up to 4 ulps, or back where the signs cancel
        got = run(rounded_everywhere(model, seed=seed), feeds)["out"]
        assert got.shape == want.shape == (1, 4, 3, 5)
        moves.append(int(np.abs(got.view(np.int32).astype(np.int64) - want.view(np.int32).astype(np.int64)).max()))
    assert 0 < max(moves) <= 4, moves
