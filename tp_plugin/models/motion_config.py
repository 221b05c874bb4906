"""The MOTION configs (`conv`, `interpolation`, `preprocessing`) and the motion range (torch-free)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar, TypeAlias

from pydantic import Field, ModelWrapValidatorHandler, PrivateAttr, model_validator

from registry import ConfigModel
from tp_plugin.data.grid import BevGrid

# a ZOD-like motion range per scan, used to size the conv variant's reach
MAX_FORWARD_M = 3.0  # 30 m/s at 10 Hz
MAX_LATERAL_M = 0.5
MAX_YAW_RAD = 0.03


MAX_SHIFT_CELLS = 64
"""The conv motion's largest reach (`max_shift_cells`) in memory-grid cells."""


def required_shift_cells(grid: BevGrid, forward_m: float = MAX_FORWARD_M, lateral_m: float = MAX_LATERAL_M,
                         yaw_rad: float = MAX_YAW_RAD) -> int:
    """Cells a feature of `grid` moves at most per scan within the motion range (x and y, rounded up)."""
    max_abs_x = max(abs(grid.x_range[0]), abs(grid.x_range[1]))
    max_abs_y = max(abs(grid.y_range[0]), abs(grid.y_range[1]))
    along_x = forward_m + yaw_rad * max_abs_y
    along_y = lateral_m + yaw_rad * max_abs_x
    return math.ceil(max(along_x, along_y) / grid.cell_size - 1e-9)


class ConvMotionConfig(ConfigModel):
    """The learned gated-shift warp and its training-only auxiliary occupancy head."""

    channels: int = Field(64, ge=1, description="hidden-state channels (= memory.hidden_channels)")
    max_shift_cells: int = Field(11, ge=1, le=MAX_SHIFT_CELLS, description="reach along x and y in memory-grid cells; "
                                 "11 covers the ZOD-like motion range on the 0.4 m memory grids of both presets")
    chunk_channels: int | None = Field(None, ge=1, description="run the shift convs on chunks of this many "
                                       "channels (keeps tall kernels under the DLA CBUF limit on wide maps); "
                                       "None: one chunk")
    init_cell_size: float | None = Field(None, gt=0, description="start from the exact warp for a memory grid "
                                         "with this cell size (m); None: start from no warp and learn it")
    aux_head: bool = Field(True, description="train with the auxiliary occupancy head (training only)")
    aux_channels: int = Field(32, ge=1, description="width of the auxiliary head")

    @model_validator(mode="after")
    def _check(self) -> ConvMotionConfig:
        if self.chunk_channels is not None and self.channels % self.chunk_channels:
            raise ValueError(f"chunk_channels ({self.chunk_channels}) must divide channels ({self.channels})")
        return self


class LegacyKeysConfig(ConfigModel):
    """A config that accepts the keys of `LEGACY`, which earlier versions wrote and which are now derived.

    Validation takes them out before the fields are checked and keeps them in `legacy` (never
    dumped); the parent config compares them with what it derives and refuses them if they differ
    (`check_legacy_motion`), so an old config loads exactly when it meant the same model.
    """

    LEGACY: ClassVar[tuple[str, ...]] = ()
    _legacy: dict[str, Any] = PrivateAttr(default_factory=dict)

    @model_validator(mode="wrap")
    @classmethod
    def _take_legacy_keys(cls, data: Any, handler: ModelWrapValidatorHandler[Any]) -> Any:
        legacy: dict[str, Any] = {}
        if isinstance(data, Mapping):
            data = dict(data)
            legacy = {key: data.pop(key) for key in cls.LEGACY if key in data}
        out = handler(data)
        if legacy:
            out._legacy = legacy
        return out

    @property
    def legacy(self) -> dict[str, Any]:
        """The legacy keys this config was given (empty for a config of this version)."""
        return dict(self._legacy)


class InterpolationMotionConfig(LegacyKeysConfig):
    """Bilinear warp on the model's memory grid (no geometry of its own)."""

    LEGACY: ClassVar[tuple[str, ...]] = ("x_range", "y_range", "cell_size")
    channels: int = Field(64, ge=1, description="hidden-state channels (= memory.hidden_channels)")


class PreprocessingMotionConfig(LegacyKeysConfig):
    """No feature warp; the model re-runs a window of its `num_scans` clouds moved into the current frame."""

    LEGACY: ClassVar[tuple[str, ...]] = ("num_scans",)
    channels: int = Field(64, ge=1, description="hidden-state channels (= memory.hidden_channels)")


MotionConfig: TypeAlias = ConvMotionConfig | InterpolationMotionConfig | PreprocessingMotionConfig
"""The configs of the MOTION entries (`conv`, `interpolation`, `preprocessing`): what a `motion` field holds."""


def check_legacy_motion(cfg: ConfigModel, memory_grid: BevGrid, num_scans: int) -> None:
    """ValueError naming every legacy key of a motion config that contradicts what a timepillars model
    derives; keys that agree are forgotten, so the config equals one written without them."""
    problems = _legacy_problems(cfg, memory_grid, num_scans)
    if problems:
        raise ValueError("; ".join(problems))
    if isinstance(cfg, LegacyKeysConfig):
        cfg._legacy = {}


def _legacy_problems(cfg: ConfigModel, memory_grid: BevGrid, num_scans: int) -> list[str]:
    if not isinstance(cfg, LegacyKeysConfig):
        return []
    derived: dict[str, Any] = {"x_range": memory_grid.x_range, "y_range": memory_grid.y_range,
                               "cell_size": memory_grid.cell_size, "num_scans": num_scans}
    on_grid = "the interpolation warp works on the memory grid"
    reasons = {"x_range": on_grid, "y_range": on_grid, "cell_size": on_grid,
               "num_scans": "the preprocessing window is the model's num_scans"}
    return [f"motion.{key} ({old!r}) is no longer a setting: {reasons[key]} ({key} {derived[key]!r}); "
            f"drop motion.{key}" for key, old in cfg.legacy.items() if not _same_numbers(old, derived[key])]


def _same_numbers(old: Any, new: Any) -> bool:
    """Whether `old` (from a JSON config) is the number or the pair of numbers `new`, to 1e-9."""
    if isinstance(new, tuple):
        return (isinstance(old, (list, tuple)) and len(old) == len(new)
                and all(_same_numbers(a, b) for a, b in zip(old, new, strict=True)))
    if isinstance(new, int) and not isinstance(old, bool) and isinstance(old, int):
        return old == new
    return (isinstance(old, (int, float)) and not isinstance(old, bool) and isinstance(new, float)
            and abs(old - new) <= 1e-9)
