"""The `timepillars` config: widths and geometry checked together, the two presets, other variants."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from registry import Component
from tp_plugin.data.grid import BevGrid
from tp_plugin.registries import HEADS, MEMORY, MODELS, MOTION

from ..backbone_config import output_stride
from ..head_config import AnchorFreeHeadConfig
from ..memory_config import ConvGRUConfig
from ..motion_config import MAX_SHIFT_CELLS, ConvMotionConfig, MotionConfig, check_legacy_motion, required_shift_cells
from ..shift_plan import dla_chunk_channels
from .common_config import (
    LITE_120M_CHANNELS,
    LITE_120M_GRID,
    LITE_120M_STRIDES,
    TINY_GRID,
    ZOD_120M_GRID,
    PillarDetectorConfig,
    channel_preset,
)


class TimePillarsConfig(PillarDetectorConfig):
    """TimePillars: the pillar detector config plus memory, motion and memory placement.

    Widths are explicit and checked: memory.hidden_channels == motion.channels; after_backbone:
    head.in_channels == memory.hidden_channels (the memory input is the backbone output projected
    to memory.input_channels by a 1x1 conv); before_backbone: memory.hidden_channels ==
    backbone.in_channels and head.in_channels == backbone.out_channels. The memory grid is derived
    (`memory_grid_for`); the conv motion's reach must cover the ZOD-like motion range on it. The
    interpolation warp's grid and the preprocessing window are not motion settings (they are the
    memory grid and `num_scans`); the keys older configs wrote for them are refused unless they agree.
    """

    num_scans: int = Field(3, ge=1, le=20, description="scans per training/eval sample; the preprocessing window")
    memory_placement: Literal["after_backbone", "before_backbone"] = "after_backbone"
    head_skip: bool = Field(False, description="after_backbone only: the head reads the backbone's output beside "
                            "the hidden state (concatenated, backbone channels first), so head.in_channels = the "
                            "backbone's output channels + memory.hidden_channels")
    memory: Component[ConvGRUConfig, MEMORY] = Field(default={"type": "convgru"}, validate_default=True)
    motion: Component[MotionConfig, MOTION] = Field(default={"type": "conv"}, validate_default=True)
    head: Component[AnchorFreeHeadConfig, HEADS] = Field(default={"type": "anchor_free_head", "in_channels": 64},
                                                         validate_default=True)

    @model_validator(mode="after")
    def _check_memory(self) -> TimePillarsConfig:
        if self.encoder.point_dims != 4:
            raise ValueError(f"encoder.point_dims must be 4 for timepillars, got {self.encoder.point_dims}")
        hidden = self.memory.hidden_channels
        if self.motion.channels != hidden:
            raise ValueError(f"motion.channels ({self.motion.channels}) must equal memory.hidden_channels ({hidden})")
        if self.memory_placement == "after_backbone":
            if self.head_skip:
                want = self.backbone.out_channels + hidden
                if self.head.in_channels != want:
                    raise ValueError(f"head.in_channels ({self.head.in_channels}) must be the backbone's output "
                                     f"channels + memory.hidden_channels ({self.backbone.out_channels} + {hidden} = "
                                     f"{want}) with head_skip")
            elif self.head.in_channels != hidden:
                raise ValueError(f"head.in_channels ({self.head.in_channels}) must equal memory.hidden_channels "
                                 f"({hidden}) with the memory after the backbone")
        elif self.head_skip:
            raise ValueError("head_skip needs memory_placement 'after_backbone' (the head reads the backbone's "
                             "output beside the hidden state)")
        else:
            if self.backbone.in_channels != hidden:
                raise ValueError(f"before_backbone: memory.hidden_channels ({hidden}) must equal "
                                 f"backbone.in_channels ({self.backbone.in_channels})")
            if self.head.in_channels != self.backbone.out_channels:
                raise ValueError(f"head.in_channels ({self.head.in_channels}) must equal the backbone's output "
                                 f"channels ({self.backbone.out_channels}) with the memory before the backbone")
        grid = self.memory_grid
        check_legacy_motion(self.motion, grid, self.num_scans)
        motion_type = self.motion.type_name
        if motion_type == "conv" and isinstance(self.motion, ConvMotionConfig):  # "conv" builds from this class
            need = required_shift_cells(grid)
            where = (f"the memory grid of {grid.nx} x {grid.ny} cells (x_range {tuple(grid.x_range)}, y_range "
                     f"{tuple(grid.y_range)}, {grid.cell_size} m cells)")
            if need > MAX_SHIFT_CELLS:  # no max_shift_cells can do: the grid is what is wrong
                raise ValueError(f"{where} is too large or too fine for the conv motion: the ZOD-like motion moves "
                                 f"a feature up to {need} cells on it, beyond the largest reach of {MAX_SHIFT_CELLS} "
                                 "cells (motion.max_shift_cells); use larger cells, a smaller range or "
                                 "motion.type 'interpolation'")
            if self.motion.max_shift_cells < need:
                raise ValueError(f"{where} needs motion.max_shift_cells >= {need} to cover the ZOD-like motion, "
                                 f"got {self.motion.max_shift_cells}")
            init = self.motion.init_cell_size
            if init is not None and abs(init - grid.cell_size) > 1e-9:
                raise ValueError(f"motion.init_cell_size ({init}) must be the memory grid's cell size "
                                 f"({grid.cell_size})")
        return self

    @property
    def memory_grid(self) -> BevGrid:
        """The grid of the hidden state (`memory_grid_for` the pillar grid, backbone and placement)."""
        return memory_grid_for(self.encoder.grid, self.backbone.stride, self.memory_placement)


def memory_grid_for(pillar_grid: BevGrid, backbone_stride: int, placement: str) -> BevGrid:
    """The grid of the hidden state and the ego map, derived here only: the backbone's output grid (the
    pillar grid downsampled by its output stride) after the backbone, the pillar grid before it."""
    return pillar_grid.downsampled(backbone_stride) if placement == "after_backbone" else pillar_grid


def timepillars_overrides(channels: int, grid: dict, n_points: int, hidden: int | None = None,
                          backbone: dict | None = None, reach: int = 0) -> dict:
    """Preset overrides for C channels: backbone widths for C, memory and head on `hidden` (default C).

    The memory grid is the pillar grid downsampled by the backbone's output stride; the conv motion
    starts from the exact warp on it and reaches the ZOD-like motion range there (at least `reach` cells).
    """
    h = channels if hidden is None else hidden
    bb = dict(backbone or {})
    stride = output_stride(bb.get("layer_strides", (2, 2, 2)), bb.get("upsample_strides", (1, 2, 4)))
    pillar = BevGrid(tuple(grid["x_range"]), tuple(grid["y_range"]), tuple(grid["z_range"]), grid["cell_size"])
    memory = memory_grid_for(pillar, stride, "after_backbone")
    return {
        "n_points": n_points,
        **channel_preset(channels, encoder=dict(grid), head={"in_channels": h}, backbone=bb),
        "memory": {"type": "convgru", "input_channels": h, "hidden_channels": h, "kernel_size": 3},
        # start the learned warp from the exact geometry of the memory grid (docs/models_timepillars.md)
        "motion": {"type": "conv", "channels": h, "max_shift_cells": max(required_shift_cells(memory), reach),
                   "init_cell_size": memory.cell_size},
    }


PRESETS = {
    "zod-120m": timepillars_overrides(64, ZOD_120M_GRID, 200_000),
    "tiny": timepillars_overrides(16, TINY_GRID, 16_384, reach=11),
    # per scan as PointPillars: N_t covers one paper-world keyframe inside the range (docs/training.md)
    "lite-120m": timepillars_overrides(LITE_120M_CHANNELS, LITE_120M_GRID, 100_000, backbone=LITE_120M_STRIDES),
}


def with_head_skip(cfg: dict) -> dict:
    """A timepillars config (after the backbone) with `head_skip`: the head widened to the backbone's output
    channels + memory.hidden_channels."""
    width = sum(cfg["backbone"]["num_upsample_filters"]) + cfg["memory"]["hidden_channels"]
    return {**cfg, "head_skip": True, "head": {**cfg["head"], "in_channels": width}}


PRESETS["lite-120m-skip"] = with_head_skip(PRESETS["lite-120m"])
"""`lite-120m` with the head reading the backbone's 96 channels beside the 16-channel state (`head_skip`): the
architecture of `timepillars-lite-120m-skip-synth-v3`, trained from PointPillars v3 with `transfer.widen`."""


def variant_config(preset: str, motion: str = "conv", placement: str = "after_backbone",
                   head_skip: bool = False) -> dict:
    """A full timepillars config for a preset with another motion variant and/or memory placement, and/or the
    head reading the backbone's output beside the hidden state (`head_skip`, after the backbone only)."""
    if placement not in ("after_backbone", "before_backbone"):
        raise ValueError(f"placement must be 'after_backbone' or 'before_backbone', got {placement!r}")
    cfg = MODELS.preset_config("timepillars", preset)
    cfg["memory_placement"] = placement
    enc, bb = cfg["encoder"], cfg["backbone"]
    pillar = BevGrid(tuple(enc["x_range"]), tuple(enc["y_range"]), tuple(enc["z_range"]), enc["cell_size"])
    mem = memory_grid_for(pillar, output_stride(bb["layer_strides"], bb["upsample_strides"]), placement)
    c = cfg["encoder"]["out_channels"]
    hidden = cfg["memory"]["hidden_channels"] if placement == "after_backbone" else c
    cfg["memory"] = {**cfg["memory"], "hidden_channels": hidden,
                     "input_channels": hidden if placement == "after_backbone" else c}
    if placement == "before_backbone":
        cfg["head"] = {**cfg["head"], "in_channels": sum(cfg["backbone"]["num_upsample_filters"])}
    if head_skip:
        cfg = with_head_skip(cfg)
    if motion == "conv":
        shift = required_shift_cells(mem)
        cfg["motion"] = {"type": "conv", "channels": hidden, "max_shift_cells": shift, "init_cell_size": mem.cell_size,
                         "chunk_channels": dla_chunk_channels(hidden, mem.ny, shift)}
    elif motion == "interpolation":  # on the memory grid, which the model gives the warp
        cfg["motion"] = {"type": "interpolation", "channels": hidden}
    elif motion == "preprocessing":
        cfg["motion"] = {"type": "preprocessing", "channels": hidden}
    else:
        raise ValueError(f"motion must be 'conv', 'interpolation' or 'preprocessing', got {motion!r}")
    MODELS.validate(cfg)  # ConfigError naming the problem, if any
    return cfg
