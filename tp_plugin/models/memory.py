"""The memory unit: a convolutional GRU over BEV feature maps (the paper's section 3.3.3, Eqs. 1-3).

    [r, z] = sigmoid(W_rz * [h(t-1), x(t)] + b_rz)        one conv, 2 x hidden filters  (Eq. 1)
    cand   = tanh(W_h * [r . h(t-1), x(t)] + b_h)          one conv, hidden filters      (Eq. 2)
    h(t)   = (1 - z) . h(t-1) + z . cand                                                 (Eq. 3)

`h(t-1)` is the ego-motion-compensated state (see tp_plugin.models.motion). A `None` state is a
reset and is computed as an all-zero `h(t-1)` through the very same ops, so an exported graph resets
by being fed zeros. Ops: Conv, Concat (channels), Slice (channels), Sigmoid, Tanh, Mul, Sub, Add,
all DLA-friendly; the kernel is odd and at most 31 (DLA: kernel <= 32, padding < kernel).
"""

from __future__ import annotations

import torch
from torch import nn

from tp_plugin.registries import MEMORY

from .memory_config import ConvGRUConfig, check_kernel


class ConvGRU(nn.Module):
    """x (B, input_channels, H, W) + h (B, hidden_channels, H, W) or None -> new h (B, hidden, H, W)."""

    def __init__(self, input_channels: int, hidden_channels: int, kernel_size: int = 3) -> None:
        super().__init__()
        check_kernel(kernel_size)
        if input_channels < 1 or hidden_channels < 1:
            raise ValueError(f"channel counts must be >= 1, got input {input_channels}, hidden {hidden_channels}")
        self.input_channels = input_channels
        self.hidden_channels = hidden_channels
        self.kernel_size = kernel_size
        both = input_channels + hidden_channels
        self.gates = nn.Conv2d(both, 2 * hidden_channels, kernel_size, padding=kernel_size // 2)
        self.candidate = nn.Conv2d(both, hidden_channels, kernel_size, padding=kernel_size // 2)

    def zero_state(self, x: torch.Tensor) -> torch.Tensor:
        """The reset state for input `x`: zeros (B, hidden, H, W) with x's dtype and device."""
        return x.new_zeros(x.shape[0], self.hidden_channels, x.shape[2], x.shape[3])

    def forward(self, x: torch.Tensor, h: torch.Tensor | None = None) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.input_channels:
            raise ValueError(f"ConvGRU input must have shape (B, {self.input_channels}, H, W), "
                             f"got {tuple(x.shape)}")
        if h is None:
            h = self.zero_state(x)
        elif h.shape != (x.shape[0], self.hidden_channels, *x.shape[2:]):
            raise ValueError(f"ConvGRU state must have shape {(x.shape[0], self.hidden_channels, *x.shape[2:])}, "
                             f"got {tuple(h.shape)}")
        rz = torch.sigmoid(self.gates(torch.cat([h, x], dim=1)))  # Eq. 1
        r, z = rz[:, : self.hidden_channels], rz[:, self.hidden_channels :]
        cand = torch.tanh(self.candidate(torch.cat([r * h, x], dim=1)))  # Eq. 2
        return (1 - z) * h + z * cand  # Eq. 3


@MEMORY.register("convgru", config=ConvGRUConfig,
                 summary="ConvGRU (Eqs. 1-3): one conv for [r, z], one for the candidate, h = (1-z)h + z cand")
def build_convgru(cfg: ConvGRUConfig) -> ConvGRU:
    return ConvGRU(cfg.input_channels, cfg.hidden_channels, cfg.kernel_size)
