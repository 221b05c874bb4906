"""Fixtures for the linter tests: a tiny ONNX graph builder and shared corpora."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest


class GraphBuilder:
    """Build small ONNX models node by node; outputs get their shapes from shape inference."""

    def __init__(self, opset: int = 17) -> None:
        self.opset = opset
        self.inputs: list[Any] = []
        self.inits: list[Any] = []
        self.nodes: list[Any] = []
        self.outputs: list[str] = []
        self.extra_opsets: dict[str, int] = {}
        self.declared: dict[str, tuple[list[int | str], int]] = {}

    def input(self, name: str, shape: list[int | str] | None, dtype: int = 1) -> str:
        from onnx import helper

        self.inputs.append(helper.make_tensor_value_info(name, dtype, shape))
        return name

    def init(self, name: str, array: np.ndarray | list[Any], dtype: Any = np.float32) -> str:
        from onnx import numpy_helper

        self.inits.append(numpy_helper.from_array(np.asarray(array, dtype=dtype), name))
        return name

    def weight(self, name: str, shape: tuple[int, ...]) -> str:
        return self.init(name, np.full(shape, 0.01, np.float32))

    def node(self, op: str, inputs: list[str], outputs: list[str] | str, name: str = "",
             domain: str = "", **attrs: Any) -> str:
        from onnx import helper

        outs = [outputs] if isinstance(outputs, str) else outputs
        self.nodes.append(helper.make_node(op, inputs, outs, name=name or f"{op.lower()}_{len(self.nodes)}",
                                           domain=domain, **attrs))
        if domain and domain not in self.extra_opsets:
            self.extra_opsets[domain] = 1
        return outs[0]

    def output(self, *names: str) -> GraphBuilder:
        self.outputs.extend(names)
        return self

    def declare(self, name: str, shape: list[int | str], dtype: int = 1) -> GraphBuilder:
        """Declare a graph output's type and shape instead of taking the inferred one."""
        self.declared[name] = (shape, dtype)
        return self

    def build(self, infer: bool = True) -> Any:
        import onnx
        from onnx import helper

        opsets = [helper.make_opsetid("", self.opset)]
        opsets += [helper.make_opsetid(d, v) for d, v in self.extra_opsets.items()]
        outs = [helper.make_tensor_value_info(n, 0, None) for n in self.outputs]
        graph = helper.make_graph(self.nodes, "g", self.inputs, outs, self.inits)
        model = helper.make_model(graph, opset_imports=opsets, producer_name="tests")
        model.ir_version = min(model.ir_version, 10)
        if not infer:
            return model
        inferred = onnx.shape_inference.infer_shapes(model, data_prop=True)
        types = {vi.name: vi for vi in list(inferred.graph.value_info) + list(inferred.graph.output)}
        del model.graph.output[:]
        for name in self.outputs:
            vi = types.get(name)
            if name in self.declared:
                shape, dtype = self.declared[name]
                model.graph.output.append(helper.make_tensor_value_info(name, dtype, shape))
            elif vi is not None and vi.type.tensor_type.HasField("shape"):
                model.graph.output.append(vi)
            else:
                model.graph.output.append(helper.make_tensor_value_info(name, 1, []))
        return model


@pytest.fixture
def builder() -> type[GraphBuilder]:
    """The GraphBuilder class: `builder(opset=17)` starts a new model."""
    return GraphBuilder


def rules_at(report: Any, node: str | None = None, severity: str | None = None) -> set[str]:
    return {f.rule for f in report.findings if (node is None or f.node == node)
            and (severity is None or f.severity == severity)}


@pytest.fixture
def rules() -> Any:
    """rules(report, node=None, severity=None) -> set of rule ids found there."""
    return rules_at


def conv_gru_dense(b: GraphBuilder, c: int = 8, hw: int = 16) -> GraphBuilder:
    """A dense graph like the export's dense.onnx: Conv/BN/Relu, ConvGRU gates, ConvTranspose k=s, Softmax."""
    x = b.input("bev", [1, c, hw, hw])
    h = b.input("state", [1, c, hw, hw])
    y = b.node("Conv", [x, b.weight("w0", (c, c, 3, 3)), b.weight("b0", (c,))], "y0", name="conv0",
               kernel_shape=[3, 3], pads=[1, 1, 1, 1])
    y = b.node("BatchNormalization", [y, b.weight("s", (c,)), b.weight("bb", (c,)), b.weight("m", (c,)),
                                      b.init("v", np.ones(c))], "y1", name="bn0")
    y = b.node("Relu", [y], "y2", name="relu0")
    xh = b.node("Concat", [y, h], "xh", name="cat", axis=1)
    zr = b.node("Conv", [xh, b.weight("wz", (c, 2 * c, 3, 3))], "zr", name="conv_z", pads=[1, 1, 1, 1])
    z = b.node("Sigmoid", [zr], "z", name="sig")
    n = b.node("Tanh", [b.node("Conv", [xh, b.weight("wn", (c, 2 * c, 3, 3))], "nr", name="conv_n",
                                  pads=[1, 1, 1, 1])], "n", name="tanh")
    one_minus = b.node("Sub", [b.init("one", np.ones((1, 1, 1, 1))), z], "omz", name="one_minus_z")
    keep = b.node("Mul", [one_minus, h], "keep", name="mul_keep")
    new = b.node("Mul", [z, n], "new", name="mul_new")
    h2 = b.node("Add", [keep, new], "state_out", name="add_state")
    up = b.node("ConvTranspose", [h2, b.weight("wt", (c, 4, 2, 2)), b.weight("bt", (4,))], "up", name="deconv",
                kernel_shape=[2, 2], strides=[2, 2])
    b.node("Softmax", [up], "cls", name="softmax", axis=1)
    return b.output("cls", "state_out")


@pytest.fixture
def dense_graph() -> Any:
    """conv_gru_dense(builder, c=8, hw=16) -> GraphBuilder."""
    return conv_gru_dense
