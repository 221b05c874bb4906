"""The tiny encoder exports with torch.onnx (opset 18) and onnxruntime matches torch on fresh inputs."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from tp_plugin.registries import MODELS

OPSET = 18


def random_batch(rng: np.random.Generator, n: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    pts = np.c_[rng.uniform(-2, 28, n), rng.uniform(-14, 14, n), rng.uniform(-4, 6, n), rng.uniform(0, 1, n),
                rng.uniform(0, 0.2, (n, d - 4))].astype(np.float32)
    pts[rng.choice(n, n // 50, replace=False), rng.integers(0, d)] = np.nan
    return pts[None], rng.uniform(size=(1, n)) < 0.7


@pytest.mark.parametrize("name", ["mf_pointpillars"])
def test_encoder_onnx_matches_torch_on_fresh_inputs(name: str, tmp_path) -> None:
    import onnx
    import onnxruntime as ort
    torch.manual_seed(0)
    model = MODELS.build(MODELS.preset_config(name, "tiny")).eval()
    norm = model.encoder.norm
    with torch.no_grad():  # non-trivial batch-norm statistics, as after training
        norm.running_mean.uniform_(-1, 1)
        norm.running_var.uniform_(0.5, 2)
        norm.weight.uniform_(0.5, 1.5)
        norm.bias.uniform_(-0.5, 0.5)
    n, d = model.n_points, model.point_dims
    rng = np.random.default_rng(0)
    export_in = random_batch(rng, n, d)
    path = tmp_path / "encoder.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model.encoder, tuple(torch.from_numpy(a) for a in export_in), str(path),
                          input_names=["points", "mask"], output_names=["bev"], opset_version=OPSET,
                          dynamo=True, external_data=False, verbose=False)
    graph = onnx.load(str(path))
    assert max(o.version for o in graph.opset_import if o.domain in ("", "ai.onnx")) >= OPSET
    assert {n.domain for n in graph.graph.node} <= {"", "ai.onnx"}
    assert not list(path.parent.glob("*.data"))
    ops = {node.op_type for node in graph.graph.node}
    assert "ScatterElements" in ops and not ops & {"NonZero", "Unique"}
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for seed in (1, 2):
        pts, mask = random_batch(np.random.default_rng(seed), n, d)
        got = session.run(["bev"], {"points": pts, "mask": mask})[0]
        with torch.no_grad():
            want = model.encoder(torch.from_numpy(pts), torch.from_numpy(mask)).numpy()
        assert got.shape == (1, 16, 128, 128)
        assert (want > 0).mean() > 0.01
        np.testing.assert_allclose(got, want, atol=1e-4 * max(1.0, float(np.abs(want).max())), rtol=0)
