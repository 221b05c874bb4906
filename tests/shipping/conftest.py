"""Fixtures of the shipping tests (export/ and runtime/): tiny models exported once per session.

An export lives in <pytest basetemp>/tp-exports/<model>, with the weights next to it, and is reused by
every test below this folder; torch runs on one thread here.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from tp_plugin.registries import MODELS, load_builtins


@pytest.fixture(autouse=True)
def _one_torch_thread(one_torch_thread: None) -> None:
    """Every test here runs torch on one thread (the `one_torch_thread` fixture of tests/conftest.py)."""


@pytest.fixture(scope="session")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], tuple[torch.nn.Module, Path]]:
    """exported(name) -> (the model in eval mode, its export directory) for the tiny preset, seed 0."""
    from tp_plugin.export import export
    from tp_plugin.models.weights import load_weights, save_weights

    root = tmp_path_factory.getbasetemp() / "tp-exports"
    cache: dict[str, tuple[torch.nn.Module, Path]] = {}

    def get(name: str) -> tuple[torch.nn.Module, Path]:
        if name in cache:
            return cache[name]
        load_builtins()
        torch.manual_seed(0)
        model = spread_weights(MODELS.build(MODELS.preset_config(name, "tiny")).eval())
        folder, weights = root / name, root / f"{name}.safetensors"
        before = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            if (folder / "manifest.json").is_file() and weights.is_file():
                load_weights(model, weights)
            else:
                root.mkdir(exist_ok=True)
                export(model, folder, preset="tiny")
                save_weights(model, weights)
        finally:
            torch.set_num_threads(before)
        cache[name] = (model, folder)
        return cache[name]

    return get


def spread_weights(model: torch.nn.Module, seed: int = 1) -> torch.nn.Module:
    """Make an untrained model's outputs depend strongly on its input, so that parity means something.

    At init the head's outputs are almost its biases (class prior, size 1 m), and a relative error
    would hide mistakes in the feature path. This re-draws every learned convolution with He gain
    (activations keep unit scale through the ReLUs), gives batch norms non-trivial statistics, and
    sets a class bias that lets some cells fire. Fixed (non-trainable) weights are left alone.
    """
    gen = torch.Generator().manual_seed(seed)
    convs = (torch.nn.Conv1d, torch.nn.Conv2d, torch.nn.ConvTranspose2d)
    with torch.no_grad():
        for name, module in model.named_modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.running_mean.copy_(torch.rand(module.num_features, generator=gen) * 0.4 - 0.2)
                module.running_var.copy_(torch.rand(module.num_features, generator=gen) * 1.5 + 0.5)
                module.weight.copy_(torch.rand(module.num_features, generator=gen) + 0.5)
                module.bias.copy_(torch.rand(module.num_features, generator=gen) * 0.4 - 0.2)
            elif isinstance(module, convs) and module.weight.requires_grad:
                w = module.weight
                fan_in = w.shape[1] * w[0, 0].numel() if not isinstance(module, torch.nn.ConvTranspose2d) \
                    else w.shape[0] * w[0, 0].numel() // max(module.stride[0] * module.stride[1], 1)
                gain = 1.0 if "head" in name else 2.0
                w.copy_(torch.randn(w.shape, generator=gen) * (gain / fan_in) ** 0.5)
                if "head" in name and module.out_channels == 4 and module.bias is not None:
                    module.bias.copy_(torch.tensor([1.5, 0.0, 0.0, 0.0]))  # background + 3 classes
        # calibrate the class logits to a spread of about 2 on a typical input
        from tp_plugin.export.graphs import DenseGraph, example_inputs

        cls = next(m for n, m in model.named_modules() if "head" in n and isinstance(m, torch.nn.Conv2d)
                   and m.out_channels == 4)
        _, dense_args = example_inputs(model, seed=seed)
        logits = DenseGraph.of(model).eval()(*dense_args)[0]
        cls.weight.mul_(2.0 / float(logits.std(dim=(0, 2, 3)).mean().clamp(min=1e-6)))
    return model


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """A test taking `builtin_model` runs once per built-in model of the registry (plugins excluded)."""
    if "builtin_model" in metafunc.fixturenames:
        load_builtins()
        plugins = {p.name for p in MODELS.plugins()}
        metafunc.parametrize("builtin_model", [n for n in MODELS.list() if n not in plugins])
