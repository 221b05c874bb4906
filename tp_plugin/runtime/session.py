"""One exported graph on onnxruntime, with its I/O checked against the export manifest."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from tp_plugin.export.manifest import GraphIO

DTYPES = {"float32": np.float32, "bool": np.bool_}


def session_options(threads: int | None = None, spinning: bool = False) -> Any:
    """The runtime's onnxruntime SessionOptions (the same for every graph and model).

    Worker threads do not spin (`spinning` False): a detector runs two sessions in turn, with host work
    between them, and the threads of one session spinning after its run take the cores from the next
    graph and from the host (docs/benchmarks.md, "Spinning threads": at lite-120m the detector's dense call
    took 1.5-2.9x as long with spinning threads, and a whole frame 1.4-2.2x as long).
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    if threads is not None:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    if not spinning:
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return options


class GraphSession:
    """An onnxruntime session of one graph file, fed and read by name.

    `spec` is the manifest's entry for the graph (`GraphIO`: inputs and outputs with name, shape, dtype).
    The session's own I/O must match it, and every feed is checked for shape and dtype.
    """

    def __init__(self, path: str | Path, spec: GraphIO, threads: int | None = None,
                 providers: list[str] | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        options = session_options(threads)
        try:
            self.session = ort.InferenceSession(str(self.path), options,
                                                providers=providers or ["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime's pybind errors (InvalidProtobuf, Fail, ...) share no base class
            raise ValueError(f"{self.path.name}: onnxruntime cannot load it ({str(exc).splitlines()[0]})") from None
        self.inputs = {t.name: (tuple(t.shape), t.dtype) for t in spec.inputs}
        self.outputs = [t.name for t in spec.outputs]
        got_in = [i.name for i in self.session.get_inputs()]
        got_out = [o.name for o in self.session.get_outputs()]
        if got_in != list(self.inputs) or got_out != self.outputs:
            raise ValueError(f"{self.path.name}: graph I/O {got_in} -> {got_out} does not match the manifest "
                             f"{list(self.inputs)} -> {self.outputs}")
        for arg in self.session.get_inputs():
            if tuple(arg.shape) != self.inputs[arg.name][0]:
                raise ValueError(f"{self.path.name}: graph input {arg.name!r} has shape {tuple(arg.shape)}, "
                                 f"the manifest says {self.inputs[arg.name][0]}")

    def input_shape(self, name: str) -> tuple[int, ...]:
        return self.inputs[name][0]

    def run(self, **feeds: np.ndarray) -> dict[str, np.ndarray]:
        """Outputs by name for inputs by name (each must have the graph's exact static shape and dtype)."""
        if set(feeds) != set(self.inputs):
            raise ValueError(f"{self.path.name}: expected inputs {sorted(self.inputs)}, got {sorted(feeds)}")
        arrays: dict[str, np.ndarray] = {}
        for name, (shape, dtype) in self.inputs.items():
            arr: np.ndarray = np.ascontiguousarray(feeds[name], dtype=DTYPES[dtype])
            if arr.shape != shape:
                raise ValueError(f"{self.path.name}: input {name!r} must have shape {shape}, got {arr.shape}")
            arrays[name] = arr
        return dict(zip(self.outputs, self.session.run(self.outputs, arrays), strict=True))
