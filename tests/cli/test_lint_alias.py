"""`tp lint` is `tp-lint`: listed by `tp --help`, the same arguments, output and exit codes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from constraints.cli import main as tp_lint
from tp_plugin.cli.main import main

TP = Path(sys.executable).with_name("tp")


def _conv_model(path: Path, op: str) -> str:
    """A one-node 1x4x8x8 graph: a 3x3 Conv (passes the DLA table) or a stride-2 ConvTranspose (fails)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    attrs = {"pads": [1, 1, 1, 1]}
    out_shape = [1, 4, 8, 8]
    if op == "ConvTranspose":
        attrs.update(strides=[2, 2], output_padding=[1, 1])
        out_shape = [1, 4, 16, 16]
    weight = numpy_helper.from_array(np.full((4, 4, 3, 3), 0.01, np.float32), "w")
    graph = helper.make_graph([helper.make_node(op, ["x", "w"], ["y"], name="layer", **attrs)], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 8, 8])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, out_shape)], [weight])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="tests")
    model.ir_version = min(model.ir_version, 10)
    onnx.save(model, path)
    return str(path)


@pytest.mark.parametrize("op, code", [("Conv", 0), ("ConvTranspose", 1)])
def test_tp_lint_equals_tp_lint_script(tmp_path: Path, capsys: pytest.CaptureFixture[str], op: str,
                                       code: int) -> None:
    model = _conv_model(tmp_path / f"{op}.onnx", op)
    codes = []
    for argv in ([model], [model, "--format", "json"], [model, "--target", "orin-dla-trt8.6", "--select", "LIM"]):
        codes.append(tp_lint(argv))
        want = capsys.readouterr()
        assert main(["lint", *argv]) == codes[-1]
        got = capsys.readouterr()
        assert (got.out, got.err) == (want.out, want.err)
    assert codes == [code] * 3


def test_tp_lint_usage_errors_and_listings(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["lint"]) == 2
    assert "required: model" in capsys.readouterr().err
    assert main(["lint", "/no/such/model.onnx"]) == 2
    assert main(["lint", "--list-targets"]) == 0
    assert "orin-dla-trt10" in capsys.readouterr().out
    assert main(["lint", "--help"]) == 0
    assert "--allow-gpu-fallback" in capsys.readouterr().out


def test_help_lists_lint_and_the_console_script_runs_it() -> None:
    done = subprocess.run([str(TP), "--help"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "    lint " in done.stdout
    done = subprocess.run([str(TP), "lint", "--list-rules"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "LIM" in done.stdout
