"""Support tables: validation, citations, and a checked table of expected verdicts (from the tables' sources)."""

from __future__ import annotations

import copy
import json
from importlib import resources

import onnx
import pytest

from constraints import TargetError, list_targets, load_target
from constraints.catalog import RULES
from constraints.targets import CHECKS, parse_table

TARGETS = ("orin-dla-trt10", "orin-dla-trt8.6", "gpu-trt10")

# Expected op status per target, written from the tables' sources (NVIDIA's DLA layer restrictions [D1], the
# TensorRT headers [H], the DLA-SW op matrix [SW], the onnx-tensorrt operator matrix [OX]).
EXPECTED = {
    "orin-dla-trt10": {
        "native": "Conv ConvTranspose MaxPool AveragePool Relu Sigmoid Tanh LeakyRelu Clip PRelu Add Sub Mul Max "
                  "Min Sum Div BatchNormalization LRN Concat Softmax Resize Upsample Slice Split Reshape Transpose "
                  "Gemm MatMul Abs Cast",
        "unverified": "Pow GlobalMaxPool Sin Cos Atanh Equal Greater Less QuantizeLinear DequantizeLinear",
        "gpu": "GlobalAveragePool ReduceMean ReduceMax ReduceSum Expand Tile Pad Gather GatherElements GatherND "
               "ScatterND ScatterElements TopK ArgMax NonMaxSuppression NonZero Where Einsum LayerNormalization "
               "InstanceNormalization GroupNormalization GRU LSTM RNN Loop Scan If HardSwish HardSigmoid Elu Gelu "
               "Exp Log Sqrt Neg Flatten Squeeze Unsqueeze LogSoftmax DepthToSpace GridSample Mean "
               "GreaterOrEqual Not DeformConv",
        "unsupported": "Attention RMSNormalization RotaryEmbedding TensorScatter Unique StringNormalizer SequenceAt",
        "folded": "Constant ConstantOfShape Shape Size",
        "passthrough": "Identity Dropout",
    },
    "orin-dla-trt8.6": {
        "native": "Conv ConvTranspose MaxPool AveragePool Relu Sigmoid Tanh Clip Add Sub Mul Concat Softmax Resize "
                  "Slice Reshape Transpose Gemm MatMul BatchNormalization",
        "unverified": "Div GlobalMaxPool Sin Cos Atanh Greater Less",
        "gpu": "Pow Tile Pad Expand GlobalAveragePool LayerNormalization GRU ScatterND GridSample",
        "unsupported": "Attention Gelu Mish RMSNormalization DeformConv",
    },
    "gpu-trt10": {
        "native": "Conv ConvTranspose GRU LSTM Attention LayerNormalization ScatterND ScatterElements GridSample "
                  "TopK NonMaxSuppression Einsum Expand Tile Gelu RMSNormalization",
        "unsupported": "Unique StringNormalizer SequenceAt Det ConvInteger MatMulInteger Col2Im BitShift",
    },
}


def test_bundled_targets_validate():
    assert list_targets() == sorted(TARGETS)
    for name in TARGETS:
        table = load_target(name)
        assert table.name == name and table.table_version and table.opset_min == 9
        for entry in table.ops.values():
            assert entry.sources and all(tag in table.sources for tag in entry.sources)
            for limit in entry.limits:
                assert limit.rule in RULES and limit.check in CHECKS
                assert limit.sources and all(tag in table.sources for tag in limit.sources)


@pytest.mark.parametrize("name", TARGETS)
def test_expected_statuses(name):
    table = load_target(name)
    for status, ops in EXPECTED[name].items():
        for op in ops.split():
            assert table.op(op).status == status, f"{name}: {op} is {table.op(op).status}, expected {status}"


def test_policy_families_never_run_on_dla():
    for name in ("orin-dla-trt10", "orin-dla-trt8.6"):
        table = load_target(name)
        families = {op: e.family for op, e in table.ops.items() if e.family}
        assert {families[op] for op in ("GRU", "LSTM", "RNN", "Loop", "Scan")} == {"recurrent"}
        assert {families[op] for op in ("ScatterND", "ScatterElements", "Scatter")} == {"scatter"}
        assert all(table.ops[op].status in ("gpu", "unsupported") for op in families)
        conv = table.ops["Conv"]
        assert any(lim.check == "equal" and lim.params == {"fact": "spatial_dims", "value": 2} for lim in conv.limits)


def test_every_onnx_schema_gets_a_status_on_every_target():
    names = {s.name for s in onnx.defs.get_all_schemas_with_history() if s.domain in ("", "ai.onnx")}
    assert len(names) > 180
    for target in TARGETS:
        table = load_target(target)
        statuses = {table.op(op).status for op in names}
        assert statuses <= {"native", "unverified", "gpu", "unsupported", "folded", "passthrough"}


def _raw(name: str) -> dict:
    return json.loads(resources.files("constraints.tables").joinpath(f"{name}.json").read_text())


def test_invalid_tables_list_every_problem():
    data = _raw("orin-dla-trt10")
    bad = copy.deepcopy(data)
    bad["ops"]["Conv"]["limits"][1]["sources"] = ["NOPE"]
    bad["ops"]["Conv"]["limits"][2]["rule"] = "LIM999"
    bad["ops"]["Conv"]["limits"][3]["check"] = "magic"
    bad["ops"]["GRU"].pop("reason")
    bad["ops"]["Foo"] = {"layer": "x", "status": "native", "sources": ["D1"]}
    bad["extra"] = 1
    with pytest.raises(TargetError) as info:
        parse_table(bad, path="bad.json")
    text = str(info.value)
    for expected in ("unknown citation tag 'NOPE'", "unknown rule id 'LIM999'", "unknown check 'magic'",
                     "ops.GRU.reason", "ops.Foo: status 'native' but the op is not in parser.ops",
                     "extra: unknown key"):
        assert expected in text
    assert parse_table(data).name == "orin-dla-trt10"


def test_targets_by_path_and_unknown_names(tmp_path):
    path = tmp_path / "custom.json"
    data = _raw("gpu-trt10")
    data["target"] = "custom"
    path.write_text(json.dumps(data))
    assert load_target(str(path)).name == "custom"
    with pytest.raises(TargetError, match="available: gpu-trt10"):
        load_target("jetson-nano")
    with pytest.raises(TargetError, match="not found"):
        load_target(str(tmp_path / "missing.json"))
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(TargetError, match="cannot read"):
        load_target(str(tmp_path / "broken.json"))
