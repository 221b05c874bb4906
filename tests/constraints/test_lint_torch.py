"""Fresh torch.onnx exports (dynamo exporter): a Conv2d/ConvGRU network passes; 3-D conv, GRU,
transformer (opset 20 and 23) and scatter_reduce fail and name their node."""

from __future__ import annotations

import contextlib
import io
import warnings

import pytest
import torch  # a project dependency; the linter itself (constraints/) never imports it

from constraints import lint
from constraints.formats import report_to_text


class ConvGRUNet(torch.nn.Module):
    """What the export helper's dense.onnx looks like: conv + BN + ReLU, a ConvGRU cell, k=s upsampling."""

    def __init__(self, c: int = 8) -> None:
        super().__init__()
        self.stem = torch.nn.Conv2d(3, c, 3, padding=1)
        self.bn = torch.nn.BatchNorm2d(c)
        self.gates = torch.nn.Conv2d(2 * c, 2 * c, 3, padding=1)
        self.cand = torch.nn.Conv2d(2 * c, c, 3, padding=1)
        self.up = torch.nn.ConvTranspose2d(c, 4, 2, stride=2)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = torch.relu(self.bn(self.stem(x)))
        z, r = torch.sigmoid(self.gates(torch.cat([y, h], dim=1))).chunk(2, dim=1)
        n = torch.tanh(self.cand(torch.cat([y, r * h], dim=1)))
        h2 = (1 - z) * h + z * n
        return torch.softmax(self.up(h2), dim=1), h2


class GRUNet(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.gru = torch.nn.GRU(8, 16, batch_first=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.gru(x)[0]


class ScatterMax(torch.nn.Module):
    def forward(self, values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return torch.zeros(1, 4, 16).scatter_reduce(2, index, values, reduce="amax")


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    folder = tmp_path_factory.mktemp("exports")
    transformer = torch.nn.TransformerEncoderLayer(16, 2, dim_feedforward=32, batch_first=True)
    specs = {
        "convgru": (ConvGRUNet(), (torch.randn(1, 3, 16, 16), torch.randn(1, 8, 16, 16)), None),
        "convgru17": (ConvGRUNet(), (torch.randn(1, 3, 16, 16), torch.randn(1, 8, 16, 16)), 17),
        "conv3d": (torch.nn.Conv3d(1, 4, 3), (torch.randn(1, 1, 6, 6, 6),), None),
        "gru": (GRUNet(), (torch.randn(1, 5, 8),), None),
        "transformer20": (transformer, (torch.randn(1, 5, 16),), 20),
        "transformer23": (transformer, (torch.randn(1, 5, 16),), 23),
        "scatter": (ScatterMax(), (torch.randn(1, 4, 8), torch.randint(0, 16, (1, 4, 8))), None),
    }
    paths = {}
    for name, (module, args, opset) in specs.items():
        path = folder / f"{name}.onnx"
        kwargs = {} if opset is None else {"opset_version": opset}
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.onnx.export(module.eval(), args, str(path), dynamo=True, external_data=False, **kwargs)
        paths[name] = str(path)
    return paths


def _errors(report):
    return {(f.rule, f.op_type) for f in report.errors}


def test_conv2d_convgru_network_passes(exports):
    report = lint(exports["convgru"])
    assert report.summary.opset == 20
    assert report.findings == (), report_to_text(report)
    assert report.summary.dla_share == 1.0
    assert lint(exports["convgru"], target="gpu-trt10").findings == ()
    assert _errors(lint(exports["convgru"], target="orin-dla-trt8.6")) == {("MOD006", "")}  # opset 20 > 17
    # opset 17 for TRT 8.6: the exporter's down-conversion may keep opset-18 attributes (Split
    # num_outputs), which onnx.checker rejects; the gate must report exactly what the checker says
    import onnx

    older = lint(exports["convgru17"], target="orin-dla-trt8.6")
    assert older.summary.opset == 17
    try:
        onnx.checker.check_model(exports["convgru17"])
    except onnx.checker.ValidationError as exc:
        assert [f.rule for f in older.errors] == ["MOD001"]
        assert str(exc).split("==>")[0].strip() in older.errors[0].message
    else:
        assert older.errors == (), report_to_text(older)


def test_conv3d_fails_naming_the_conv(exports):
    report = lint(exports["conv3d"])
    (finding,) = report.errors
    assert finding.rule == "LIM101" and finding.op_type == "Conv" and finding.node.startswith("node_")
    assert lint(exports["conv3d"], target="gpu-trt10").verdict == "pass"


def test_gru_fails_naming_the_gru(exports):
    report = lint(exports["gru"])
    gru = [f for f in report.errors if f.op_type == "GRU"]
    assert [f.rule for f in gru] == ["POL002"] and "unroll" in gru[0].hint and gru[0].node


@pytest.mark.parametrize("opset", [20, 23])
def test_transformer_encoder_layer_fails_on_attention(exports, opset):
    report = lint(exports[f"transformer{opset}"])
    assert report.summary.opset == opset
    attention = [f for f in report.errors if f.rule == "POL001"]
    assert attention and all(f.node for f in attention)
    if opset == 20:  # decomposed: MatMul -> Softmax -> MatMul between activations
        assert attention[0].op_type == "Softmax" and "->" in attention[0].actual
    else:  # fused ai.onnx Attention op, which TRT 10.0-10.7 cannot even parse
        assert attention[0].op_type == "Attention"
        assert ("OPS002", "Attention") in _errors(report) and ("MOD006", "") in _errors(report)
    assert lint(exports[f"transformer{opset}"], target="gpu-trt10").verdict == "pass"
    assert attention[0].module.startswith("self_attn")  # the PyTorch module, from the exporter's metadata


def test_scatter_reduce_fails_naming_the_scatter(exports):
    report = lint(exports["scatter"])
    assert _errors(report) == {("POL003", "ScatterElements")}
    assert lint(exports["scatter"], target="gpu-trt10").verdict == "pass"
