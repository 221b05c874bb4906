"""Benchmark: lint a synthetic 10,000-node CNN graph (median of repeated runs).

    .venv/bin/python benchmarks/bench_lint.py --nodes 10000 --repeats 7

The graph repeats a residual ConvGRU-like block (Conv, BatchNormalization, Relu, Conv, Sigmoid,
Mul, Add, Concat, 1x1 Conv) on a static [1, 16, 32, 32] map with weights as initializers, so
every node goes through the full rule set (limits, CBUF, device limits). The model is saved to
a temporary file and linted from the path, as the CLI does: read, onnx.checker, strict shape
inference, graph facts, node and graph rules, report. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time

import numpy as np


def build_graph(nodes: int, channels: int = 16, size: int = 32):
    """A chain of 9-node blocks until `nodes` nodes; returns the ModelProto."""
    import onnx
    from onnx import helper, numpy_helper

    c = channels
    inits = [
        numpy_helper.from_array(np.full((c, c, 3, 3), 0.01, np.float32), "w3"),
        numpy_helper.from_array(np.full((c, 2 * c, 1, 1), 0.01, np.float32), "w1"),
        numpy_helper.from_array(np.zeros(c, np.float32), "zero"),
        numpy_helper.from_array(np.ones(c, np.float32), "one"),
    ]
    graph_nodes = []
    x = "x"
    k = 0
    while len(graph_nodes) + 9 <= nodes:
        p = f"b{k}_"
        graph_nodes += [
            helper.make_node("Conv", [x, "w3", "zero"], [p + "c"], name=p + "conv", pads=[1, 1, 1, 1]),
            helper.make_node("BatchNormalization", [p + "c", "one", "zero", "zero", "one"], [p + "bn"], name=p + "bn"),
            helper.make_node("Relu", [p + "bn"], [p + "r"], name=p + "relu"),
            helper.make_node("Conv", [p + "r", "w3"], [p + "g"], name=p + "gate", pads=[1, 1, 1, 1]),
            helper.make_node("Sigmoid", [p + "g"], [p + "s"], name=p + "sigmoid"),
            helper.make_node("Mul", [p + "s", p + "r"], [p + "m"], name=p + "mul"),
            helper.make_node("Add", [p + "m", x], [p + "a"], name=p + "add"),
            helper.make_node("Concat", [p + "a", p + "r"], [p + "cat"], name=p + "concat", axis=1),
            helper.make_node("Conv", [p + "cat", "w1"], [p + "out"], name=p + "mix"),
        ]
        x = p + "out"
        k += 1
    while len(graph_nodes) < nodes:
        name = f"tail{len(graph_nodes)}"
        graph_nodes.append(helper.make_node("Relu", [x], [name], name=name))
        x = name
    graph = helper.make_graph(
        graph_nodes, "bench", [helper.make_tensor_value_info("x", 1, [1, c, size, size])],
        [helper.make_tensor_value_info(x, 1, [1, c, size, size])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def build_failing_graph(nodes: int):
    """A chain of `nodes` Neg ops on a [1, 4, 8, 8] map: no DLA layer, so one OPS001 per node."""
    from onnx import helper

    chain = [helper.make_node("Neg", ["x" if i == 0 else f"t{i - 1}"], [f"t{i}"], name=f"neg{i}")
             for i in range(nodes)]
    graph = helper.make_graph(chain, "failing", [helper.make_tensor_value_info("x", 1, [1, 4, 8, 8])],
                              [helper.make_tensor_value_info(f"t{nodes - 1}", 1, [1, 4, 8, 8])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--target", default="orin-dla-trt10")
    parser.add_argument("--failing", action="store_true",
                        help="a chain of Neg nodes instead: every node is a finding (report formatting cost)")
    args = parser.parse_args(argv)

    import onnx

    from constraints import lint, render
    from constraints.graph import GraphIndex
    from constraints.loader import load_model, validate
    from constraints.node_rules import evaluate_nodes
    from constraints.targets import load_target

    model = build_failing_graph(args.nodes) if args.failing else build_graph(args.nodes)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "bench.onnx")
        onnx.save(model, path)
        size = os.path.getsize(path)
        table = load_target(args.target)
        lint(path, target=args.target)  # warm-up (imports, table cache)
        phases: dict[str, list[float]] = {"load": [], "checker + shape inference": [], "graph facts": [],
                                          "node rules": [], "lint() end to end": [], "lint --allow-gpu-fallback": [],
                                          "to_text + to_json + to_sarif": []}
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            loaded = load_model(path)
            t1 = time.perf_counter()
            inferred, _ = validate(loaded)
            t2 = time.perf_counter()
            index = GraphIndex.build(loaded.model, inferred)
            t3 = time.perf_counter()
            evaluate_nodes(index, table, False)
            t4 = time.perf_counter()
            report = lint(path, target=args.target)
            t5 = time.perf_counter()
            lint(path, target=args.target, allow_gpu_fallback=True)
            t6 = time.perf_counter()
            render(report, "text"), render(report, "json"), render(report, "sarif")
            t7 = time.perf_counter()
            steps = (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5, t7 - t6)
            for key, value in zip(phases, steps, strict=True):
                value_ms = value * 1000
                phases[key].append(value_ms)
    print(f"nodes={len(model.graph.node)} file={size / 1e6:.2f} MB target={args.target} "
          f"findings={len(report.findings)} verdict={report.verdict} repeats={args.repeats}")
    print(f"python {platform.python_version()}, onnx {onnx.__version__}, {platform.machine()}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
    print()
    print("| phase | median ms | min ms | max ms |")
    print("|---|---:|---:|---:|")
    for key, values in phases.items():
        print(f"| {key} | {statistics.median(values):.0f} | {min(values):.0f} | {max(values):.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
