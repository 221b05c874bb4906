"""Bad and hostile input: clear errors or findings, never a crash or a hang; a fuzzed loader."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import onnx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from constraints import ModelInputError, Report, lint
from constraints.formats import report_to_json, report_to_text
from constraints.sarif import report_to_sarif_json

FUZZ = settings(max_examples=520,  # x2 tests: over 1000 mutated models
                deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))


def _conv_model(builder, external: str | None = None, folder=None):
    b = builder()
    b.node("Conv", [b.input("x", [1, 4, 8, 8]), b.weight("w", (8, 4, 3, 3))], "y", name="conv", pads=[1, 1, 1, 1])
    model = b.output("y").build()
    if external:
        onnx.save(model, os.path.join(folder, "m.onnx"), save_as_external_data=True, location=external,
                  size_threshold=0, all_tensors_to_one_file=True)
        return os.path.join(folder, "m.onnx")
    return model


@pytest.mark.parametrize(("content", "message"), [
    (b"", "empty file"),
    (bytes(range(256)) * 4, "not an ONNX model"),
    (b"\x08\x07\x12\x05hello", "no graph"),
])
def test_unusable_files_raise_one_line_errors(tmp_path, content, message):
    path = tmp_path / "bad.onnx"
    path.write_bytes(content)
    with pytest.raises(ModelInputError, match=message) as info:
        lint(str(path))
    assert "\n" not in str(info.value)


def test_missing_file_directory_and_truncated_protobuf(tmp_path, builder):
    with pytest.raises(ModelInputError, match="no such file"):
        lint(str(tmp_path / "nope.onnx"))
    with pytest.raises(ModelInputError, match="is a directory"):
        lint(str(tmp_path))
    data = _conv_model(builder).SerializeToString()
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelInputError, match="protobuf parse failed"):
        lint(str(cut))


def test_external_data_is_checked_without_being_read(tmp_path, builder):
    path = _conv_model(builder, "m.data", str(tmp_path))
    assert lint(path).findings == ()
    with open(tmp_path / "m.data", "r+b") as fh:
        fh.truncate(10)
    assert "MOD008" in {f.rule for f in lint(path).errors}
    os.remove(tmp_path / "m.data")
    missing = lint(path)
    assert [f.rule for f in missing.errors] == ["MOD008"] and "missing" in missing.errors[0].message


def _point_weights_to(path: str, location: str, length: int | None = None) -> None:
    model = onnx.load(path, load_external_data=False)
    tensor = model.graph.initializer[0]
    for entry in tensor.external_data:
        if entry.key == "location":
            entry.value = location
        if entry.key == "length" and length is not None:
            entry.value = str(length)
    onnx.save(model, path)


def test_external_data_over_2_gib_is_reported_not_loaded(tmp_path, builder):
    b = builder()
    big = onnx.helper.make_tensor_value_info("unused", 1, [1])
    b.node("Relu", [b.input("x", [1, 4, 8, 8])], "y", name="relu")
    model = b.output("y").build()
    count = 671_088_640  # float32 -> 2.5 GiB
    tensor = onnx.TensorProto(name="big", data_type=1, dims=[count], data_location=onnx.TensorProto.EXTERNAL)
    for key, value in (("location", "big.bin"), ("offset", "0"), ("length", str(4 * count))):
        tensor.external_data.add(key=key, value=value)
    model.graph.initializer.append(tensor)
    del big
    with open(tmp_path / "big.bin", "wb") as fh:
        fh.truncate(4 * count)  # sparse file: no disk space used
    onnx.save(model, tmp_path / "big.onnx")
    report = lint(str(tmp_path / "big.onnx"))
    assert report.verdict == "pass"
    assert "2.50 GiB" in report.by_rule("MOD009")[0].message
    assert report.summary.external_data_bytes == 4 * count


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs POSIX named pipes")
def test_external_paths_outside_the_folder_are_never_opened(tmp_path, builder):
    # a named pipe blocks whoever opens it: a lint that returns has not opened it
    outside = tmp_path / "outside"
    outside.mkdir()
    os.mkfifo(outside / "secret.bin")
    folder = tmp_path / "model"
    folder.mkdir()
    locations = ("../outside/secret.bin", str(outside / "secret.bin"), "link.bin")
    paths = []
    for k, location in enumerate(locations):
        sub = folder / str(k)
        sub.mkdir()
        if location == "link.bin":
            os.symlink(outside / "secret.bin", sub / "link.bin")
        path = _conv_model(builder, "w.data", str(sub))
        _point_weights_to(path, location)
        paths.append(path)
    script = ("import json, sys\nfrom constraints import lint\nfrom constraints.formats import report_to_dict\n"
              "print(json.dumps([report_to_dict(lint(p)) for p in sys.argv[1:]]))")
    done = subprocess.run([sys.executable, "-c", script, *paths], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    reports = json.loads(done.stdout)
    results = {loc: [f for f in r["findings"] if f["rule"] == "MOD007"]
               for loc, r in zip(locations, reports, strict=True)}
    assert all(len(hits) == 1 for hits in results.values()), results
    assert "through a link" in results["link.bin"][0]["message"]
    assert "absolute" in results[str(outside / "secret.bin")][0]["message"]


def test_cycles_dangling_inputs_unknown_ops_and_future_opsets(builder):
    b = builder()
    x = b.input("x", [1, 4, 8, 8])
    b.node("Add", [x, "t2"], "t1", name="a")
    b.node("Relu", ["t1"], "t2", name="b")
    b.node("Relu", ["missing"], "t3", name="dangling")
    b.node("FooBar", [x], "t4", name="foo")
    b.node("Relu", [x], "y", name="ok")
    model = b.output("y").build(infer=False)
    model.graph.output[0].type.tensor_type.shape.dim.add().dim_value = 1
    report = lint(model)
    rules = {f.rule for f in report.errors}
    assert {"MOD001", "MOD003", "MOD004", "MOD005"} <= rules
    assert "a, b" in report.by_rule("MOD003")[0].message
    assert report.by_rule("MOD004")[0].node == "dangling"
    model.opset_import[0].version = 99
    future = lint(model, target="gpu-trt10")
    assert "newer than any ONNX release" in future.by_rule("MOD006")[0].message


def _seeds(builder, dense_graph) -> list[bytes]:
    b = builder()
    x = b.input("x", [1, 4, 8, 8])
    b.node("Resize", [x, "", b.init("sc", [1, 1, 2, 2])], "r", name="resize", mode="nearest")
    b.node("Slice", ["r", b.init("st", [0], np.int64), b.init("en", [4], np.int64), b.init("ax", [1], np.int64)],
           "s", name="slice")
    b.node("If", [b.input("cond", [], 9)], ["s2"], name="branch",
           then_branch=_branch("then"), else_branch=_branch("else"))
    return [dense_graph(builder(), c=2, hw=4).build().SerializeToString(), b.output("s").build().SerializeToString(),
            _conv_model(builder).SerializeToString()]


def _branch(name: str):
    from onnx import helper

    out = helper.make_tensor_value_info("b_" + name, 1, [1])
    const = helper.make_node("Constant", [], ["b_" + name], value=helper.make_tensor("v", 1, [1], [1.0]))
    return helper.make_graph([const], name, [], [out])


def _check(result_or_error) -> None:
    if isinstance(result_or_error, ModelInputError):
        assert "\n" not in str(result_or_error)
        return
    assert isinstance(result_or_error, Report) and result_or_error.verdict in ("pass", "fail")
    json.loads(report_to_json(result_or_error))
    json.loads(report_to_sarif_json(result_or_error))
    warning = 1 if result_or_error.summary.relies_on_gpu_fallback else 0  # the GPU-fallback WARNING line
    assert report_to_text(result_or_error).count("\n") == len(result_or_error.findings) + 1 + warning


def _lint_or_error(source, target="orin-dla-trt10", fallback=False):
    try:
        return lint(source, target=target, allow_gpu_fallback=fallback)
    except ModelInputError as exc:
        return exc


mutation = st.tuples(st.sampled_from(["flip", "delete", "insert", "truncate", "duplicate"]),
                     st.floats(0, 1), st.integers(1, 16), st.binary(min_size=1, max_size=8))


@given(data=st.data())
@FUZZ
def test_fuzz_loader_with_mutated_bytes(builder, dense_graph, tmp_path_factory, data):
    seeds = _fuzz_seeds(builder, dense_graph)
    blob = bytearray(seeds[data.draw(st.integers(0, len(seeds) - 1))])
    for kind, where, size, payload in data.draw(st.lists(mutation, min_size=1, max_size=4)):
        pos = int(where * (len(blob) - 1)) if blob else 0
        if kind == "flip" and blob:
            blob[pos] ^= 1 << (size % 8)
        elif kind == "delete":
            del blob[pos:pos + size]
        elif kind == "insert":
            blob[pos:pos] = payload
        elif kind == "truncate":
            del blob[pos:]
        elif kind == "duplicate":
            blob[pos:pos] = blob[pos:pos + size]
    path = _fuzz_dir(tmp_path_factory) / "fuzz.onnx"
    path.write_bytes(bytes(blob))
    _check(_lint_or_error(str(path), target=data.draw(st.sampled_from(["orin-dla-trt10", "gpu-trt10"]))))


_OPS = ["Conv", "ConvTranspose", "Relu", "Concat", "Softmax", "Resize", "Slice", "MaxPool", "GRU", "Expand",
        "Attention", "ScatterND", "FooBar", "MatMul", "Reshape", "Split", "Clip", "Identity"]


@given(data=st.data())
@FUZZ
def test_fuzz_loader_with_mutated_graphs(builder, dense_graph, data):
    seeds = _fuzz_seeds(builder, dense_graph)
    model = onnx.ModelProto()
    model.ParseFromString(seeds[data.draw(st.integers(0, len(seeds) - 1))])
    nodes = model.graph.node
    for _ in range(data.draw(st.integers(1, 4))):
        node = nodes[data.draw(st.integers(0, len(nodes) - 1))]
        choice = data.draw(st.sampled_from(["op", "attr", "input", "dims", "opset", "domain", "output"]))
        if choice == "op":
            node.op_type = data.draw(st.sampled_from(_OPS))
        elif choice == "attr":
            node.attribute.append(onnx.helper.make_attribute(
                data.draw(st.sampled_from(["kernel_shape", "strides", "pads", "axis", "group", "mode", "perm"])),
                data.draw(st.one_of(st.integers(-2**40, 2**40), st.lists(st.integers(-99, 99), min_size=1, max_size=6),
                                    st.text(max_size=5)))))
        elif choice == "input" and node.input:
            node.input[data.draw(st.integers(0, len(node.input) - 1))] = data.draw(
                st.sampled_from(["", "missing", node.output[0], model.graph.input[0].name]))
        elif choice == "dims" and model.graph.initializer:
            tensor = model.graph.initializer[data.draw(st.integers(0, len(model.graph.initializer) - 1))]
            tensor.dims[:] = data.draw(st.lists(st.integers(-1, 70000), max_size=5))
        elif choice == "opset":
            model.opset_import[0].version = data.draw(st.integers(0, 120))
        elif choice == "domain":
            node.domain = data.draw(st.sampled_from(["", "ai.onnx", "com.microsoft", "ai.onnx.ml", "x"]))
        elif choice == "output":
            node.output[0] = data.draw(st.sampled_from(["x", node.input[0] if node.input else "z", "dup"]))
    _check(_lint_or_error(model, fallback=data.draw(st.booleans())))


_SEED_CACHE: dict[str, list[bytes]] = {}


def _fuzz_seeds(builder, dense_graph) -> list[bytes]:
    if "seeds" not in _SEED_CACHE:
        _SEED_CACHE["seeds"] = _seeds(builder, dense_graph)
    return _SEED_CACHE["seeds"]


def _fuzz_dir(factory):
    if "dir" not in _SEED_CACHE:
        _SEED_CACHE["dir"] = factory.mktemp("fuzz")  # type: ignore[assignment]
    return _SEED_CACHE["dir"]  # type: ignore[return-value]


def _reaches(succ: dict[int, set[int]], start: int, goal: int) -> bool:
    seen, stack = set(), list(succ[start])
    while stack:
        n = stack.pop()
        if n == goal:
            return True
        if n not in seen:
            seen.add(n)
            stack.extend(succ[n])
    return False


@given(data=st.data())
@settings(max_examples=300, deadline=None, derandomize=True, database=None)
def test_topological_order_and_cycles_against_brute_force(data):
    """Nodes on a cycle are exactly those that reach themselves; the order covers every other node
    that a cycle does not feed, parents before children."""
    from onnx import helper

    from constraints.graph import GraphIndex

    n = data.draw(st.integers(1, 14))
    reads = [data.draw(st.lists(st.integers(0, n - 1), max_size=3)) for _ in range(n)]
    nodes = [helper.make_node("Add" if len(r) > 1 else "Relu", [f"t{j}" for j in r] or ["x"], [f"t{i}"],
                              name=f"n{i}") for i, r in enumerate(reads)]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", 1, [1, 1, 2, 2])],
                              [helper.make_tensor_value_info(f"t{n - 1}", 1, None)])
    index = GraphIndex.build(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]))
    succ = {i: {c for c in range(n) if i in reads[c]} for i in range(n)}
    on_cycle = {i for i in range(n) if _reaches(succ, i, i)}
    after_cycle = {i for i in range(n) if any(_reaches(succ, c, i) for c in on_cycle)} - on_cycle
    assert set(index.cyclic) == on_cycle
    assert set(index.order) == set(range(n)) - on_cycle - after_cycle
    position = {v: k for k, v in enumerate(index.order)}
    assert all(position[p] < position[c] for c in index.order for p in reads[c])
