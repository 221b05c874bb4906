"""The `pointpillars_backbone` config and its stride arithmetic (torch-free: `tp list` and `tp show` read it)."""

from __future__ import annotations

from collections.abc import Sequence

from pydantic import model_validator

from registry import ConfigModel


def downsample_factor(layer_strides: Sequence[int]) -> int:
    """The deepest block's total stride (the grid must be divisible by it)."""
    out = 1
    for s in layer_strides:
        out *= s
    return out


def output_stride(layer_strides: Sequence[int], upsample_strides: Sequence[int]) -> int:
    """The common stride of the concatenated output; ValueError if the branches disagree."""
    strides, acc = [], 1
    for s, up in zip(layer_strides, upsample_strides, strict=True):
        acc *= s
        if acc % up:
            raise ValueError(f"upsample stride {up} does not divide the block stride {acc}")
        strides.append(acc // up)
    if len(set(strides)) != 1:
        raise ValueError(f"the upsampled branches land on different strides {strides}; "
                         "choose upsample_strides so cumulative layer stride / upsample stride is equal")
    return strides[0]


class PointPillarsBackboneConfig(ConfigModel):
    """Backbone widths and depths; defaults are the paper's with C = 64."""

    in_channels: int = 64
    layer_nums: tuple[int, ...] = (3, 5, 5)
    layer_strides: tuple[int, ...] = (2, 2, 2)
    num_filters: tuple[int, ...] = (64, 128, 256)
    upsample_strides: tuple[int, ...] = (1, 2, 4)
    num_upsample_filters: tuple[int, ...] = (128, 128, 128)

    @model_validator(mode="after")
    def _check(self) -> PointPillarsBackboneConfig:
        lists = ("layer_nums", "layer_strides", "num_filters", "upsample_strides", "num_upsample_filters")
        lengths = {name: len(getattr(self, name)) for name in lists}
        if len(set(lengths.values())) != 1 or not lengths["layer_nums"]:
            raise ValueError(f"the per-block lists must have one equal, non-zero length, got {lengths}")
        if self.in_channels < 1 or min(self.num_filters) < 1 or min(self.num_upsample_filters) < 1:
            raise ValueError("channel counts must be >= 1")
        if min(self.layer_nums) < 0 or min(self.layer_strides) < 1 or min(self.upsample_strides) < 1:
            raise ValueError("layer_nums must be >= 0 and strides >= 1")
        output_stride(self.layer_strides, self.upsample_strides)  # ValueError with the reason
        return self

    @property
    def out_channels(self) -> int:
        return sum(self.num_upsample_filters)

    @property
    def stride(self) -> int:
        return output_stride(self.layer_strides, self.upsample_strides)

    @property
    def total_stride(self) -> int:
        return downsample_factor(self.layer_strides)
