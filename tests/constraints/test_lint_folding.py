"""Build-time constant folding (constraints/fold.py): the linter judges the graph TensorRT builds.

The oracle is onnxruntime: the folded graph computes what the exported graph computes, and every
static shape the folded graph claims is the shape onnxruntime produces. torch exports (the
TorchScript exporter writes `x.view(...)` as Shape -> Gather -> ... -> Reshape chains; the dynamo
exporter with a dynamic batch) and hand-built graphs at pinned opsets.
"""

from __future__ import annotations

import contextlib
import io
import json
import warnings
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch  # a project dependency; the linter itself (constraints/) never imports it
from onnx import helper, numpy_helper

import constraints.fold as fold_module
from constraints import lint
from constraints.fold import MAX_PASSES, FoldResult, fold_constants
from constraints.formats import render, report_to_text
from constraints.graph import SMALL_CONSTANT, GraphIndex
from constraints.loader import load_model, set_input_shapes, validate
from constraints.report import LintSummary


class ShuffleUnit(torch.nn.Module):
    """A ShuffleNet-V2 unit: split, a 1x1 / depthwise 3x3 / 1x1 branch, concat, channel shuffle."""

    def __init__(self, c: int, groups: int = 2) -> None:
        super().__init__()
        half = c // 2
        self.groups = groups
        self.branch = torch.nn.Sequential(
            torch.nn.Conv2d(half, half, 1), torch.nn.BatchNorm2d(half), torch.nn.ReLU(),
            torch.nn.Conv2d(half, half, 3, padding=1, groups=half), torch.nn.BatchNorm2d(half),
            torch.nn.Conv2d(half, half, 1), torch.nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = x.chunk(2, dim=1)
        out = torch.cat([a, self.branch(b)], 1)
        n, c, h, w = out.size()
        out = out.view(n, self.groups, c // self.groups, h, w).transpose(1, 2).contiguous()
        return out.view(n, -1, h, w)


class ShuffleNetLike(torch.nn.Module):
    def __init__(self, units: int = 4, c: int = 16) -> None:
        super().__init__()
        self.stem = torch.nn.Conv2d(3, c, 3, padding=1)
        self.units = torch.nn.Sequential(*[ShuffleUnit(c) for _ in range(units)])
        self.head = torch.nn.Conv2d(c, 8, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.units(self.stem(x)))


class ShapeArithmetic(torch.nn.Module):
    """Reshapes that depend on x.shape, flatten, arange, zeros/ones of a computed shape, expand."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(4, 8, 3, padding=1)
        self.conv2 = torch.nn.Conv2d(4, 4, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n, _, h, w = x.shape
        y = self.conv(x)
        y = y.view(n, y.size(1) // 2, 2, h, w).sum(2)  # Shape/Gather/Div -> Reshape to 5-D and back
        pos = torch.arange(w, dtype=torch.float32) / w  # Range over a folded bound
        mask = torch.ones(n, 1, h, w) * (pos > 0.5).float()  # ConstantOfShape, comparisons, Cast
        y = self.conv2(y * mask + pos.view(1, 1, 1, w).expand(n, 1, h, w))
        flat = y.flatten(1)
        return flat.view(flat.size(0), -1, w), y.reshape(y.shape[0], y.shape[1] * y.shape[2], -1)


def _export(module: torch.nn.Module, path: Any, x: torch.Tensor, dynamo: bool, **kwargs: Any) -> str:
    quiet = contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO())
    with warnings.catch_warnings(), quiet[0], quiet[1]:
        warnings.simplefilter("ignore")
        if dynamo:
            torch.onnx.export(module.eval(), (x,), str(path), dynamo=True, external_data=False, **kwargs)
        else:
            torch.onnx.export(module.eval(), (x,), str(path), dynamo=False, input_names=["x"], opset_version=17,
                              **kwargs)
    return str(path)


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, str]:
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("fold_exports")
    shuffle, arithmetic = ShuffleNetLike(), ShapeArithmetic()
    x16, x8 = torch.randn(1, 3, 16, 16), torch.randn(1, 4, 8, 8)
    batch, dim = {"x": {0: "batch"}}, torch.export.Dim
    return {
        "shuffle": _export(shuffle, folder / "shuffle.onnx", x16, dynamo=False),
        "shuffle_dynamic": _export(shuffle, folder / "shuffle_dyn.onnx", x16, dynamo=False,
                                   dynamic_axes={"x": {0: "batch", 2: "h", 3: "w"}}),
        "arithmetic": _export(arithmetic, folder / "arith.onnx", x8, dynamo=False),
        "arithmetic_dynamic": _export(arithmetic, folder / "arith_dyn.onnx", x8, dynamo=False, dynamic_axes=batch),
        "shuffle_dynamo": _export(shuffle, folder / "shuffle_dynamo.onnx", torch.randn(2, 3, 16, 16), dynamo=True,
                                  dynamic_shapes={"x": {0: dim("batch"), 2: dim("h", min=4), 3: dim("w", min=4)}}),
    }


def folded(model: Any, input_shapes: dict[str, tuple[int, ...]] | None = None, **kwargs: Any) -> FoldResult:
    """What lint() folds: load, set the input shapes, validate, index, fold."""
    loaded = load_model(model)
    if input_shapes:
        set_input_shapes(loaded, input_shapes)
    inferred, _ = validate(loaded)
    return fold_constants(GraphIndex.build(loaded.model, inferred), loaded.model, **kwargs)


def _session(model: onnx.ModelProto, every_tensor: bool = False) -> ort.InferenceSession:
    if every_tensor:  # every node output as a graph output: the shapes onnxruntime really produces
        copy = onnx.ModelProto()
        copy.CopyFrom(model)
        have = {o.name for o in copy.graph.output}
        copy.graph.output.extend(onnx.ValueInfoProto(name=t) for n in copy.graph.node for t in n.output
                                 if t and t not in have)
        model = copy
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # run the graph as written
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def _feeds(model: onnx.ModelProto, shapes: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    weights = {t.name for t in model.graph.initializer}
    return {vi.name: rng.standard_normal(shapes[vi.name]).astype(np.float32)
            for vi in model.graph.input if vi.name not in weights}


def _assert_same_outputs_and_true_shapes(path: str, shape: tuple[int, ...]) -> FoldResult:
    """The folded graph's outputs equal the exported graph's, and its static shapes are onnxruntime's."""
    original = onnx.load(path)
    result = folded(original, {"x": shape})
    assert result.folded, "nothing folded"
    feeds = _feeds(original, {"x": shape})
    want = _session(original).run(None, feeds)
    got = _session(result.model).run(None, feeds)
    assert len(want) == len(got)
    for a, b in zip(want, got, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    session = _session(result.model, every_tensor=True)
    actual = dict(zip([o.name for o in session.get_outputs()], session.run(None, feeds), strict=True))
    checked = 0
    for name, array in actual.items():
        info = result.index.tensor(name)
        if info.static:
            assert tuple(info.shape) == array.shape, name
            checked += 1
    node_outputs = [t for n in result.model.graph.node for t in n.output if t]
    assert checked == len(node_outputs), "every tensor of the folded graph has a static shape"
    return result


@pytest.mark.parametrize("name", ["shuffle", "arithmetic"])
def test_the_folded_graph_computes_the_same_and_its_shapes_are_the_real_ones(exports, name):
    shape = (1, 3, 16, 16) if name == "shuffle" else (1, 4, 8, 8)
    result = _assert_same_outputs_and_true_shapes(exports[name], shape)
    ops = {result.index.nodes[i].op_type for i in range(len(result.index.nodes))}
    assert not ops & {"Shape", "Gather", "Unsqueeze", "Div"}, ops  # the shape arithmetic is gone
    assert result.passes <= MAX_PASSES


@pytest.mark.parametrize("name", ["shuffle_dynamic", "arithmetic_dynamic"])
def test_dynamic_exports_fold_once_the_input_shape_is_set(exports, name):
    shape = (1, 3, 16, 16) if name.startswith("shuffle") else (1, 4, 8, 8)
    _assert_same_outputs_and_true_shapes(exports[name], shape)
    _assert_same_outputs_and_true_shapes(exports[name], (2, *shape[1:]))  # another batch folds to other values


def _shp001_on_convs(report: Any) -> int:
    return sum(1 for f in report.findings if f.rule == "SHP001" and f.op_type == "Conv")


def test_a_shufflenet_v2_like_network_gets_no_dynamic_shape_errors(exports):
    path = exports["shuffle"]
    unfolded = lint(path, fold=False)
    assert _shp001_on_convs(unfolded) > 0  # without folding the Shape chains hide every conv's shapes
    report = lint(path)
    assert not report.by_rule("SHP"), report_to_text(report)
    convs = sum(1 for n in onnx.load(path).graph.node if n.op_type == "Conv")
    assert convs == 1 + 4 * 3 + 1
    assert not [f for f in report.findings if f.op_type == "Conv"], report_to_text(report)
    assert report.summary.placement.dla >= convs  # every conv is judged, and judged DLA
    assert report.summary.folding is not None and report.summary.folding.nodes > 0
    assert report.summary.placement.folded >= report.summary.folding.nodes
    assert report.summary.nodes == len(onnx.load(path).graph.node)  # the graph as exported
    assert f"constant folding: {report.summary.folding.nodes} node(s) folded away" in render(report, "text")


def test_findings_keep_the_names_of_the_exported_nodes(exports):
    path = exports["shuffle"]
    exported = onnx.load(path).graph.node
    report = lint(path)
    located = [f for f in report.findings if f.node_index is not None]
    assert located
    for f in located:
        assert exported[f.node_index].name == f.node and exported[f.node_index].op_type == f.op_type
    # the 5-D channel shuffle is still reported on the exporter's Transpose and Reshape nodes
    assert {f.op_type for f in report.by_rule("LIM108")} >= {"Transpose", "Reshape"}


def test_genuinely_dynamic_inputs_stay_dynamic_until_the_input_shape_is_set(exports):
    for name, shape in (("shuffle_dynamic", (1, 3, 16, 16)), ("shuffle_dynamo", (1, 3, 16, 16))):
        dynamic = lint(exports[name])
        assert dynamic.by_rule("SHP001") and _shp001_on_convs(dynamic) > 0, name
        fixed = lint(exports[name], input_shapes={"x": shape})
        assert not fixed.by_rule("SHP"), report_to_text(fixed)
        assert fixed.summary.input_shapes == {"x": shape}


def test_the_dynamo_export_with_dynamic_dims_folds_the_same_way(exports):
    exported = onnx.load(exports["shuffle_dynamo"])
    assert "Shape" in {n.op_type for n in exported.graph.node}  # dynamic H, W: the shuffle reads them at run time
    for shape in ((1, 3, 16, 16), (2, 3, 8, 12)):
        result = _assert_same_outputs_and_true_shapes(exports["shuffle_dynamo"], shape)
        assert "Shape" not in {n.op_type for n in result.model.graph.node}


# -- hand-built graphs --------------------------------------------------------------------------------------

OPSET = 17


def _model(nodes: list[Any], inputs: list[Any], outputs: list[str], inits: list[Any] = (), opset: int = OPSET,
           ir_version: int = 8) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, "g", inputs, [helper.make_tensor_value_info(o, 0, None) for o in outputs],
                              list(inits))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="tests")
    model.ir_version = ir_version
    done = onnx.shape_inference.infer_shapes(model, data_prop=True).graph
    inferred = {vi.name: vi for vi in list(done.value_info) + list(done.output)}
    del model.graph.output[:]  # the outputs' types as onnx infers them (the checker wants a type)
    model.graph.output.extend(inferred[name] for name in outputs)
    return model


def _int(name: str, value: Any) -> Any:
    return numpy_helper.from_array(np.asarray(value, np.int64), name)


def _view_chain(batch: int | str = 1) -> onnx.ModelProto:
    """x -> Conv -> y.view(n, c // 2, 2 * h, w) through Shape/Gather/Div/Unsqueeze/Mul/Concat -> Relu -> Conv."""
    x = helper.make_tensor_value_info("x", 1, [batch, 4, 8, 8])
    w = numpy_helper.from_array(np.full((8, 4, 3, 3), 0.01, np.float32), "w")
    w2 = numpy_helper.from_array(np.full((4, 4, 1, 1), 0.1, np.float32), "w2")
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["y"], name="conv", pads=[1, 1, 1, 1]),
        helper.make_node("Shape", ["y"], ["s"], name="shape"),
        helper.make_node("Gather", ["s", "i0"], ["n"], name="take_n", axis=0),
        helper.make_node("Gather", ["s", "i1"], ["c"], name="take_c", axis=0),
        helper.make_node("Shape", ["y"], ["hw"], name="shape_hw", start=-2),  # opset 15's start/end
        helper.make_node("Div", ["c", "two"], ["half"], name="halve"),  # integer Div: onnx's data propagation stops
        helper.make_node("Unsqueeze", ["n", "ax0"], ["n1"], name="unsq_n"),
        helper.make_node("Unsqueeze", ["half", "ax0"], ["half1"], name="unsq_half"),
        helper.make_node("Mul", ["hw", "two_one"], ["hw2"], name="double_h"),
        helper.make_node("Concat", ["n1", "half1", "hw2"], ["shape4"], name="cat_shape", axis=0),
        helper.make_node("Reshape", ["y", "shape4"], ["y4"], name="view"),
        helper.make_node("Relu", ["y4"], ["r"]),  # unnamed: "<Relu#11>" before and after folding
        helper.make_node("Conv", ["r", "w2"], ["out"], name="conv2"),
    ]
    inits = [w, w2, _int("i0", 0), _int("i1", 1), _int("two", 2), _int("ax0", [0]), _int("two_one", [2, 1])]
    return _model(nodes, [x], ["out"], inits)


def test_a_view_chain_folds_and_the_convs_after_it_are_static():
    model = _view_chain()
    unfolded = lint(model, fold=False)
    assert {f.node for f in unfolded.by_rule("SHP")} >= {"conv2", "<Relu#11>"}  # today's false positives
    report = lint(model)
    assert report.findings == (), report_to_text(report)
    assert report.summary.folding.nodes == 9 and report.summary.folding.passes == 2
    assert report.summary.placement.model_dump() == {"dla": 4, "gpu": 0, "folded": 9, "passthrough": 0}
    result = folded(model)
    assert [result.index.names[i] for i in range(len(result.index.nodes))] == ["conv", "view", "<Relu#11>", "conv2"]
    assert [result.index.original_index(i) for i in range(4)] == [0, 10, 11, 12]
    assert result.index.value("shape4").tolist() == [1, 4, 16, 8]
    assert result.index.tensor("out").shape == (1, 4, 16, 8)
    assert model.graph.node[1].name == "shape" and len(model.graph.node) == 13  # the input is never mutated
    feeds = _feeds(model, {"x": (1, 4, 8, 8)})
    np.testing.assert_allclose(_session(result.model).run(None, feeds)[0], _session(model).run(None, feeds)[0])


def test_findings_on_remaining_nodes_carry_their_exported_index():
    model = _view_chain()
    model.graph.node[11].op_type = "Neg"  # no DLA layer: OPS001 on the unnamed node after the folded chain
    (finding,) = lint(model).by_rule("OPS001")
    assert (finding.node, finding.node_index, finding.op_type) == ("<Neg#11>", 11, "Neg")


def test_a_dynamic_batch_keeps_its_shp001_and_the_shape_chain_stays():
    model = _view_chain(batch="N")
    report = lint(model)
    assert {"conv", "conv2"} <= {f.node for f in report.by_rule("SHP001")}
    assert report.by_rule("OPS001")  # Shape of a run-time shape cannot fold: TensorRT computes it at run time
    fixed = lint(model, input_shapes={"x": (1, 4, 8, 8)})
    assert fixed.findings == (), report_to_text(fixed)
    assert fixed.summary.input_shapes == {"x": (1, 4, 8, 8)}


def test_large_constants_are_never_materialised_but_the_shape_arithmetic_still_folds(monkeypatch):
    evaluated: list[tuple[str, int]] = []
    real = fold_module._evaluate

    def spy(node, feeds, *context):
        evaluated.append((node.op_type, max(np.asarray(v).size for v in feeds.values())))
        out = real(node, feeds, *context)
        evaluated.append((node.op_type, max(np.asarray(v).size for v in out or [np.zeros(0)])))
        return out

    monkeypatch.setattr(fold_module, "_evaluate", spy)
    big = [1, 16, 32, 32]  # 16384 elements > SMALL_CONSTANT
    assert np.prod(big) > SMALL_CONSTANT
    x = helper.make_tensor_value_info("x", 1, big)
    weight = numpy_helper.from_array(np.zeros((64, 16, 3, 3), np.float32), "weight")  # 9216 elements
    nodes = [
        helper.make_node("ConstantOfShape", ["big_shape"], ["ones"], name="make_ones",
                         value=numpy_helper.from_array(np.array([1.0], np.float32))),
        helper.make_node("Add", ["x", "ones"], ["y"], name="add_ones"),
        helper.make_node("Shape", ["ones"], ["s"], name="shape_of_large"),  # folds: the shape is static
        helper.make_node("ReduceProd", ["s"], ["count"], name="count", keepdims=1),
        helper.make_node("Div", ["count", "sixteen"], ["rows"], name="rows"),
        helper.make_node("Concat", ["rows", "sixteen"], ["flat"], name="flat_shape", axis=0),
        helper.make_node("Reshape", ["y", "flat"], ["y2"], name="flatten"),
        helper.make_node("Transpose", ["weight"], ["wt"], name="transpose_w", perm=[1, 0, 2, 3]),  # large, constant
        helper.make_node("Shape", ["wt"], ["ws"], name="shape_of_wt"),
    ]
    model = _model(nodes, [x], ["y2", "ws"], [weight, _int("big_shape", big), _int("sixteen", [16])])
    result = folded(model)
    names = result.index.names
    left = {names[i] for i in range(len(result.index.nodes))}
    assert {"make_ones", "add_ones", "flatten", "transpose_w", "shape_of_wt"} <= left  # ws is a graph output
    assert {"shape_of_large", "count", "rows", "flat_shape"}.isdisjoint(left)
    assert {model.graph.node[i].name for i in result.large} == {"make_ones", "transpose_w"}
    assert result.index.value("flat").tolist() == [1024, 16]
    assert result.index.tensor("y2").shape == (1024, 16)
    assert evaluated and max(size for _, size in evaluated) <= SMALL_CONSTANT
    assert "ConstantOfShape" not in {op for op, _ in evaluated} and "Transpose" not in {op for op, _ in evaluated}
    report = lint(model)
    assert report.summary.folding.left_large == 2
    # ConstantOfShape and Transpose of a weight are build-time constants: placed as folded, not as layers
    assert not [f for f in report.findings if f.node in ("make_ones", "transpose_w")], report_to_text(report)


def test_q_dq_and_ops_the_parser_cannot_import_are_not_folded():
    x = helper.make_tensor_value_info("x", 1, [1, 4, 8, 8])
    nodes = [
        helper.make_node("DequantizeLinear", ["w8", "ws"], ["w"], name="w_dq"),
        helper.make_node("Conv", ["x", "w"], ["y"], name="conv"),
        helper.make_node("BitwiseAnd", ["m1", "m2"], ["m"], name="bits"),  # not in TensorRT 10.0-10.7's parser
        helper.make_node("Cast", ["m"], ["mf"], name="cast_m", to=1),
        helper.make_node("Add", ["y", "mf"], ["out"], name="add"),
    ]
    inits = [numpy_helper.from_array(np.ones((4, 4, 1, 1), np.int8), "w8"),
             numpy_helper.from_array(np.array(0.1, np.float32), "ws"), _int("m1", [3]), _int("m2", [1])]
    model = _model(nodes, [x], ["out"], inits, opset=18)
    result = folded(model, keep=lambda node: node.op_type == "BitwiseAnd")
    assert {result.index.names[i] for i in range(len(result.index.nodes))} == {"w_dq", "conv", "bits", "cast_m", "add"}
    assert result.failed == () and result.folded == ()
    report = lint(model)
    assert report.summary.folding.nodes == 0
    assert [(f.rule, f.node) for f in report.by_rule("OPS002")] == [("OPS002", "bits")]


def test_a_folded_value_that_is_a_graph_output_keeps_its_node():
    x = helper.make_tensor_value_info("x", 1, [1, 4, 8, 8])
    nodes = [helper.make_node("Relu", ["x"], ["y"], name="relu"),
             helper.make_node("Shape", ["y"], ["s"], name="shape"),
             helper.make_node("Cast", ["s"], ["sf"], name="cast", to=1)]
    model = _model(nodes, [x], ["y", "sf"])
    result = folded(model)
    assert [result.index.names[i] for i in range(len(result.index.nodes))] == ["relu", "cast"]
    assert result.index.folded == [False, True]
    np.testing.assert_array_equal(_session(result.model).run(None, _feeds(model, {"x": (1, 4, 8, 8)}))[1],
                                  [1, 4, 8, 8])


def test_old_ir_versions_get_their_new_initializers_as_inputs_and_the_summary_round_trips():
    model = _view_chain()
    model.ir_version = 3
    for t in model.graph.initializer:
        model.graph.input.append(helper.make_tensor_value_info(t.name, t.data_type, list(t.dims)))
    result = folded(model)
    declared = {vi.name for vi in result.model.graph.input}
    assert {t.name for t in result.model.graph.initializer} <= declared
    report = lint(model, input_shapes={"x": (1, 4, 8, 8)})
    summary = json.loads(render(report, "json"))["summary"]
    assert summary["folding"]["nodes"] == 9 and summary["input_shapes"] == {"x": [1, 4, 8, 8]}
    assert LintSummary.model_validate_json(json.dumps(summary)) == report.summary


def test_values_read_inside_if_branches_stay_defined():
    x = helper.make_tensor_value_info("x", 1, [1, 4, 8, 8])
    flag = helper.make_tensor_value_info("flag", 9, [])
    branch_out = [helper.make_tensor_value_info("b", 1, [4])]
    then_branch = helper.make_graph([helper.make_node("Identity", ["sf"], ["b"])], "then", [], branch_out)
    else_branch = helper.make_graph([helper.make_node("Neg", ["sf"], ["b"])], "else", [], branch_out)
    nodes = [helper.make_node("Shape", ["x"], ["s"], name="shape"),
             helper.make_node("Cast", ["s"], ["sf"], name="cast", to=1),  # read only inside the branches
             helper.make_node("If", ["flag"], ["out"], name="branch", then_branch=then_branch,
                              else_branch=else_branch)]
    model = _model(nodes, [x, flag], ["out"])
    result = folded(model)
    assert [result.index.names[i] for i in range(len(result.index.nodes))] == ["branch"]
    assert "sf" in {t.name for t in result.model.graph.initializer}
    for value in (True, False):
        feeds = {"x": np.zeros((1, 4, 8, 8), np.float32), "flag": np.array(value)}
        np.testing.assert_array_equal(_session(result.model).run(None, feeds)[0], _session(model).run(None, feeds)[0])


def _old_opset_view(opset: int) -> onnx.ModelProto:
    """x.view(1, c // 2, -1, 8) at an old opset: Shape -> Gather -> Div -> Unsqueeze with an `axes` attribute
    (Unsqueeze-11) -> Concat -> Reshape -> Relu; below opset 11 the halved channel count also passes a Clip
    with `min`/`max` attributes (Clip-6), as the old exporters wrote size clamps."""
    x = helper.make_tensor_value_info("x", 1, [1, 4, 8, 8])
    nodes = [
        helper.make_node("Shape", ["x"], ["s"], name="shape"),
        helper.make_node("Gather", ["s", "i1"], ["c"], name="take_c", axis=0),
        helper.make_node("Div", ["c", "two"], ["half"], name="halve"),
    ]
    if opset < 11:
        nodes += [helper.make_node("Cast", ["half"], ["half_f"], name="to_float", to=1),
                  helper.make_node("Clip", ["half_f"], ["half_c"], name="clamp", min=1.0, max=64.0),
                  helper.make_node("Cast", ["half_c"], ["half_i"], name="to_int", to=7)]
    nodes += [
        helper.make_node("Unsqueeze", ["half_i" if opset < 11 else "half"], ["half1"], name="unsq", axes=[0]),
        helper.make_node("Concat", ["one", "half1", "rest"], ["shape4"], name="cat_shape", axis=0),
        helper.make_node("Reshape", ["x", "shape4"], ["y"], name="view"),
        helper.make_node("Relu", ["y"], ["out"], name="relu"),
    ]
    inits = [_int("i1", 1), _int("two", 2), _int("one", [1]), _int("rest", [-1, 8])]
    return _model(nodes, [x], ["out"], inits, opset=opset, ir_version=6 if opset >= 11 else 5)


@pytest.mark.parametrize("opset", [11, 10])
def test_nodes_fold_at_the_opset_the_model_imports(opset):
    """Unsqueeze-11 takes `axes` as an attribute and Clip-6 `min`/`max`: invalid at the newest opset, so each
    node is evaluated inside a model carrying the model's own opset_import and IR version."""
    model = _old_opset_view(opset)
    assert lint(model, fold=False).by_rule("SHP001")  # the Div stops onnx's data propagation: Reshape is dynamic
    report = lint(model)
    assert report.summary.folding is not None and report.summary.folding.nodes > 0, report_to_text(report)
    assert report.summary.folding.left_unevaluated == 0
    assert not report.by_rule("SHP001"), report_to_text(report)
    result = folded(model)
    left = {result.index.names[i] for i in range(len(result.index.nodes))}
    assert left == {"view", "relu"} and result.failed == ()
    assert result.index.value("shape4").tolist() == [1, 2, -1, 8]
    assert result.index.tensor("out").shape == (1, 2, 16, 8)
    feeds = _feeds(model, {"x": (1, 4, 8, 8)})
    want, got = _session(model).run(None, feeds)[0], _session(result.model).run(None, feeds)[0]
    assert got.shape == want.shape == (1, 2, 16, 8)
    np.testing.assert_array_equal(got, want)
