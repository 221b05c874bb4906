"""The BEV grid and the class names: the parts of the data types that configs need, without numpy.

Config modules (``*_config.py``) import these, so that `tp show` and config validation load no numpy;
`tp_plugin.data.types` re-exports them next to the array containers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

CLASS_NAMES: tuple[str, ...] = ("Vehicle", "VulnerableVehicle", "Pedestrian")
"""Evaluated classes; class id i means CLASS_NAMES[i]. Head channel 0 is background, channel i+1 is class i."""


def class_id(name: str) -> int:
    """Class id for a class name, with a clear error naming the valid names."""
    try:
        return CLASS_NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown class {name!r}; valid classes: {', '.join(CLASS_NAMES)}") from None


@dataclass(frozen=True)
class BevGrid:
    """The pillar grid: x (length, L cells) by y (width, W cells). Index i along x, j along y."""

    x_range: tuple[float, float] = (0.0, 120.0)
    y_range: tuple[float, float] = (-40.0, 40.0)
    z_range: tuple[float, float] = (-3.0, 5.0)
    cell_size: float = 0.2

    @property
    def nx(self) -> int:
        return round((self.x_range[1] - self.x_range[0]) / self.cell_size)

    @property
    def ny(self) -> int:
        return round((self.y_range[1] - self.y_range[0]) / self.cell_size)

    def downsampled(self, stride: int) -> BevGrid:
        """The same extent with cells `stride` times larger (the head's output grid)."""
        return BevGrid(self.x_range, self.y_range, self.z_range, self.cell_size * stride)

    def to_json(self) -> dict[str, object]:
        """The grid as JSON: {"x_range": [lo, hi], "y_range", "z_range", "cell_size"} (the export manifest's form)."""
        return {"x_range": [float(v) for v in self.x_range], "y_range": [float(v) for v in self.y_range],
                "z_range": [float(v) for v in self.z_range], "cell_size": float(self.cell_size)}

    @classmethod
    def from_json(cls, data: object) -> BevGrid:
        """The grid of `to_json`'s form; ValueError (one line, naming the key) for anything else."""
        keys = ("x_range", "y_range", "z_range", "cell_size")
        if not isinstance(data, dict):
            raise ValueError(f"a grid is an object with {', '.join(keys)}, got {type(data).__name__}")
        unknown, missing = sorted(set(data) - set(keys)), [k for k in keys if k not in data]
        if unknown or missing:
            raise ValueError("grid " + "; ".join([*(f"has unknown key {k!r}" for k in unknown),
                                                  *(f"misses key {k!r}" for k in missing)]))

        def number(key: str, value: object) -> float:
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"{key} must hold finite numbers, got {value!r}")
            return float(value)

        ranges: list[tuple[float, float]] = []
        for key in keys[:3]:
            pair = data[key]
            if not isinstance(pair, list | tuple) or len(pair) != 2:
                raise ValueError(f"{key} must be [low, high], got {pair!r}")
            low, high = number(key, pair[0]), number(key, pair[1])
            if not low < high:
                raise ValueError(f"{key} must have low < high, got {list(pair)}")
            ranges.append((low, high))
        cell = number("cell_size", data["cell_size"])
        if cell <= 0:
            raise ValueError(f"cell_size must be > 0, got {cell:g}")
        grid = cls(ranges[0], ranges[1], ranges[2], cell)
        if grid.nx < 1 or grid.ny < 1:
            raise ValueError(f"cell_size {cell:g} is larger than the grid's extent")
        return grid
