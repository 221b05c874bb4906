"""GPU-fallback partition: hand-counted examples, the loadable limit, and brute-force invariants."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from onnx import helper

from constraints import lint
from constraints.graph import GraphIndex
from constraints.partition import estimate_partition


def _alternating(builder, gpu_ops: int):
    """Relu, then `gpu_ops` times (TopK-free GPU op Neg + Relu): DLA, GPU, DLA, GPU, ..."""
    b = builder()
    t = b.node("Relu", [b.input("x", [1, 4, 8, 8])], "t0", name="relu0")
    for k in range(gpu_ops):
        t = b.node("Neg", [t], f"n{k}", name=f"neg{k}")
        t = b.node("Relu", [t], f"r{k}", name=f"relu{k + 1}")
    return b.output(t).build()


def test_hand_counted_partition(builder):
    report = lint(_alternating(builder, 2), allow_gpu_fallback=True)
    part = report.summary.partition
    # relu0 | neg0 | relu1 | neg1 | relu2: three DLA subgraphs, four tensor crossings
    assert part.dla_subgraphs == 3 and part.transitions == 4
    assert part.dla_nodes == 3 and part.gpu_nodes == 2 and part.dla_share == 0.6
    assert report.verdict == "pass" and {f.rule for f in report.warnings} == {"OPS001"}
    assert [s.first for s in part.subgraphs] == ["relu0", "relu1", "relu2"]
    assert lint(_alternating(builder, 2)).verdict == "fail"  # no fallback: Neg is an error


def test_more_loadables_than_a_dla_core_holds(builder):
    assert "PRT001" not in {f.rule for f in lint(_alternating(builder, 15), allow_gpu_fallback=True).findings}
    report = lint(_alternating(builder, 16), allow_gpu_fallback=True)
    finding = report.by_rule("PRT001")[0]
    assert finding.severity == "error" and finding.actual == "17" and report.verdict == "fail"


def test_parallel_gpu_branch_splits_the_subgraph(builder):
    # a -> relu_a -> (neg -> relu_b) and relu_a -> add(relu_a, relu_b): add must not join relu_a,
    # or the DLA engine would both feed and consume the GPU node
    b = builder()
    a = b.node("Relu", [b.input("x", [1, 4, 8, 8])], "a", name="relu_a")
    n = b.node("Neg", [a], "n", name="neg")
    r = b.node("Relu", [n], "r", name="relu_b")
    b.node("Add", [a, r], "y", name="add")
    part = lint(b.output("y").build(), allow_gpu_fallback=True).summary.partition
    assert part.dla_subgraphs == 2
    assert [s.first for s in part.subgraphs] == ["relu_a", "relu_b"]


def _random_graph(data) -> tuple[GraphIndex, list[str]]:
    count = data.draw(st.integers(2, 11))
    nodes, placement = [], []
    for i in range(count):
        parents = data.draw(st.lists(st.integers(0, i - 1), max_size=3, unique=True)) if i else []
        inputs = [f"t{p}" for p in parents] or ["x"]
        nodes.append(helper.make_node("Add" if len(inputs) > 1 else "Relu", inputs[:2], [f"t{i}"], name=f"n{i}"))
        placement.append(data.draw(st.sampled_from(["dla", "dla", "gpu", "passthrough"])))
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", 1, [1, 4, 8, 8])],
                              [helper.make_tensor_value_info(f"t{count - 1}", 1, [1, 4, 8, 8])])
    return GraphIndex.build(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])), placement


@given(data=st.data())
@settings(max_examples=150, deadline=None, derandomize=True, database=None)
def test_partition_invariants_by_brute_force(data):
    index, placement = _random_graph(data)
    part = estimate_partition(index, placement)
    n = len(index.nodes)
    reach = np.eye(n, dtype=bool)  # reach[u, v]: a path u -> v
    for v in index.order:
        for t in index.nodes[v].input:
            if t in index.producer:
                reach[:, v] |= reach[:, index.producer[t]]
    owner = {}
    for k, members in enumerate(part.subgraphs):
        for m in members:
            assert m not in owner
            owner[m] = k
    assert {i for i, p in enumerate(placement) if p == "dla"} <= set(owner)
    gpu = [g for g, p in enumerate(placement) if p == "gpu"]
    for u in owner:
        for v in owner:
            if owner[u] == owner[v]:  # convex: no GPU node between two members of one subgraph
                assert not any(reach[u, g] and reach[g, v] for g in gpu)
    k = len(part.subgraphs)
    dep = np.zeros((k, k), dtype=bool)  # subgraph a feeds subgraph b, possibly through GPU nodes
    for u in owner:
        for v in owner:
            if owner[u] != owner[v] and reach[u, v]:
                dep[owner[u], owner[v]] = True
    closure = dep.copy()
    for m in range(k):
        closure |= closure[:, [m]] & closure[[m], :]
    assert not np.any(np.diag(closure)), "subgraphs must not depend on each other in a cycle"
