"""Corpora: every op type of onnx's node test cases gets a verdict per target; onnx's light CNNs."""

from __future__ import annotations

import collections
import glob
import os
import warnings

import numpy as np
import onnx
import pytest

from constraints import lint, load_target
from constraints.formats import report_to_text

TARGETS = ("orin-dla-trt10", "orin-dla-trt8.6", "gpu-trt10")
LIGHT = os.path.join(os.path.dirname(onnx.__file__), "backend", "test", "data", "light")


@pytest.fixture(scope="module")
def node_cases():
    """onnx's node test cases, built in memory (the wheel no longer ships them as files)."""
    from onnx.backend.test.case import node as node_tests

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        cases = node_tests.collect_testcases()
    return [c for c in cases if "expanded" not in c.name]


@pytest.fixture(scope="module")
def node_reports(node_cases):
    return {t: {c.name: lint(c.model, target=t) for c in node_cases} for t in TARGETS}


def test_every_node_test_op_type_gets_a_consistent_verdict(node_cases, node_reports):
    verdicts: dict[tuple[str, str], dict[str, str]] = collections.defaultdict(dict)
    for case in node_cases:
        for target in TARGETS:
            table = load_target(target)
            report = node_reports[target][case.name]
            assert report.verdict in ("pass", "fail")
            for i, node in enumerate(case.model.graph.node):
                domain = node.domain or "ai.onnx"
                status = table.op(node.op_type).status if domain == "ai.onnx" else "custom-domain"
                verdicts[(domain, node.op_type)][target] = status
                rules = {f.rule for f in report.findings if f.node_index == i}
                if status == "unsupported" or domain in ("ai.onnx.ml", "ai.onnx.preview.training"):
                    assert rules & {"OPS002", "MOD005"}, (case.name, target)
                elif status == "gpu" and table.is_dla:
                    assert rules & {"OPS001", "POL001", "POL002", "POL003", "POL004"}, (case.name, target)
                elif status in ("native", "unverified"):
                    assert not rules & {"OPS001", "OPS002", "MOD005"}, (case.name, target, rules)
    assert len(verdicts) >= 190
    assert all(len(v) == len(TARGETS) for v in verdicts.values())


# (case, target) -> (opset, verdict, error rules): worked out by hand from the tables' sources and the case's
# graph *at that opset*. onnx regenerates its node cases at newer opsets with its releases; `at_opset` lints each
# case at the opset its expectation was worked out for, and refuses when an op of the case changed its definition
# in between, so a new onnx can never silently change what an expectation checks.
EXPECTED_CASES = {
    ("test_lrn", "orin-dla-trt10"): (13, "pass", set()),  # 4-D input, size 3
    ("test_maxpool_2d_default", "orin-dla-trt10"): (22, "fail", {"MOD006"}),  # opset 22 > 20
    ("test_maxpool_2d_default", "gpu-trt10"): (22, "pass", set()),
    ("test_maxpool_with_argmax_2d_precomputed_pads", "gpu-trt10"): (22, "fail", {"LIM115"}),  # Indices output
    ("test_averagepool_1d_default", "gpu-trt10"): (22, "fail", {"LIM101"}),  # 2-D or 3-D pooling only
    # ScatterND-29 (onnx 1.24) is defined differently from the ScatterND-18 the parser knows: MOD006 is an error
    ("test_scatternd_max", "gpu-trt10"): (29, "fail", {"LIM114", "MOD006"}),  # reduction unsupported
    ("test_scatternd_max", "orin-dla-trt10"): (29, "fail", {"LIM114", "POL003", "MOD006"}),
    ("test_gru_defaults", "gpu-trt10"): (22, "pass", set()),
    ("test_gru_defaults", "orin-dla-trt10"): (22, "fail", {"MOD006", "POL002"}),
    ("test_attention_3d", "gpu-trt10"): (23, "pass", set()),
    ("test_attention_3d", "orin-dla-trt10"): (23, "fail", {"MOD006", "OPS002", "POL001"}),
    ("test_matmul_2d", "orin-dla-trt10"): (13, "fail", {"LIM111"}),  # activation x activation
    ("test_expand_dim_changed", "orin-dla-trt10"): (13, "fail", {"OPS001"}),
    ("test_tile", "orin-dla-trt10"): (13, "fail", {"OPS001"}),
    ("test_where_example", "orin-dla-trt10"): (16, "fail", {"OPS001"}),
    ("test_layer_normalization_4d_axis0", "orin-dla-trt10"): (17, "fail", {"OPS001"}),
    ("test_relu", "orin-dla-trt10"): (14, "fail", {"LIM108"}),  # 3-D input
    ("test_pow", "orin-dla-trt8.6"): (15, "fail", {"OPS001"}),  # Pow not DLA on TRT 8.x
    ("test_unique_not_sorted_without_axis", "gpu-trt10"): (28, "fail", {"MOD006", "OPS002"}),  # Unique-28 > 24
    ("test_concat_2d_axis_0", "gpu-trt10"): (13, "pass", set()),
}


def at_opset(case, opset: int) -> onnx.ModelProto:
    """`case`'s model with its default-domain opset set to `opset`, when that changes no node's definition."""
    model = onnx.ModelProto()
    model.CopyFrom(case.model)
    entry = next(o for o in model.opset_import if o.domain in ("", "ai.onnx"))
    for node in model.graph.node:
        now = onnx.defs.get_schema(node.op_type, entry.version, node.domain).since_version
        then = onnx.defs.get_schema(node.op_type, opset, node.domain).since_version
        assert now == then, (f"onnx {onnx.__version__} ships {case.name} at opset {entry.version}, where "
                             f"{node.op_type} is defined as of opset {now}; its expectation was worked out at "
                             f"opset {opset} ({node.op_type}-{then}): work it out again for the new definition")
    entry.version = opset
    return model


def test_checked_table_of_node_case_verdicts(node_cases):
    cases = {c.name: c for c in node_cases}
    for (name, target), (opset, verdict, errors) in EXPECTED_CASES.items():
        report = lint(at_opset(cases[name], opset), target=target)
        assert report.summary.opset == opset
        assert report.verdict == verdict, (name, target, report_to_text(report))
        assert {f.rule for f in report.errors} == errors, (name, target, report_to_text(report))


def test_at_opset_restamps_unchanged_ops_and_refuses_changed_ones(builder):
    """Relu has been Relu-14 since opset 14; ScatterND changed at opset 29 (onnx 1.24)."""
    from types import SimpleNamespace

    b = builder(opset=29)
    x = b.input("x", [1, 4, 8, 8])
    b.node("Relu", [x], "y", name="relu")
    relu = SimpleNamespace(name="relu_case", model=b.output("y").build())
    assert at_opset(relu, 14).opset_import[0].version == 14 and relu.model.opset_import[0].version == 29
    b = builder(opset=29)
    data = b.input("data", [4, 4])
    b.node("ScatterND", [data, b.init("idx", [[0], [2]], dtype="int64"), b.input("upd", [2, 4])], "out",
           name="scatter", reduction="max")
    scatter = SimpleNamespace(name="scatter_case", model=b.output("out").build())
    with pytest.raises(AssertionError, match="ScatterND-18"):
        at_opset(scatter, 18)


# light CNN -> error (rule, op_type) set on orin-dla-trt10 without fallback
LIGHT_ERRORS = {
    "light_bvlc_alexnet": {("LIM108", "Relu"), ("LIM108", "Softmax"), ("SHP004", "Gemm"), ("SHP004", "Reshape")},
    "light_densenet121": {("OPS001", "GlobalAveragePool")},
    "light_inception_v1": {("LIM108", "Softmax")},
    "light_inception_v2": {("LIM108", "Softmax")},
    "light_resnet50": {("LIM108", "Softmax")},
    "light_shufflenet": {("LIM108", "Softmax")},
    "light_squeezenet": {("OPS001", "GlobalAveragePool")},
    "light_vgg19": {("LIM108", "Relu"), ("LIM108", "Softmax"), ("SHP004", "Gemm"), ("SHP004", "Reshape")},
    "light_zfnet512": {("LIM108", "Relu"), ("LIM108", "Softmax"), ("SHP004", "Gemm"), ("SHP004", "Reshape")},
}


def test_light_cnns():
    paths = sorted(glob.glob(os.path.join(LIGHT, "light_*.onnx")))
    assert len(paths) == len(LIGHT_ERRORS)
    for path in paths:
        name = os.path.basename(path)[:-5]
        onnx.checker.check_model(path, full_check=True)  # the corpus itself is valid ONNX
        gpu = lint(path, target="gpu-trt10")
        assert gpu.findings == (), report_to_text(gpu)
        dla = lint(path)
        assert {(f.rule, f.op_type) for f in dla.errors} == LIGHT_ERRORS[name], report_to_text(dla)
        assert dla.summary.placement.folded > 0  # ConstantOfShape weights fold, they are not layers
        fallback = lint(path, allow_gpu_fallback=True)
        part = fallback.summary.partition
        if name == "light_shufflenet":
            # every channel shuffle reshapes to 5-D (DLA batch 3): a new DLA graph each time [D1]
            assert part.dla_subgraphs > 16 and fallback.by_rule("PRT001")
        else:
            assert fallback.verdict == "pass" and part.dla_subgraphs <= 3 and part.dla_share > 0.75
