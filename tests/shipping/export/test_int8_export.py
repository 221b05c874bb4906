"""INT8 (calibrated Q/DQ dense.onnx) and FP16 checks of the export, on tiny models.

Oracles: the Q/DQ graph's own scales (every group the DLA needs equal is equal, every Q/DQ is
symmetric signed INT8), the range file against those scales, onnxruntime's FP32 graph for the INT8
and FP16 outputs, and the manifest's records against what the checks measured.
"""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from tp_plugin.export import load_manifest
from tp_plugin.export.gate import PrecisionError, export
from tp_plugin.export.precision import compare_streams, fp16_copy
from tp_plugin.export.quantize import (
    RANGES_FILE,
    CalibrationError,
    CalibrationSpec,
    alignment_groups,
    calibration_streams,
    unquantize_boundary,
)

SPEC = dict(frames=4, sequence_length=4, data_preset="fast")
OPSET = [helper.make_opsetid("", 18)]  # the hand-built graphs are at the opset of our exports, not onnx's newest


def _scales(model: onnx.ModelProto) -> dict[str, float]:
    """Tensor name -> the scalar scale of the QuantizeLinear that quantizes it."""
    consts = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    out = {}
    for n in model.graph.node:
        if n.op_type == "QuantizeLinear":
            scale = consts[n.input[1]]
            if scale.size == 1:
                out[n.input[0]] = float(scale.reshape(-1)[0])
    return out


def _dq_scale(model: onnx.ModelProto, tensor: str) -> float | None:
    consts = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    for n in model.graph.node:
        if n.op_type == "DequantizeLinear" and n.output[0] == tensor and consts[n.input[1]].size == 1:
            return float(consts[n.input[1]].reshape(-1)[0])
    return None


@pytest.fixture(scope="module")
def int8_export(exported, tmp_path_factory):
    """(model, FP32 folder, INT8 folder) of tiny TimePillars."""
    model, fp32 = exported("timepillars")
    out = tmp_path_factory.mktemp("int8") / "tp-int8"
    export(model, out, preset="tiny", int8=CalibrationSpec(**SPEC), parity_steps=4)
    return model, fp32, out


def test_int8_export_writes_a_symmetric_qdq_graph_with_its_ranges(int8_export):
    _, _, folder = int8_export
    assert sorted(p.name for p in folder.iterdir()) == ["dense.onnx", RANGES_FILE, "encoder.onnx", "manifest.json"]
    m = load_manifest(folder)  # sha256 of all three files checked
    assert m.precision == "int8" and m.calibration is not None
    assert m.calibration.method == "minmax" and m.calibration.frames == 4 and m.calibration.state == "fp16"
    assert m.lint.verdict == "pass" and m.lint.summary["quantization"]["qdq_pairs"] == m.calibration.qdq_pairs > 0
    graph = onnx.load(str(folder / "dense.onnx"))
    consts = {i.name: numpy_helper.to_array(i) for i in graph.graph.initializer}
    for n in graph.graph.node:
        if n.op_type in ("QuantizeLinear", "DequantizeLinear"):
            zero = consts[n.input[2]]
            assert zero.dtype in (np.int8, np.int32) and not zero.any(), n.name
    # the range file holds each quantized tensor's absolute range: scale * 127 for symmetric INT8
    ranges = json.loads((folder / RANGES_FILE).read_text())["ranges"]
    scales = _scales(graph)
    assert scales and set(scales) <= set(ranges)
    for name, scale in scales.items():
        assert scale == pytest.approx(ranges[name] / 127.0, rel=1e-5), name


def test_int8_groups_share_one_scale(int8_export):
    """Concat in+out and element-wise inputs: one scale each, as the DLA needs (checked on the Q/DQ graph)."""
    _, fp32, folder = int8_export
    graph = onnx.load(str(folder / "dense.onnx"))
    scales = _scales(graph)
    groups = alignment_groups(onnx.load(str(fp32 / "dense.onnx")))
    assert groups
    checked = 0
    for group in groups:
        values = {round(scales[t], 9) for t in group if t in scales}
        assert len(values) <= 1, (group, values)
        checked += len(values)
    assert checked > 0
    for n in graph.graph.node:  # independent of the groups: the DQ scales feeding each Concat are equal
        if n.op_type == "Concat":
            got = {_dq_scale(graph, i) for i in n.input} - {None}
            assert len(got) <= 1, (n.name, got)


def test_int8_graph_runs_in_the_runtime_close_to_fp32(int8_export):
    from tp_plugin.runtime import StreamingDetector

    model, fp32, folder = int8_export
    detector = StreamingDetector(folder)
    scans = next(calibration_streams(CalibrationSpec(**{**SPEC, "split": "val"}), model.grid))
    boxes = [detector.step(scan) for scan in scans]
    assert all(b.score is not None and np.isfinite(b.score).all() for b in boxes)
    result = compare_streams(fp32, folder / "dense.onnx", "int8", [scans])
    assert 0.0 < result.worst_score < 0.5  # quantized (not equal) but close
    m = load_manifest(folder)
    int8 = [r for r in m.parity or [] if r.precision == "int8"]
    assert len(int8) == 1 and int8[0].passed and int8[0].worst_state_drift is not None


def test_state_boundary_int8_quantizes_h_prev(exported, tmp_path):
    model, _ = exported("timepillars")
    out = tmp_path / "tp-int8-state"
    export(model, out, preset="tiny", int8=CalibrationSpec(**SPEC, state="int8"), parity_steps=0)
    graph = onnx.load(str(out / "dense.onnx"))
    users = [n.op_type for n in graph.graph.node if "h_prev" in n.input]
    assert users == ["QuantizeLinear"]
    assert load_manifest(out).calibration.state == "int8"  # type: ignore[union-attr]
    outputs = [n for n in graph.graph.node if "h_new" in n.output]
    assert [n.op_type for n in outputs] == ["DequantizeLinear"]  # h_new leaves the graph as INT8 values


def test_state_boundary_fp16_keeps_h_prev_and_h_new_unquantized(int8_export):
    _, _, folder = int8_export
    graph = onnx.load(str(folder / "dense.onnx"))
    users = {n.op_type for n in graph.graph.node if "h_prev" in n.input}
    assert users and "QuantizeLinear" not in users
    producer = [n for n in graph.graph.node if "h_new" in n.output]
    assert len(producer) == 1 and producer[0].op_type not in ("DequantizeLinear", "QuantizeLinear")


def test_pointpillars_int8_has_no_state_record(exported, tmp_path):
    model, _ = exported("pointpillars")
    out = tmp_path / "pp-int8"
    result = export(model, out, preset="tiny", int8=CalibrationSpec(**SPEC), parity_steps=2)
    assert result.manifest.calibration is not None and result.manifest.calibration.state is None
    assert result.report.summary.quantized


def test_unquantize_boundary_rewires_input_and_output():
    """x -> Q -> DQ -> Relu -> Q -> DQ -> y becomes x -> Relu -> y."""
    s = numpy_helper.from_array(np.array(0.1, np.float32), "s")
    z = numpy_helper.from_array(np.array(0, np.int8), "z")
    nodes = [helper.make_node("QuantizeLinear", ["x", "s", "z"], ["xq"]),
             helper.make_node("DequantizeLinear", ["xq", "s", "z"], ["xd"]),
             helper.make_node("Relu", ["xd"], ["r"]),
             helper.make_node("QuantizeLinear", ["r", "s", "z"], ["rq"]),
             helper.make_node("DequantizeLinear", ["rq", "s", "z"], ["y"])]
    vi = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 4]) for n in ("x", "y")]
    model = helper.make_model(helper.make_graph(nodes, "g", [vi[0]], [vi[1]], [s, z]), opset_imports=OPSET)
    assert unquantize_boundary(model, ("x", "y")) == 2
    assert [(n.op_type, list(n.input), list(n.output)) for n in model.graph.node] == [("Relu", ["x"], ["y"])]
    onnx.checker.check_model(model)


def test_alignment_groups_follow_concat_elementwise_and_pass_through_ops():
    nodes = [helper.make_node("Concat", ["a", "b"], ["c"], axis=1),
             helper.make_node("Slice", ["c", "st", "en"], ["d"]),
             helper.make_node("Mul", ["d", "e"], ["f"]),
             helper.make_node("Add", ["f", "w"], ["g"]),  # w is a constant: not a member
             helper.make_node("Relu", ["g"], ["h"])]
    inits = [numpy_helper.from_array(np.array([0], np.int64), n) for n in ("st", "en")]
    inits.append(numpy_helper.from_array(np.ones((1, 2, 1, 1), np.float32), "w"))
    vi = [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in ("a", "b", "e", "h")]
    model = helper.make_model(helper.make_graph(nodes, "g", vi[:3], vi[3:], inits), opset_imports=OPSET)
    assert sorted(map(sorted, alignment_groups(model))) == [["a", "b", "c", "d", "e"]]


def test_fp16_copy_is_half_inside_with_float_io(exported, tmp_path):
    _, folder = exported("timepillars")
    half = fp16_copy(folder / "dense.onnx", tmp_path / "dense16.onnx")
    graph = onnx.load(str(half))
    assert {v.type.tensor_type.elem_type for v in [*graph.graph.input, *graph.graph.output]} == {TensorProto.FLOAT}
    assert any(i.data_type == TensorProto.FLOAT16 for i in graph.graph.initializer)
    assert not any(i.data_type == TensorProto.FLOAT and i.dims for i in graph.graph.initializer)


def test_export_records_fp32_and_fp16_parity(exported):
    _, folder = exported("timepillars")
    records = {r.precision: r for r in load_manifest(folder).parity or []}
    assert set(records) == {"fp32", "fp16"}
    assert records["fp32"].against == "torch" and records["fp32"].passed
    assert records["fp32"].worst_relative <= 1e-4
    fp16 = records["fp16"]
    assert fp16.against == "fp32-onnx" and fp16.passed and fp16.worst_score is not None
    assert 0.0 < fp16.worst_relative <= fp16.tolerance  # half precision differs, within its tolerance


def test_fp16_beyond_tolerance_is_refused_for_dla_only(exported, tmp_path, monkeypatch):
    import tp_plugin.export.precision as precision

    model, _ = exported("pointpillars")
    monkeypatch.setattr(precision, "FP16_TOLERANCE", 1e-9)
    with pytest.raises(PrecisionError, match="FP16 vs the FP32 graph: FAIL"):
        export(model, tmp_path / "refused", preset="tiny", parity_steps=2)
    assert not (tmp_path / "refused").exists() and list(tmp_path.iterdir()) == []
    result = export(model, tmp_path / "gpu", preset="tiny", parity_steps=2, target="gpu-trt10")
    fp16 = [r for r in result.manifest.parity or [] if r.precision == "fp16"]
    assert fp16 and not fp16[0].passed and not fp16[0].enforced and fp16[0].worst_relative > 1e-9
    untrained = export(model, tmp_path / "untrained", preset="tiny", parity_steps=2, init_seed=0)
    assert [(r.passed, r.enforced) for r in untrained.manifest.parity or [] if r.precision == "fp16"] == [
        (False, False)]


def test_calibration_spec_refuses_bad_values():
    with pytest.raises(CalibrationError, match="frames must be >= 1"):
        CalibrationSpec(frames=0)
    with pytest.raises(CalibrationError, match="method 'kl'"):
        CalibrationSpec(method="kl")  # type: ignore[arg-type]


def test_calibration_from_a_recorded_drive_folder(exported, tmp_path):
    """--calib FOLDER: the drive's scans in order (a folder written by the drive writer)."""
    from tp_plugin.data.drive_writer import DriveFrame, write_drive
    from tp_plugin.data.types import Boxes

    model, _ = exported("pointpillars")
    scans = next(calibration_streams(CalibrationSpec(**SPEC), model.grid))
    folder = tmp_path / "drive"
    write_drive(folder, [DriveFrame("f0", list(scans), Boxes.empty())], {"source": "test"})
    got = list(calibration_streams(CalibrationSpec(source=str(folder), frames=3), model.grid))
    assert len(got) == 1 and len(got[0]) == 3
    assert np.allclose(got[0][1].points[:, :3], scans[1].points[:, :3], atol=1e-5)
    with pytest.raises(CalibrationError, match="--calib"):
        list(calibration_streams(CalibrationSpec(source=str(tmp_path / "none")), model.grid))


@pytest.mark.parametrize(("argv", "message"), [
    (["--int8"], "--int8 needs --calib DATA"),
    (["--calib", "synthetic"], "--calib needs --int8"),
    (["--int8-state", "int8"], "--int8-state needs --int8"),
    (["--int8", "--calib", "nowhere"], "--calib nowhere: not 'synthetic' and not a folder"),
    (["--int8", "--calib", "synthetic", "--calib-frames", "0"], "calibration frames must be >= 1"),
    (["--parity-steps", "-1"], "--parity-steps -1: must be >= 0"),
])
def test_cli_refuses_bad_int8_flags_in_one_line(tmp_path, capsys, argv, message):
    from tp_plugin.cli.main import main

    code = main(["export", "pointpillars", "--preset", "tiny", "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_cli_int8_export_then_tp_run(tmp_path, capsys):
    from tp_plugin.cli.main import main

    out = tmp_path / "pp8"
    code = main(["export", "pointpillars", "--preset", "tiny", "--out", str(out), "--int8", "--calib", "synthetic",
                 "--calib-frames", "2", "--parity-steps", "2"])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "INT8: dense.onnx is a Q/DQ graph" in text and "parity INT8 vs the FP32 graph: pass" in text
    assert "quantized:" not in text or "pass" in text
    assert main(["run", str(out), "--data", "synthetic", "--frames", "2", "--quiet"]) == 0
    assert "2 frames of pointpillars" in capsys.readouterr().out


def test_unquantize_boundary_keeps_the_pair_for_readers_inside_the_graph():
    """y is a graph output and also read by a Relu: y leaves unquantized, the Relu still reads Q/DQ(y)."""
    s = numpy_helper.from_array(np.array(0.1, np.float32), "s")
    z = numpy_helper.from_array(np.array(0, np.int8), "z")
    nodes = [helper.make_node("Relu", ["x"], ["t"]),
             helper.make_node("QuantizeLinear", ["t", "s", "z"], ["tq"]),
             helper.make_node("DequantizeLinear", ["tq", "s", "z"], ["y"]),
             helper.make_node("Relu", ["y"], ["w"])]
    vi = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 4]) for n in ("x", "y", "w")]
    model = helper.make_model(helper.make_graph(nodes, "g", [vi[0]], vi[1:], [s, z]), opset_imports=OPSET)
    assert unquantize_boundary(model, ("y",)) == 1
    got = [(n.op_type, list(n.input), list(n.output)) for n in model.graph.node]
    assert got == [("Relu", ["x"], ["y"]), ("QuantizeLinear", ["y", "s", "z"], ["tq"]),
                   ("DequantizeLinear", ["tq", "s", "z"], ["y_dequantized"]), ("Relu", ["y_dequantized"], ["w"])]
    onnx.checker.check_model(model)


def test_fp16_modules_keep_no_qdq_and_all_int8_does(exported, int8_export, tmp_path):
    """The default FP16 island (TimePillars' motion compensation) has no Q/DQ; fp16_modules=() quantizes it."""
    from tp_plugin.export.quantize import DEFAULT_FP16_MODULES, module_tensors

    model, fp32, folder = int8_export
    island = module_tensors(onnx.load(str(fp32 / "dense.onnx")), DEFAULT_FP16_MODULES) - {"h_prev", "h_new"}
    assert island
    mixed = onnx.load(str(folder / "dense.onnx"))
    assert not island & {n.input[0] for n in mixed.graph.node if n.op_type == "QuantizeLinear"}
    record = load_manifest(folder).calibration
    assert record is not None and record.fp16_modules == list(DEFAULT_FP16_MODULES) and record.fp16_tensors > 0
    out = tmp_path / "all-int8"
    export(model, out, preset="tiny", int8=CalibrationSpec(**SPEC, fp16_modules=()), parity_steps=0)
    full = onnx.load(str(out / "dense.onnx"))
    assert island & {n.input[0] for n in full.graph.node if n.op_type == "QuantizeLinear"}
    assert load_manifest(out).calibration.fp16_tensors == 0  # type: ignore[union-attr]


def test_module_tensors_reads_the_exporters_name_scopes():
    from tp_plugin.export.quantize import module_tensors

    def node(op, ins, outs, scopes):
        n = helper.make_node(op, ins, outs)
        n.metadata_props.add(key="pkg.torch.onnx.name_scopes", value=str(scopes))
        return n

    nodes = [node("Relu", ["x"], ["a"], ["", "dense", "dense.backbone"]),
             node("Relu", ["a"], ["b"], ["", "dense", "dense.motion", "dense.motion.stages.x.0"]),
             node("Relu", ["b"], ["c"], ["", "dense", "dense.motion_extra"])]
    vi = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1]) for n in ("x", "c")]
    model = helper.make_model(helper.make_graph(nodes, "g", vi[:1], vi[1:]), opset_imports=OPSET)
    assert module_tensors(model, ("motion",)) == {"a", "b"}
    assert module_tensors(model, ("backbone", "motion_extra")) == {"x", "a", "b", "c"}
