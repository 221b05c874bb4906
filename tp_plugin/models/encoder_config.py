"""The `dynamic_pillars` encoder config (torch-free: `tp list` and `tp show` read it)."""

from __future__ import annotations

from pydantic import model_validator

from registry import ConfigModel
from tp_plugin.data.grid import BevGrid

from .budget import canvas_problem


class DynamicPillarsConfig(ConfigModel):
    """Geometry and width of the dynamic-pillar encoder. The grid must have a whole number of cells."""

    x_range: tuple[float, float] = (0.0, 120.0)
    y_range: tuple[float, float] = (-40.0, 40.0)
    z_range: tuple[float, float] = (-3.0, 5.0)
    cell_size: float = 0.2
    point_dims: int = 4
    out_channels: int = 64
    center_z: bool = False

    @model_validator(mode="after")
    def _check_geometry(self) -> DynamicPillarsConfig:
        if self.cell_size <= 0:
            raise ValueError(f"cell_size must be positive, got {self.cell_size}")
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ValueError(f"{name} must be (min, max) with max > min, got {(lo, hi)}")
        for name in ("x_range", "y_range"):
            lo, hi = getattr(self, name)
            cells = (hi - lo) / self.cell_size
            if abs(cells - round(cells)) > 1e-6 * max(1.0, cells):
                raise ValueError(
                    f"{name} {(lo, hi)} is not a whole number of {self.cell_size} m cells ({cells:.4f})"
                )
        if self.point_dims < 4:
            raise ValueError(f"point_dims must be >= 4 (x, y, z, intensity[, time_lag]), got {self.point_dims}")
        if self.out_channels < 1:
            raise ValueError(f"out_channels must be >= 1, got {self.out_channels}")
        problem = canvas_problem(self.grid, self.out_channels)  # tp_plugin.models.budget: one tensor's limit
        if problem:
            raise ValueError(problem)
        return self

    @property
    def grid(self) -> BevGrid:
        return BevGrid(self.x_range, self.y_range, self.z_range, self.cell_size)
