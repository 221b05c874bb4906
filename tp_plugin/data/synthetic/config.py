"""Validated configuration of the synthetic world: the LiDAR, the scenes and the dataset.

The defaults are paper-like (a 128-beam spinning LiDAR, about 100k-200k points per scan, 10 past
scans at 10 Hz). The `fast` preset is the cheap setting for tests and quick demos.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from registry import ConfigModel

Split = Literal["train", "val", "test"]

SPLIT_OFFSETS: dict[str, int] = {"train": 0, "val": 10_000_000, "test": 20_000_000}
"""Scene ids by split: scene id = offset + index, so the splits never share a scene."""

MAX_FRAMES_PER_SPLIT = 10_000_000


def _ordered(pair: tuple[float, float], name: str) -> None:
    if not pair[0] < pair[1]:
        raise ValueError(f"{name} must be (low, high) with low < high, got {pair}")


class LidarConfig(ConfigModel):
    """A spinning LiDAR: beams stacked in elevation, fired at every azimuth step of a 360 degree sweep."""

    beams: int = Field(128, gt=0, le=2048, description="number of laser beams (rows)")
    vertical_fov: tuple[float, float] = Field(
        (-25.0, 15.0), description="lowest and highest beam elevation, degrees")
    focus_fov: tuple[float, float] = Field(
        (-5.0, 3.0), description="band around the horizon with denser beams, degrees")
    focus_fraction: float = Field(
        0.5, ge=0.0, lt=1.0, description="fraction of the beams spread evenly over focus_fov")
    azimuth_resolution: float = Field(0.2, gt=0.0, le=10.0, description="degrees between columns")
    max_range: float = Field(250.0, gt=0.0, description="metres; a bright target (reflectivity 0.8) "
                             "at normal incidence is seen up to here, darker or grazing ones less far")
    min_range: float = Field(1.0, ge=0.0, description="metres; nearer hits are not returned")
    range_noise: float = Field(0.02, ge=0.0, le=1.0, description="std of the range error, metres")
    dropout: float = Field(0.03, ge=0.0, lt=1.0, description="probability that any return is lost")
    sensor_height: float = Field(1.9, gt=0.0, le=10.0, description="mount height above the ground, m")

    @model_validator(mode="after")
    def _check(self) -> LidarConfig:
        _ordered(self.vertical_fov, "vertical_fov")
        _ordered(self.focus_fov, "focus_fov")
        lo, hi = self.vertical_fov
        if lo < -90.0 or hi > 90.0:
            raise ValueError(f"vertical_fov must lie within [-90, 90] degrees, got {self.vertical_fov}")
        if self.focus_fov[0] < lo or self.focus_fov[1] > hi:
            raise ValueError(f"focus_fov {self.focus_fov} must lie inside vertical_fov {self.vertical_fov}")
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range}) must be below max_range ({self.max_range})")
        return self

    @property
    def columns(self) -> int:
        """Number of azimuth steps in one revolution."""
        return max(1, round(360.0 / self.azimuth_resolution))


class SyntheticConfig(ConfigModel):
    """The synthetic LiDAR world as a map-style dataset of annotated keyframes."""

    seed: int = Field(0, ge=0, description="world seed; scenes are deterministic per (seed, split, index)")
    split: Split = Field("train", description="train, val and test draw disjoint scene-id ranges")
    num_frames: int = Field(1000, gt=0, le=MAX_FRAMES_PER_SPLIT, description="dataset length")
    num_past: int = Field(10, ge=0, le=100, description="past scans before each keyframe (ZOD: 10)")
    scan_period: float = Field(0.1, gt=0.0, le=1.0, description="seconds between scans (10 Hz)")
    x_range: tuple[float, float] = Field(
        (0.0, 120.0), description="annotated region along x in the keyframe's ego frame, metres")
    y_range: tuple[float, float] = Field((-40.0, 40.0), description="annotated region along y, metres")
    density: float = Field(1.0, ge=0.0, le=5.0, description="scales how many road users are placed")
    clutter: float = Field(1.0, ge=0.0, le=5.0, description="scales static clutter: poles, trees, fences")
    lidar: LidarConfig = Field(default_factory=LidarConfig)

    @model_validator(mode="after")
    def _check(self) -> SyntheticConfig:
        _ordered(self.x_range, "x_range")
        _ordered(self.y_range, "y_range")
        return self


FAST_LIDAR: dict[str, object] = {"beams": 32, "azimuth_resolution": 0.8, "focus_fraction": 0.4}
"""The cheap LiDAR of the `fast` preset: 32 beams, 450 columns, about 6k-9k points per scan."""

PRESETS: dict[str, dict[str, object]] = {
    "paper": {},
    "fast": {"num_frames": 64, "lidar": FAST_LIDAR},
}
"""Named overrides for DATASETS.preset_config("synthetic", name)."""
