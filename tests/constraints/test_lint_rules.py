"""Rules on hand-built graphs: each documented limit of the tables fires on the node that breaks it."""

from __future__ import annotations

import numpy as np
import pytest

from constraints import lint
from constraints.formats import report_to_text


def _conv(b, cin=4, cout=8, k=3, hw=16, name="conv", **attrs):
    x = b.input("x", [1, cin, hw, hw])
    b.node("Conv", [x, b.weight("w", (cout, cin // attrs.get("group", 1), k, k))], "y", name=name,
           kernel_shape=[k, k], **attrs)
    return b.output("y").build()


def _only(report, node, rule, severity="error"):
    hits = [f for f in report.findings if f.rule == rule and f.node == node and f.severity == severity]
    assert hits, f"no {severity} {rule} on {node}: {report_to_text(report)}"
    return hits[0]


def test_dense_conv_gru_graph_passes_every_dla_target(builder, dense_graph):
    model = dense_graph(builder()).build()
    for target in ("orin-dla-trt10", "orin-dla-trt8.6", "gpu-trt10"):
        report = lint(model, target=target)
        assert report.findings == (), report_to_text(report)
        assert report.verdict == "pass"
    report = lint(model)
    assert report.summary.placement.dla == 14 and report.summary.dla_share == 1.0


@pytest.mark.parametrize(("attrs", "k", "rule", "limit"), [
    ({}, 33, "LIM102", "kernel in [1, 32]"),
    ({"strides": [9, 9]}, 3, "LIM103", "strides in [1, 8]"),
    ({"pads": [3, 3, 3, 3]}, 3, "LIM104", "pads < kernel"),
    ({"dilations": [33, 33], "pads": [0, 0, 0, 0]}, 1, "LIM105", "dilations in [1, 32]"),
])
def test_conv_attribute_limits(builder, attrs, k, rule, limit):
    hw = 40 if k > 3 or "dilations" in attrs else 16
    report = lint(_conv(builder(), k=k, hw=hw, **attrs))
    finding = _only(report, "conv", rule)
    assert finding.limit == limit and finding.op_type == "Conv" and finding.sources
    assert report.verdict == "fail"


def test_conv_channel_and_group_limits(builder):
    report = lint(_conv(builder(), cin=4, cout=8200, k=1, hw=4))
    assert _only(report, "conv", "LIM107").actual == "8200"


def test_conv3d_is_not_dla_and_names_the_node(builder):
    b = builder()
    x = b.input("x", [1, 1, 8, 8, 8])
    b.node("Conv", [x, b.weight("w", (4, 1, 3, 3, 3))], "y", name="conv3d")
    report = lint(b.output("y").build())
    finding = _only(report, "conv3d", "LIM101")
    assert "spatial_dims is 3" in finding.message and "2-D convolution only" in finding.hint
    assert lint(b.build(), target="gpu-trt10").verdict == "pass"


def test_cbuf_rule_matches_the_reference_examples(builder):
    # the 8.4-era DLA guide's CBUF formula [G84]: FP16 3x3, Cin=64 at W=512 -> 1 + 6 = 7 banks (passes);
    # Cin=256 -> 1 + 24 (fails)
    ok = lint(_conv(builder(), cin=64, cout=8, k=3, hw=512, pads=[1, 1, 1, 1]))
    assert "LIM113" not in {f.rule for f in ok.findings}
    bad = lint(_conv(builder(), cin=256, cout=8, k=3, hw=512, pads=[1, 1, 1, 1]))
    assert _only(bad, "conv", "LIM113").actual == "1 + 24 = 25"


def _deconv(b, k, s, pads=(0, 0, 0, 0), group=1):
    x = b.input("x", [1, 4, 8, 8])
    b.node("ConvTranspose", [x, b.weight("w", (4, 4 // group, k, k))], "y", name="up", kernel_shape=[k, k],
           strides=[s, s], pads=list(pads), group=group)
    return b.output("y").build()


def test_conv_transpose_rules(builder):
    assert lint(_deconv(builder(), 2, 2)).findings == ()
    padded = lint(_deconv(builder(), 3, 2, pads=(1, 1, 1, 1)))
    assert "set kernel = stride" in _only(padded, "up", "LIM104").hint
    assert "LIM106" in {f.rule for f in lint(_deconv(builder(), 2, 2, group=2)).errors}
    assert "LIM102" in {f.rule for f in lint(_deconv(builder(), 24, 24)).errors}  # square 23-32 disabled


def test_gpu_only_ops_fail_with_node_and_hint(builder):
    cases = {
        "Expand": ("OPS001", "feed the broadcast tensor as an input"),
        "GlobalAveragePool": ("OPS001", "AveragePool with kernel <= 8"),
        "Tile": ("OPS001", "network input"),
        "GridSample": ("OPS001", ""),
    }
    for op, (rule, hint) in cases.items():
        b = builder()
        x = b.input("x", [1, 4, 8, 8])
        if op == "Expand":
            b.node(op, [b.input("v", [1, 4, 1, 1]), b.init("shape", [1, 4, 8, 8], np.int64)], "y", name="n")
        elif op == "Tile":
            b.node(op, [x, b.init("reps", [1, 1, 2, 2], np.int64)], "y", name="n")
        elif op == "GridSample":
            b.node(op, [x, b.input("grid", [1, 8, 8, 2])], "y", name="n")
        else:
            b.node(op, [x], "y", name="n")
        report = lint(b.output("y").build())
        finding = _only(report, "n", rule)
        assert finding.op_type == op and hint in finding.hint


def test_recurrent_scatter_and_attention_policy(builder):
    b = builder()
    x = b.input("x", [5, 1, 8])
    b.node("GRU", [x, b.weight("W", (1, 48, 8)), b.weight("R", (1, 48, 16))], ["y", "h"], name="gru",
           hidden_size=16)
    report = lint(b.output("y").build())
    assert "unroll it into Conv + Sigmoid + Tanh" in _only(report, "gru", "POL002").hint

    b = builder(opset=18)
    data = b.input("data", [1, 4, 16])
    b.node("ScatterElements", [data, b.input("idx", [1, 4, 8], 7), b.input("upd", [1, 4, 8])], "y",
           name="scatter", axis=2, reduction="max")
    model = b.output("y").build()
    _only(lint(model), "scatter", "POL003")
    # 8.5/8.6 importers drop `reduction`: a parser-scope error even with GPU fallback
    hazard = lint(model, target="orin-dla-trt8.6", allow_gpu_fallback=True)
    assert "silently" in _only(hazard, "scatter", "LIM114").message
    assert lint(model, target="gpu-trt10").verdict == "pass"


def test_attention_pattern_between_activations(builder):
    b = builder()
    q, k, v = b.input("q", [1, 2, 5, 8]), b.input("k", [1, 2, 8, 5]), b.input("v", [1, 2, 5, 8])
    s = b.node("MatMul", [q, k], "s", name="qk")
    s = b.node("Mul", [s, b.init("scale", np.array(0.35, np.float32))], "ss", name="scale")
    p = b.node("Softmax", [s], "p", name="softmax", axis=-1)
    b.node("MatMul", [p, v], "o", name="av")
    report = lint(b.output("o").build())
    finding = _only(report, "softmax", "POL001")
    assert "qk -> softmax -> av" in finding.message
    assert {"qk", "av"} <= {f.node for f in report.findings if f.rule == "LIM111"}
    fallback = lint(b.build(), allow_gpu_fallback=True)
    assert fallback.verdict == "pass" and _only(fallback, "softmax", "POL001", "warning")


def test_fused_attention_op_at_opset_23(builder):
    b = builder(opset=23)
    q, k, v = (b.input(n, [1, 2, 5, 8]) for n in "qkv")
    b.node("Attention", [q, k, v], "o", name="attn")
    model = b.output("o").build()
    report = lint(model)
    assert {"POL001", "OPS002"} <= {f.rule for f in report.errors if f.node == "attn"}
    assert "MOD006" in {f.rule for f in report.errors}  # opset 23 > 20 of TensorRT 10.0-10.7
    assert lint(model, target="gpu-trt10").verdict == "pass"


def _mod006(report):
    return [(f.severity, f.message) for f in report.findings if f.rule == "MOD006"]


def test_an_opset_above_the_range_warns_on_gpu_when_no_op_changed_and_is_an_error_on_dla(builder):
    """Opset 29 (onnx 1.24) against gpu-trt10's [9, 24]: Conv and Relu are defined as at opset 24."""
    b = builder(opset=29)
    b.node("Conv", [b.input("x", [1, 4, 8, 8]), b.weight("w", (4, 4, 3, 3))], "c", name="conv", pads=[1, 1, 1, 1])
    b.node("Relu", ["c"], "y", name="relu")
    model = b.output("y").build()
    gpu = lint(model, target="gpu-trt10")
    [(severity, message)] = _mod006(gpu)
    assert severity == "warning" and gpu.verdict == "pass"
    assert "opset 29 is outside [9, 24]" in message and "definition it had at opset 24" in message
    for target in ("orin-dla-trt10", "orin-dla-trt8.6"):
        [(severity, message)] = _mod006(lint(model, target=target))
        assert severity == "error" and "opset 29 is outside" in message, target
    # below the range it is an error everywhere, and within it there is no MOD006
    b8 = builder(opset=8)
    b8.node("Relu", [b8.input("x", [1, 4, 8, 8])], "y", name="relu")
    assert [s for s, _ in _mod006(lint(b8.output("y").build(), target="gpu-trt10"))] == ["error"]
    b3 = builder(opset=24)
    b3.node("Relu", [b3.input("x", [1, 4, 8, 8])], "y", name="relu")
    assert _mod006(lint(b3.output("y").build(), target="gpu-trt10")) == []


def test_an_opset_above_the_range_names_the_ops_defined_differently_since(builder):
    """Reshape changed at opset 25 and Gemm at 29: the TensorRT 10.15 parser implements the opset-24 ones."""
    b = builder(opset=29)
    r = b.node("Reshape", [b.input("x", [2, 3, 4]), b.init("shape", [6, 4], dtype="int64")], "r", name="flat")
    b.node("Gemm", [r, b.weight("w", (4, 5))], "y", name="fc")
    [(severity, message)] = _mod006(lint(b.output("y").build(), target="gpu-trt10"))
    assert severity == "error" and message.endswith("defined differently after opset 24: Gemm, Reshape")


def test_concat_softmax_resize_slice_clip_limits(builder):
    b = builder()
    x = b.input("x", [1, 4, 8, 8])
    b.node("Concat", [x, x], "c", name="cat_h", axis=2)
    b.node("Concat", [x], "c1", name="cat_one", axis=1)
    b.node("Softmax", [b.input("big", [1, 2000, 2, 2])], "sm", name="sm_big", axis=1)
    b.node("Softmax", [b.input("exact", [1, 5000, 1, 1])], "sm2", name="sm_exact", axis=1)
    b.node("Resize", [x, "", b.init("sc", [1, 1, 1.5, 1.5])], "r", name="resize_frac", mode="nearest",
           coordinate_transformation_mode="asymmetric", nearest_mode="floor")
    b.node("Resize", [x, "", b.init("sc2", [1, 1, 2, 2])], "r2", name="resize_ok", mode="nearest",
           coordinate_transformation_mode="asymmetric", nearest_mode="floor")
    b.node("Slice", [x, b.init("st", [0], np.int64), b.init("en", [8], np.int64), b.init("ax", [2], np.int64),
                     b.init("sp", [2], np.int64)], "sl", name="slice_step")
    b.node("Clip", [x, b.init("lo", np.array(0, np.float32)), b.init("hi", np.array(200, np.float32))], "cl",
           name="clip_high")
    report = lint(b.output("c", "c1", "sm", "sm2", "r", "r2", "sl", "cl").build())
    assert _only(report, "cat_h", "LIM109").actual == "H"
    _only(report, "cat_one", "LIM115")
    assert "approximate" in _only(report, "sm_big", "LIM116").message
    assert not [f for f in report.findings if f.node in ("sm_exact", "resize_ok")]
    assert _only(report, "resize_frac", "LIM110").actual == "[1, 1, 1.5, 1.5]"
    _only(report, "slice_step", "LIM103")
    assert _only(report, "clip_high", "LIM116").actual == "200"


def test_shapes_dtypes_and_weights(builder):
    b = builder()
    x = b.input("x", ["N", 4, 8, 8])
    b.node("Relu", [x], "y", name="relu")
    report = lint(b.output("y").build())
    assert "SHP001" in {f.rule for f in report.errors}

    b = builder()
    b.node("Relu", [b.input("x", [1, 4, 8, 9000])], "y", name="wide")
    b.node("Relu", [b.input("z", [5000, 4, 8, 8])], "yz", name="batchy")
    b.node("Add", [b.input("i", [1, 4, 8, 8], 6), b.input("j", [1, 4, 8, 8], 6)], "k", name="int_add")
    b.node("Conv", [b.input("a", [1, 4, 8, 8]), b.input("wa", [4, 4, 1, 1])], "ya", name="runtime_w")
    report = lint(b.output("y", "yz", "k", "ya").build())
    _only(report, "wide", "SHP004")
    assert _only(report, "batchy", "SHP003").actual == "5000"
    assert _only(report, "int_add", "LIM112").actual == "INT32"
    assert "input 1 'wa'" in _only(report, "runtime_w", "LIM111").message


def test_folded_constant_subgraphs_are_not_flagged(builder):
    # weights made by ConstantOfShape (like onnx's light CNNs) and shape math on static tensors fold away
    b = builder(opset=13)
    x = b.input("x", [1, 4, 8, 8])
    w = b.node("ConstantOfShape", [b.init("wshape", [8, 4, 3, 3], np.int64)], "w", name="make_w",
               value=__import__("onnx").numpy_helper.from_array(np.array([0.1], np.float32)))
    y = b.node("Conv", [x, w], "y", name="conv", pads=[1, 1, 1, 1])
    shape = b.node("Shape", [y], "ys", name="shape")
    b.node("Reshape", [y, shape], "z", name="reshape")
    report = lint(b.output("z").declare("z", [1, 8, 8, 8]).build())
    assert report.findings == (), report_to_text(report)
    assert report.summary.placement.model_dump() == {"dla": 2, "gpu": 0, "folded": 2, "passthrough": 0}


def test_plugins_sparse_and_unverified(builder):
    b = builder()
    x = b.input("x", [1, 4, 8, 8])
    b.node("SparseConv3d", [x], "y", name="spconv", domain="com.acme")
    b.node("Div", [x, b.input("d", [1, 4, 8, 8])], "q", name="div")
    model = b.output("y", "q").build(infer=False)
    model.graph.output[0].type.tensor_type.shape.dim.add().dim_value = 1
    for _ in range(3):
        model.graph.output[0].type.tensor_type.shape.dim.add().dim_value = 8
    dla = lint(model)
    assert _only(dla, "spconv", "POL004").op_type == "SparseConv3d"
    assert "OPS004" not in {f.rule for f in dla.findings}  # Div is DLA-native on TRT 10 [D1]
    assert _only(lint(model, target="orin-dla-trt8.6"), "div", "OPS004", "warning")
    assert _only(lint(model, target="gpu-trt10"), "spconv", "OPS003", "warning")


def test_identity_is_a_warning_that_fails_only_under_strict(builder):
    b = builder()
    b.node("Identity", [b.input("x", [1, 4, 8, 8])], "y", name="ident")
    model = b.output("y").build()
    report = lint(model)
    assert report.verdict == "pass" and _only(report, "ident", "OPS005", "warning")
    assert lint(model, strict=True).verdict == "fail"
    assert lint(model, ignore="OPS005", strict=True).verdict == "pass"
    assert {f.rule for f in lint(model, select="OPS").findings} == {"OPS005"}


def test_select_and_ignore_validate_rule_names(builder):
    from constraints import TargetError

    b = builder()
    b.node("Relu", [b.input("x", [1, 4, 8, 8])], "y")
    with pytest.raises(TargetError, match="unknown rule"):
        lint(b.output("y").build(), select="NOPE")


def test_raise_for_verdict_and_lint_error(builder, dense_graph):
    from constraints import LintError

    good = dense_graph(builder()).build()
    before = good.SerializeToString()
    report = lint(good)
    assert report.raise_for_verdict() is report
    assert good.SerializeToString() == before  # lint never mutates the caller's model
    b = builder()
    b.node("Expand", [b.input("v", [1, 4, 1, 1]), b.init("shape", [1, 4, 8, 8], np.int64)], "y", name="bcast")
    b.node("Identity", ["y"], "z", name="ident")
    bad = lint(b.output("z").build())
    with pytest.raises(LintError) as info:
        bad.raise_for_verdict()
    assert info.value.report is bad and "bcast (Expand)" in str(info.value)
    warn_only = lint(b.build(), ignore="OPS001")
    assert warn_only.raise_for_verdict() is warn_only
    with pytest.raises(LintError):
        warn_only.raise_for_verdict(strict=True)
