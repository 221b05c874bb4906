"""Validated configuration of the ZOD Frames adapter: where the dataset is, which frames, which scans,
which boxes and how ZOD's classes map onto the three evaluated ones.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from registry import ConfigModel

ZodVersion = Literal["full", "mini"]
ZodSplit = Literal["train", "val"]
ClassTarget = Literal["Vehicle", "VulnerableVehicle", "Pedestrian", "ignore", "drop"]

MAX_PAST_SCANS = 10
"""ZOD Frames record about 1 s of sweeps around each keyframe at 10 Hz: at most 10 past scans."""

DEFAULT_CLASS_MAP: dict[str, ClassTarget] = {
    "Vehicle": "Vehicle",
    "VulnerableVehicle": "VulnerableVehicle",
    "Pedestrian": "Pedestrian",
    "Unclear": "ignore",
    "Animal": "ignore",
    "PoleObject": "ignore",
    "TrafficBeacon": "ignore",
    "TrafficSign": "ignore",
    "TrafficSignal": "ignore",
    "TrafficGuide": "ignore",
    "DynamicBarrier": "ignore",
}
"""The paper's mapping: its three classes are ZOD's superclasses of the same names; every other
class is kept as a don't-care region ("ignore") rather than dropped."""


def _ordered(pair: tuple[float, float], name: str) -> None:
    if not pair[0] < pair[1]:
        raise ValueError(f"{name} must be (low, high) with low < high, got {pair}")


class ZodConfig(ConfigModel):
    """ZOD Frames through the official devkit (`pip install 'tp-plugin[zod]'`).

    `class_map` maps a ZOD class name to what it becomes. Keys are superclasses (`Vehicle`) or the
    devkit's subclass names (`Vehicle_Trailer`, `VulnerableVehicle_NoRider`); a subclass entry wins
    over its superclass. Values: one of the three evaluated classes (a positive, or an ignore box
    when the object is unclear), "ignore" (a don't-care box for every class: detections there are
    neither hits nor false positives, and training masks it out) or "drop". A class missing from
    the map is an ignore box. Objects annotated without a 3D box have no place in the bird's-eye
    view and are counted in `ZodDataset.stats`, not kept.
    """

    root: str = Field("data/zod", description="dataset root: the folder with trainval-frames-<version>.json "
                      "and single_frames/")
    version: ZodVersion = Field("full", description="'full' (100k frames) or 'mini'")
    split: ZodSplit = Field("train", description="the devkit's train or val split (ZOD's test split is not public)")
    num_frames: int | None = Field(None, ge=1, description="use only the first N frames of the split "
                                   "(sorted by id); None: all")
    num_past: int = Field(MAX_PAST_SCANS, ge=0, le=MAX_PAST_SCANS,
                          description="past scans per frame, chosen by timestamp (newest first)")
    x_range: tuple[float, float] = Field((0.0, 120.0), description="annotated region along x (forward), metres, "
                                         "ego frame: boxes whose centre lies outside are left out")
    y_range: tuple[float, float] = Field((-40.0, 40.0), description="annotated region along y (left), metres")
    class_map: dict[str, ClassTarget] = Field(default_factory=lambda: dict(DEFAULT_CLASS_MAP),
                                              description="ZOD class or subclass -> evaluated class, "
                                              "'ignore' or 'drop'")
    remove_ego_returns: bool = Field(True, description="drop the returns from the ego vehicle itself "
                                     "(the devkit's box around the LiDAR)")

    @field_validator("root")
    @classmethod
    def _root_given(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("root must name the ZOD dataset folder")
        return value

    @model_validator(mode="after")
    def _check(self) -> ZodConfig:
        _ordered(self.x_range, "x_range")
        _ordered(self.y_range, "y_range")
        return self

    def target(self, superclass: str, subclass: str | None) -> str:
        """What an object of this class becomes: a name in CLASS_NAMES, "ignore" or "drop"."""
        if subclass is not None and subclass in self.class_map:
            return self.class_map[subclass]
        return self.class_map.get(superclass, "ignore")


PRESETS: dict[str, dict] = {
    "full": {"version": "full"},
    "mini": {"version": "mini"},
}
"""Named overrides for DATASETS.preset_config("zod", name): the two devkit versions."""
