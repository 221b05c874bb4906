"""Validated configuration of the synthetic world: the LiDAR, the scenes and the dataset.

The default world (preset `paper`) mixes the scene kinds of DEFAULT_SCENES (streets, junctions,
parking lots, open land, plazas) and draws each scene's LiDAR from the sensor presets (a ZOD-like
128-beam most often), 10 past scans at 10 Hz. `v1` is the first world exactly (the corridor kind,
the generated 128-beam LiDAR), for out-of-distribution tests; `fast` is the default world seen by one
cheap 32-beam LiDAR, for tests and quick demos.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Field, PlainSerializer, WithJsonSchema, model_validator

from registry import ConfigModel, RegistryError, to_dict
from tp_plugin.registries import SCENES

from .scenes.base import SceneKindConfig
from .sensors import DEFAULT_SENSOR_CHOICES, SENSOR_PRESETS, PresetName, Returns, SensorChoice, SensorPreset

Split = Literal["train", "val", "test"]

SPLIT_OFFSETS: dict[str, int] = {"train": 0, "val": 10_000_000, "test": 20_000_000}
"""Scene ids by split: scene id = offset + index, so the splits never share a scene."""

MAX_FRAMES_PER_SPLIT = 10_000_000


def _ordered(pair: tuple[float, float], name: str) -> None:
    if not pair[0] < pair[1]:
        raise ValueError(f"{name} must be (low, high) with low < high, got {pair}")


_PATTERN_KEYS = ("beams", "vertical_fov", "focus_fov", "focus_fraction")
_FROM_PRESET = ("azimuth_resolution", "max_range", "range_noise", "dropout", "returns")


class LidarConfig(ConfigModel):
    """A spinning LiDAR: a sensor preset (a real sensor's beam table, or the generated `v1` pattern),
    its mounting, and overrides of the preset's datasheet values.

    `azimuth_resolution`, `max_range`, `range_noise`, `dropout` and `returns` default to the preset's
    (the defaults shown are v1's); a value given here overrides it. `beams`, `vertical_fov`,
    `focus_fov` and `focus_fraction` shape the generated v1 pattern only: with a preset that has its
    own table they are null, and setting one is an error. Beam 0 is the lowest beam.
    """

    preset: PresetName = Field("v1", description="sensor preset (sensors.SENSOR_PRESETS): v1, hdl64e, os1-128, "
                        "vlp32c, vls128")
    beams: int | None = Field(128, gt=0, le=2048, description="v1 pattern only: number of laser beams (rows)")
    vertical_fov: tuple[float, float] | None = Field(
        (-25.0, 15.0), description="v1 pattern only: lowest and highest beam elevation, degrees")
    focus_fov: tuple[float, float] | None = Field(
        (-5.0, 3.0), description="v1 pattern only: band around the horizon with denser beams, degrees")
    focus_fraction: float | None = Field(
        0.5, ge=0.0, lt=1.0, description="v1 pattern only: fraction of the beams spread evenly over focus_fov")
    azimuth_resolution: float = Field(0.2, gt=0.0, le=10.0,
                                      description="degrees between columns (default: the preset's)")
    max_range: float = Field(250.0, gt=0.0, description="metres (default: the preset's datasheet range); v1 "
                             "returns: a target of reflectivity 0.8 at normal incidence is seen up to here; "
                             "physical returns: detected here with probability 0.9")
    min_range: float = Field(1.0, ge=0.0, description="metres; nearer hits are not returned")
    range_noise: float = Field(0.02, ge=0.0, le=1.0, description="std of the range error, metres "
                               "(default: the preset's)")
    dropout: float = Field(0.03, ge=0.0, lt=1.0, description="probability that any return is lost "
                           "(default: the preset's)")
    returns: Returns = Field("v1", description="return model (returns.RETURN_MODELS): 'v1' (the first world's) "
                             "or 'physical' (received power against a threshold); default: the preset's")
    sensor_height: float = Field(1.9, gt=0.0, le=10.0, description="mount height above the ground, m")

    @model_validator(mode="before")
    @classmethod
    def _preset_defaults(cls, data: Any) -> Any:
        """Fill what is not given from the preset; refuse v1-pattern keys next to a table preset."""
        if not isinstance(data, dict) or data.get("preset", "v1") not in SENSOR_PRESETS:
            return data  # an unknown preset is reported by the field, with its close matches
        name = data.get("preset", "v1")
        preset = SENSOR_PRESETS[name]
        data = dict(data)
        if preset.elevations is not None:
            given = [k for k in _PATTERN_KEYS if data.get(k) is not None]
            if given:
                raise ValueError(f"{given[0]} shapes the generated 'v1' beam pattern only: preset {name!r} has "
                                 f"its own table of {preset.beams} beams (leave {given[0]} out, or use preset 'v1')")
            data.update(dict.fromkeys(_PATTERN_KEYS))
        for key in _FROM_PRESET:
            data.setdefault(key, getattr(preset, key))
        return data

    @model_validator(mode="after")
    def _check(self) -> LidarConfig:
        if self.sensor.elevations is None:
            missing = [k for k in _PATTERN_KEYS if getattr(self, k) is None]
            if missing:
                raise ValueError(f"the generated 'v1' beam pattern needs {', '.join(missing)}")
            assert self.vertical_fov is not None and self.focus_fov is not None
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
    def sensor(self) -> SensorPreset:
        """The preset this config starts from."""
        return SENSOR_PRESETS[self.preset]

    @property
    def num_beams(self) -> int:
        """Number of beams: the preset's table, or `beams` of the generated v1 pattern."""
        table = self.sensor.elevations
        return len(table) if table is not None else int(self.beams or 0)

    @property
    def columns(self) -> int:
        """Number of azimuth steps in one revolution."""
        return max(1, round(360.0 / self.azimuth_resolution))

    @classmethod
    def sample(cls, rng: Any, choices: tuple[SensorChoice, ...] | list[SensorChoice], **fixed: Any) -> LidarConfig:
        """One scene's sensor: a choice drawn by weight, then its mounting height and azimuth step drawn
        uniformly from the choice's ranges (always three draws of `rng`, a numpy Generator).

        `fixed` (say min_range) passes through; `fixed` may not name preset, sensor_height or
        azimuth_resolution, which are drawn.
        """
        if not choices:
            raise ValueError("LidarConfig.sample needs at least one SensorChoice")
        clash = sorted({"preset", "sensor_height", "azimuth_resolution"} & set(fixed))
        if clash:
            raise ValueError(f"LidarConfig.sample draws {', '.join(clash)}: do not pass them")
        u = float(rng.random()) * sum(c.weight for c in choices)
        choice = choices[-1]
        for c in choices:
            if u < c.weight:
                choice = c
                break
            u -= c.weight
        lo, hi = choice.sensor_height
        height = lo + (hi - lo) * float(rng.random())
        v = float(rng.random())
        values: dict[str, Any] = {"preset": choice.preset, "sensor_height": height, **fixed}
        if choice.azimuth_resolution is not None:
            a_lo, a_hi = choice.azimuth_resolution
            values["azimuth_resolution"] = a_lo + (a_hi - a_lo) * v
        return cls(**values)


def _scene_kind(value: Any) -> SceneKindConfig:
    """One entry of `scenes`, validated by the SCENES registry (its `type` names the kind)."""
    try:
        cfg = SCENES.validate(value, path="scene")
    except RegistryError as exc:  # pydantic adds the item's path to a ValueError
        raise ValueError(str(exc)) from None
    if not isinstance(cfg, SceneKindConfig):
        raise ValueError(f"scene kind {cfg.type_name!r}: its config must derive from "
                         "tp_plugin.data.synthetic.scenes.SceneKindConfig (it needs a weight)")
    return cfg


SceneKind = Annotated[
    SceneKindConfig, BeforeValidator(_scene_kind), PlainSerializer(to_dict, return_type=dict),
    WithJsonSchema({"type": "object", "description": "a scene kind config: {'type': <name>, 'weight': w, ...}",
                    "properties": {"type": {"type": "string"}, "weight": {"type": "number"}}, "required": ["type"]}),
]
"""A field item holding a scene kind's validated config, dumped with its `type` (registry.to_dict)."""

DEFAULT_SCENES: tuple[dict[str, object], ...] = (
    {"type": "street", "weight": 0.3},
    {"type": "junction", "weight": 0.3},
    {"type": "parking_lot", "weight": 0.15},
    {"type": "open_area", "weight": 0.13},
    {"type": "plaza", "weight": 0.12},
)
"""The scene kinds of the default world and their shares."""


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
    scenes: tuple[SceneKind, ...] = Field(
        DEFAULT_SCENES, min_length=1, validate_default=True,
        description="scene kinds (SCENES entries) and their weights; each scene draws one kind")
    road_users: bool = Field(True, description="false renders every scene without its road users "
                             "(the same static world, ground and ego drive; no boxes)")
    sensors: tuple[SensorChoice, ...] = Field(
        DEFAULT_SENSOR_CHOICES, validate_default=True,
        description="each scene draws its LiDAR from these (preset by weight, mounting height, azimuth step); "
                    "empty: every scene is seen by `lidar` (the default when a config gives lidar and no sensors)")
    lidar: LidarConfig = Field(default_factory=LidarConfig,
                               description="the one LiDAR of every scene when `sensors` is empty")

    @model_validator(mode="before")
    @classmethod
    def _one_lidar(cls, data: Any) -> Any:
        """A config that names its `lidar` and no `sensors` means that LiDAR for every scene. One that names
        neither `scenes` nor `sensors` but a `lidar` is a config written before scene kinds existed (a saved
        run, a user's file): it meant the first world, so it keeps meaning it (the corridor kind)."""
        if isinstance(data, dict) and "lidar" in data and "sensors" not in data:
            if "scenes" not in data:
                return {**data, "sensors": (), "scenes": V1_WORLD["scenes"]}
            return {**data, "sensors": ()}
        return data

    @model_validator(mode="after")
    def _check(self) -> SyntheticConfig:
        _ordered(self.x_range, "x_range")
        _ordered(self.y_range, "y_range")
        if self.sensors and self.lidar != LidarConfig():
            raise ValueError("`lidar` is the one sensor of a world whose `sensors` is empty, but this one draws each "
                             "scene's sensor from `sensors`: set sensors to [] to use lidar, or leave lidar out")
        return self


FAST_LIDAR: dict[str, object] = {"beams": 32, "azimuth_resolution": 0.8, "focus_fraction": 0.4}
"""The cheap LiDAR of the `fast` preset: 32 beams, 450 columns, about 6k-9k points per scan."""

V1_WORLD: dict[str, object] = {"scenes": [{"type": "corridor"}], "sensors": []}
"""The world the v1 models were trained on: the corridor kind only, the v1 LiDAR (bit for bit as then)."""

PRESETS: dict[str, dict[str, object]] = {
    "paper": {},
    "fast": {"num_frames": 64, "sensors": [], "lidar": FAST_LIDAR},
    "v1": V1_WORLD,
}
"""Named overrides for DATASETS.preset_config("synthetic", name)."""
