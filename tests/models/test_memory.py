"""ConvGRU: equals a hand computation of the paper's Eqs. 1-3, resets as zeros, validates, registers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from registry import ConfigError
from tp_plugin.models.memory import ConvGRU
from tp_plugin.registries import MEMORY, load_builtins

load_builtins()


def conv_same(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Direct 'same' 2-D cross-correlation with zero padding: x (C, H, W), w (O, C, k, k) -> (O, H, W)."""
    c, h, wd = x.shape
    o, _, k, _ = w.shape
    p = k // 2
    xp = np.zeros((c, h + 2 * p, wd + 2 * p))
    xp[:, p : p + h, p : p + wd] = x
    out = np.zeros((o, h, wd))
    for oc in range(o):
        for i in range(h):
            for j in range(wd):
                out[oc, i, j] = np.sum(xp[:, i : i + k, j : j + k] * w[oc]) + b[oc]
    return out


def sigmoid(a: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-a))


def hand_gru(gru: ConvGRU, x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Eqs. 1-3 in float64 numpy for one batch item, with the module's weights."""
    wg, bg = gru.gates.weight.detach().double().numpy(), gru.gates.bias.detach().double().numpy()
    wc, bc = gru.candidate.weight.detach().double().numpy(), gru.candidate.bias.detach().double().numpy()
    n = gru.hidden_channels
    rz = sigmoid(conv_same(np.concatenate([h, x]), wg, bg))  # Eq. 1, inputs ordered [h(t-1), x(t)]
    r, z = rz[:n], rz[n:]
    cand = np.tanh(conv_same(np.concatenate([r * h, x]), wc, bc))  # Eq. 2
    return (1 - z) * h + z * cand  # Eq. 3


@pytest.mark.parametrize("kernel", [1, 3, 5])
def test_convgru_equals_hand_computation(kernel: int) -> None:
    torch.manual_seed(kernel)
    gru = ConvGRU(input_channels=3, hidden_channels=2, kernel_size=kernel)
    with torch.no_grad():  # make the gates matter: larger weights than the default init
        for p in gru.parameters():
            p.mul_(3.0)
    x = torch.randn(2, 3, 5, 6)
    h = torch.randn(2, 2, 5, 6)
    got = gru(x, h).detach().double().numpy()
    for b in range(2):
        want = hand_gru(gru, x[b].double().numpy(), h[b].double().numpy())
        np.testing.assert_allclose(got[b], want, rtol=0, atol=1e-5)
    assert np.abs(got - h.numpy()).max() > 0.1  # the update really changes the state


def test_none_state_is_the_zero_state() -> None:
    torch.manual_seed(0)
    gru = ConvGRU(4, 3)
    x = torch.randn(2, 4, 7, 5)
    torch.testing.assert_close(gru(x, None), gru(x, torch.zeros(2, 3, 7, 5)), rtol=0, atol=0)
    want = hand_gru(gru, x[0].double().numpy(), np.zeros((3, 7, 5)))
    np.testing.assert_allclose(gru(x)[0].detach().double().numpy(), want, atol=1e-5, rtol=0)


def test_gradients_reach_every_parameter_and_the_state() -> None:
    torch.manual_seed(0)
    gru = ConvGRU(2, 3)
    h = torch.randn(1, 3, 4, 4, requires_grad=True)
    gru(torch.randn(1, 2, 4, 4), h).square().sum().backward()
    for name, p in gru.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert h.grad is not None and h.grad.abs().sum() > 0


def test_bad_shapes_and_kernels() -> None:
    gru = ConvGRU(4, 3)
    with pytest.raises(ValueError, match=r"\(B, 4, H, W\)"):
        gru(torch.zeros(1, 5, 4, 4))
    with pytest.raises(ValueError, match=r"state must have shape \(1, 3, 4, 4\)"):
        gru(torch.zeros(1, 4, 4, 4), torch.zeros(1, 3, 4, 5))
    for k in (0, 2, 33):
        with pytest.raises(ValueError, match="odd and in"):
            ConvGRU(4, 3, kernel_size=k)


def test_registry_builds_validates_and_round_trips() -> None:
    gru = MEMORY.build({"type": "convgru", "input_channels": 8, "hidden_channels": 6, "kernel_size": 5})
    assert (gru.input_channels, gru.hidden_channels, gru.kernel_size) == (8, 6, 5)
    assert gru.gates.out_channels == 12 and gru.candidate.out_channels == 6  # one conv for [r, z], one for cand
    again = MEMORY.build(json.loads(json.dumps(gru.config)))
    assert again.config == gru.config
    assert {k: v.shape for k, v in again.state_dict().items()} == {k: v.shape for k, v in gru.state_dict().items()}
    with pytest.raises(ConfigError, match="kernel_size"):
        MEMORY.build({"type": "convgru", "kernel_size": 4})
    with pytest.raises(ConfigError, match="hidden_chanels"):
        MEMORY.build({"type": "convgru", "hidden_chanels": 4})
