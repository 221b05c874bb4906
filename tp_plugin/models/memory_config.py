"""The `convgru` memory config (torch-free: `tp list` and `tp show` read it)."""

from __future__ import annotations

from pydantic import Field, field_validator

from registry import ConfigModel


def check_kernel(kernel_size: int) -> None:
    """ValueError unless the kernel is odd and in [1, 31] (same padding, DLA kernel and padding limits)."""
    if kernel_size < 1 or kernel_size > 31 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be odd and in [1, 31], got {kernel_size}")


class ConvGRUConfig(ConfigModel):
    """Widths and kernel of the ConvGRU. `input_channels` is what the model feeds it (its projection)."""

    input_channels: int = Field(64, ge=1, description="channels of x(t), the projected backbone output")
    hidden_channels: int = Field(64, ge=1, description="channels of the hidden state h")
    kernel_size: int = Field(3, description="odd, 1..31; the same for the gate and candidate convs")

    @field_validator("kernel_size")
    @classmethod
    def _odd_kernel(cls, value: int) -> int:
        check_kernel(value)
        return value
