"""`--input-shape NAME:1x3x640x640` / `lint(input_shapes=...)`: the dynamic dims of graph inputs are set
before anything runs; anything that does not fit the model is a usage error (exit 2, one line)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import onnx
import pytest

from constraints import ModelInputError, lint
from constraints.cli import main
from constraints.formats import render
from constraints.loader import parse_input_shape

OPSET = 17


@pytest.fixture
def dynamic(builder):
    """images [N, 4, H, W] and mask [N, 1, H, W] -> Conv -> Mul: every dim but C symbolic."""
    b = builder(opset=OPSET)
    x = b.input("images", ["N", 4, "H", "W"])
    m = b.input("mask", ["N", 1, "H", "W"])
    y = b.node("Conv", [x, b.weight("w", (8, 4, 3, 3))], "y", name="conv", pads=[1, 1, 1, 1])
    b.node("Mul", [y, m], "out", name="masked")
    return b.output("out").build()


@pytest.fixture
def model_path(tmp_path, dynamic):
    path = tmp_path / "dynamic.onnx"
    onnx.save(dynamic, path)
    return str(path)


def test_static_input_shapes_remove_the_dynamic_shape_errors(dynamic):
    before = lint(dynamic)
    assert {f.node for f in before.by_rule("SHP001")} >= {"conv", "masked", ""}
    shapes = {"images": (1, 4, 16, 16), "mask": (1, 1, 16, 16)}
    report = lint(dynamic, input_shapes=shapes)
    assert report.verdict == "pass" and not report.by_rule("SHP"), render(report, "text")
    assert report.summary.input_shapes == shapes
    assert render(report, "text").rstrip().endswith("; input shapes images:1x4x16x16,mask:1x1x16x16")
    assert json.loads(render(report, "json"))["summary"]["input_shapes"] == {
        "images": [1, 4, 16, 16], "mask": [1, 1, 16, 16]}
    sarif = json.loads(render(report, "sarif"))["runs"][0]["properties"]["summary"]
    assert sarif["input_shapes"]["mask"] == [1, 1, 16, 16]
    dims = [d.dim_param for d in dynamic.graph.input[0].type.tensor_type.shape.dim]
    assert dims == ["N", "", "H", "W"]  # the caller's ModelProto is never mutated


def test_an_input_left_out_stays_dynamic(dynamic):
    report = lint(dynamic, input_shapes={"images": (1, 4, 16, 16)})
    boundary = {f.message for f in report.by_rule("SHP001") if not f.node}
    assert "graph input 'mask' has dynamic shape [N, 1, H, W]" in boundary
    assert not [m for m in boundary if "'images'" in m]
    assert report.summary.input_shapes == {"images": (1, 4, 16, 16)}


def test_shapes_are_set_before_the_checker_and_shape_inference(builder):
    b = builder(opset=OPSET)
    x = b.input("x", ["N", 4, 8, 8])
    b.node("Add", [x, b.weight("bias", (3, 4, 8, 8))], "y", name="add")
    model = b.output("y").build()
    assert lint(model, input_shapes={"x": (3, 4, 8, 8)}).summary.shape_inference == "ok"
    report = lint(model, input_shapes={"x": (2, 4, 8, 8)})  # a batch of 2 does not broadcast with 3
    assert report.summary.shape_inference == "failed"
    assert "Incompatible dimensions" in report.by_rule("MOD002")[0].message


def test_an_input_of_unknown_rank_takes_any_shape(builder):
    b = builder(opset=OPSET)
    b.node("Relu", [b.input("x", None)], "y", name="relu")
    model = b.output("y").build(infer=False)
    model.graph.output[0].type.tensor_type.elem_type = 1
    report = lint(model, input_shapes={"x": (1, 4, 8, 8)})
    assert not report.by_rule("SHP"), render(report, "text")


@pytest.mark.parametrize(("shapes", "message"), [
    ({"image": (1, 4, 16, 16)}, "'image' is not a graph input of g (did you mean 'images'?)"),
    ({"zzz": (1, 4, 16, 16)}, "'zzz' is not a graph input of g (its inputs: 'images', 'mask')"),
    ({"w": (8, 4, 3, 3)}, "'w' is not a graph input"),  # an initializer is a weight, not an input
    ({"images": (1, 4, 16)}, "input shape images:1x4x16 has rank 3; graph input 'images' has rank 4 [N, 4, H, W]"),
    ({"images": (1, 3, 16, 16)}, "dim 1 of graph input 'images' [N, 4, H, W] is static 4, not 3"),
    ({"images": (1, 4, 16, 16), "mask": (2, 1, 16, 16)},
     "dim 0 of graph input 'mask' is 'N', which 'images' dim 0 sets to 1, not 2"),
    ("images:1x4x16x16", "input_shapes must map input names to shapes"),
    ({"images": (1, "4", 16, 16)}, "is not a name and a non-empty sequence of positive ints"),
    ({"images": ()}, "is not a name and a non-empty sequence of positive ints"),
    ({"images": (True, 4, 16, 16)}, "is not a name and a non-empty sequence of positive ints"),
    ({"images": (0, 4, 16, 16)}, "is not a name and a non-empty sequence of positive ints"),
    ({"images": 5}, "is not a name and a non-empty sequence of positive ints"),
])
def test_shapes_that_do_not_fit_the_model_are_refused_with_one_line(dynamic, shapes, message):
    with pytest.raises(ModelInputError) as caught:
        lint(dynamic, input_shapes=shapes)
    text = str(caught.value)
    assert message in text and "\n" not in text


def test_every_problem_is_named_in_the_one_line(dynamic):
    with pytest.raises(ModelInputError) as caught:
        lint(dynamic, input_shapes={"imagse": (1, 4, 16, 16), "mask": (1, 1, 16)})
    text = str(caught.value)
    assert "'imagse' is not a graph input" in text and "(did you mean 'images'?)" in text
    assert "; input shape mask:1x1x16 has rank 3" in text


def test_the_trtexec_syntax():
    assert parse_input_shape("images:1x3x640x640") == {"images": (1, 3, 640, 640)}
    assert parse_input_shape("a:1x3,b:2") == {"a": (1, 3), "b": (2,)}
    assert parse_input_shape("'input:0':1x3x224x224") == {"input:0": (1, 3, 224, 224)}
    assert parse_input_shape("input:0:4x4") == {"input:0": (4, 4)}  # the dims follow the last colon
    for bad in ("images", "images:", ":1x3", "x:1x3xfoo", "x:0x3", "x:1x-3", "x:1,y", "x:1x²", "x:1x3x"):
        with pytest.raises(ValueError, match="malformed input shape"):
            parse_input_shape(bad)
    with pytest.raises(ValueError, match="given twice: 1x3 and 1x4"):
        parse_input_shape("x:1x3,x:1x4")


def test_the_cli_sets_shapes_and_reports_them(model_path, capsys):
    assert main([model_path]) == 1
    capsys.readouterr()
    argv = [model_path, "--input-shape", "images:1x4x16x16", "--input-shape", "mask:1x1x16x16"]
    assert main(argv) == 0
    assert capsys.readouterr().out.rstrip().endswith("input shapes images:1x4x16x16,mask:1x1x16x16")
    assert main([model_path, "--input-shape", "images:1x4x16x16,mask:1x1x16x16", "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out)["summary"]["input_shapes"]["images"] == [1, 4, 16, 16]
    # the same shape twice is fine
    assert main([*argv, "--input-shape", "mask:1x1x16x16"]) == 0


@pytest.mark.parametrize(("args", "message"), [
    (["--input-shape", "imagess:1x4x16x16"], "(did you mean 'images'?)"),
    (["--input-shape", "images:1x4x16"], "has rank 3; graph input 'images' has rank 4"),
    (["--input-shape", "images:2x3x16x16"], "is static 4, not 3"),
    (["--input-shape", "images:1x4x16x16", "--input-shape", "mask:2x1x16x16"], "'N', which 'images' dim 0 sets to 1"),
    (["--input-shape", "images"], "argument --input-shape: malformed input shape 'images'"),
    (["--input-shape", "images:1x4xHx16"], "malformed input shape"),
    (["--input-shape", "images:"], "malformed input shape"),
    (["--input-shape"], "expected one argument"),
    (["--input-shape", "images:1x4x16x16", "--input-shape", "images:1x4x32x32"],
     "argument --input-shape: 'images' given twice: 1x4x16x16 and 1x4x32x32"),
])
def test_usage_errors_exit_2_with_one_line(model_path, capsys, args, message):
    assert main([model_path, *args]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert captured.out == "" and "\n" not in err and "Traceback" not in err, err
    assert err.startswith("tp-lint: error: ") and message in err, err


def test_a_real_process_gets_exit_2_and_one_line(model_path):
    for bad in ("imgs:1x4x16x16", "images:1x4"):
        proc = subprocess.run([sys.executable, "-m", "constraints", model_path, "--input-shape", bad],
                              capture_output=True, text=True, timeout=120, check=False)
        assert proc.returncode == 2 and proc.stdout == ""
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr, proc.stderr
    ok = subprocess.run([sys.executable, "-m", "constraints", model_path, "--input-shape",
                         "images:1x4x16x16,mask:1x1x16x16"], capture_output=True, text=True, timeout=120, check=False)
    assert ok.returncode == 0, ok.stdout + ok.stderr


# -- Paddle2ONNX's dynamic dims: dim_value -1 and anonymous '?' -------------------------------------------
PADDLE_CLS = "/root/.cache/tp-plugin/lint-corpus/models/ppocr-v2-cls.onnx"  # benchmarks/bench_lint_corpus.py


@pytest.fixture
def paddle_like(builder):
    """A classifier marked the way Paddle2ONNX marks PP-OCR's (ppocr-v2-cls.onnx: input x [-1, 3, '?', '?'],
    output [-1, 2]): the batch a dim_value -1, H and W both dim_param '?', which name no symbol."""
    b = builder(opset=11)
    y = b.node("Conv", [b.input("x", [-1, 3, "?", "?"]), b.weight("w", (8, 3, 3, 3))], "y", name="conv",
               pads=[1, 1, 1, 1], strides=[2, 2])
    pooled = b.node("GlobalAveragePool", [b.node("Relu", [y], "r", name="relu")], "p", name="gap")
    flat = b.node("Flatten", [pooled], "f", name="flatten", axis=1)
    logits = b.node("Gemm", [flat, b.weight("fc", (8, 2))], "logits", name="fc")
    b.node("Softmax", [logits], "out", name="softmax", axis=1)
    return b.output("out").declare("out", [-1, 2]).build()


def _inferred_output_shapes(model, shapes):
    from constraints.loader import load_model, set_input_shapes, validate

    loaded = load_model(model)
    set_input_shapes(loaded, shapes)
    inferred, findings = validate(loaded)
    assert not findings and inferred is not None
    return {vi.name: tuple(d.dim_value if d.WhichOneof("value") == "dim_value" else None
                           for d in vi.type.tensor_type.shape.dim) for vi in inferred.graph.output}


def test_paddle_dynamic_dims_are_settable_and_match_onnxruntime(paddle_like):
    import numpy as np
    import onnxruntime as ort

    marks = [(d.WhichOneof("value"), d.dim_value, d.dim_param) for d in paddle_like.graph.input[0].type.tensor_type
             .shape.dim]
    assert marks == [("dim_value", -1, ""), ("dim_value", 3, ""), ("dim_param", 0, "?"), ("dim_param", 0, "?")]
    assert lint(paddle_like).by_rule("SHP001")
    shapes = {"x": (1, 3, 48, 192)}  # H != W: the two '?' are not one symbol
    report = lint(paddle_like, input_shapes=shapes)
    assert not report.by_rule("SHP") and not report.by_rule("MOD"), render(report, "text")
    assert report.summary.input_shapes == shapes and report.summary.shape_inference == "ok"
    session = ort.InferenceSession(paddle_like.SerializeToString(), providers=["CPUExecutionProvider"])
    for shape in ((1, 3, 48, 192), (2, 3, 32, 64)):
        (real,) = session.run(None, {"x": np.zeros(shape, np.float32)})
        assert _inferred_output_shapes(paddle_like, {"x": shape}) == {"out": real.shape}  # not the declared -1
    assert paddle_like.graph.output[0].type.tensor_type.shape.dim[0].dim_value == -1  # the caller's model


@pytest.mark.parametrize(("spec", "message"), [
    ("x:1x4x48x192", "dim 1 of graph input 'x' [-1, 3, ?, ?] is static 3, not 4"),
    ("x:1x3x48", "input shape x:1x3x48 has rank 3; graph input 'x' has rank 4 [-1, 3, ?, ?]"),
])
def test_a_static_dim_of_a_paddle_input_still_conflicts(paddle_like, tmp_path, capsys, spec, message):
    path = tmp_path / "cls.onnx"
    onnx.save(paddle_like, path)
    assert main([str(path), "--input-shape", spec]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert captured.out == "" and "\n" not in err and err.startswith("tp-lint: error: ") and message in err, err


def test_the_cli_lints_and_fixes_a_paddle_input(paddle_like, tmp_path, capsys):
    path, fixed = tmp_path / "cls.onnx", tmp_path / "cls.dla.onnx"
    onnx.save(paddle_like, path)
    assert main([str(path), "--input-shape", "x:1x3x48x192", "--format", "json"]) == 1  # GAP, Flatten, Gemm
    data = json.loads(capsys.readouterr().out)
    assert data["summary"]["input_shapes"] == {"x": [1, 3, 48, 192]}
    assert {f["node"] for f in data["findings"] if f["severity"] == "error"} == {"gap", "flatten", "softmax"}
    assert main([str(path), "--input-shape", "x:1x3x48x192", "--fix", "-o", str(fixed)]) in (0, 1)
    out = capsys.readouterr()
    assert "nothing written" not in out.out and "Traceback" not in out.err, out.out + out.err
    dims = [d.dim_value for d in onnx.load(str(fixed)).graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 3, 48, 192]
    assert main([str(path), "--fix", "-o", str(tmp_path / "none.onnx")]) == 2  # -1 is not a static dim
    err = capsys.readouterr().err
    assert "graph input 'x' has no static shape (-1x3x?x?)" in err and err.count("\n") == 1


@pytest.mark.skipif(not os.path.exists(PADDLE_CLS), reason="the lint corpus is not prepared")
def test_the_real_paddle_classifier_takes_its_input_shape(capsys):
    assert main([PADDLE_CLS, "--input-shape", "x:1x3x48x192", "--format", "json"]) == 1  # OPS001: real errors
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    assert captured.err == "" and data["summary"]["shape_inference"] == "ok"
    assert not [f for f in data["findings"] if f["rule"].startswith(("SHP", "MOD"))]
    assert data["summary"]["dla_share"] > 0.9 and data["summary"]["folding"]["nodes"] > 0
