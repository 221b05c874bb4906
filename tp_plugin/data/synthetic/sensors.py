"""Named LiDAR presets: the beam elevation tables of real spinning sensors, and per-scene sensor choices.

A preset gives what the sensor's own calibration and datasheet give: the beam elevations (degrees,
sorted from the lowest beam up, so beam index 0 is the lowest), the azimuth step at 10 Hz, the
datasheet range, the range noise, the return model and how the sensor encodes a diffuse target's
reflectivity in its intensity byte. `v1` is the generated pattern of the first synthetic world
(`LidarConfig.beams`, `vertical_fov`, `focus_*`); it keeps that world's returns.

Sources (tables typed from them, converted to degrees and sorted; per-laser order in the tests):
- hdl64e: Velodyne HDL-64E S3 factory calibration as shipped with MRPT
  (`libs/obs/src/velodyne_default_calib_hdl64e-s3.h`, `vert_correction` in radians, lasers 0-31 the
  upper block at ~1/3 deg spacing, 32-63 the lower block at ~1/2 deg); datasheet: 64 lasers,
  +2 to -24.9 deg, 120 m on cars and foliage (50 m on pavement), < 2 cm accuracy, 0.17 deg azimuth at 600 rpm.
- os1-128: the Ouster OS-1-128 whose drive ships in tests/assets/real_lidar (ouster-sdk
  `tests/pcaps/OS-1-128_v2.3.0_1024x10.json`, `beam_altitude_angles`, which the drive's points
  reproduce to 0.001 deg); the datasheet's nominal vertical field is 45 deg (+-22.5) with uniform
  spacing; this unit spans +20.95 to -21.82 deg, 0.28-0.37 deg apart (wider in the middle);
  datasheet: 120 m for an 80% target at > 90% detection probability, 1024 columns at 10 Hz, +-3 cm.
- vlp32c: Velodyne VLP-32C User Manual (63-9325), Table 9-2 laser elevations, as in VeloView's
  VLP-32c.xml and velodyne_decoder's `calib_db.cpp`: 32 lasers, +15 to -25 deg, 0.333 deg spacing
  around the horizon; datasheet: 200 m, 0.2 deg azimuth at 10 Hz, +-3 cm.
- vls128: Velodyne VLS-128 / Alpha Prime (the LiDAR of the ZOD car), laser elevations from
  velodyne_decoder's `calib_db.cpp` (same values as LidarView's Alpha Prime calibration, in radians):
  128 lasers, +15 to -25 deg, 0.11 deg apart near the horizon; datasheet: 245 m, 0.2 deg azimuth at
  10 Hz, +-3 cm; the VLS-128 manual encodes diffuse reflectivity 0-100% as bytes 0-110.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise
from typing import Annotated, Literal

from pydantic import AfterValidator, Field, model_validator

from registry import ConfigModel
from registry.errors import UnknownEntryError

Returns = Literal["v1", "physical"]


@dataclass(frozen=True)
class SensorPreset:
    """A LiDAR as its datasheet describes it; `elevations` None is the generated v1 pattern."""

    name: str
    summary: str
    elevations: tuple[float, ...] | None  # degrees, ascending (beam 0 the lowest)
    azimuth_resolution: float  # degrees per column at 10 Hz
    max_range: float  # metres: the datasheet range (see LidarConfig.max_range)
    range_noise: float  # std of the range error, metres
    dropout: float  # probability that a return is lost whatever its strength
    returns: Returns
    intensity_scale: float  # intensity (byte / 255) of a diffuse reflectivity-1 target seen head-on

    def __post_init__(self) -> None:
        e = self.elevations
        if e is not None and (len(e) < 1 or any(b <= a for a, b in pairwise(e)) or e[0] < -90 or e[-1] > 90):
            raise ValueError(f"sensor preset {self.name!r}: elevations must be strictly ascending degrees "
                             "within [-90, 90]")

    @property
    def beams(self) -> int | None:
        return None if self.elevations is None else len(self.elevations)


def _deg(values: str) -> tuple[float, ...]:
    return tuple(sorted(float(v) for v in values.split()))


# Velodyne HDL-64E S3 (MRPT's factory calibration), vert_correction converted to degrees.
_HDL64E = _deg("""
    -24.555 -24.147 -23.549 -22.966 -22.358 -21.976 -21.491 -21.064 -20.429 -19.892 -19.247 -18.923
    -18.429 -17.964 -17.368 -16.801 -16.274 -15.906 -15.385 -14.927 -14.291 -13.806 -13.163 -12.83
    -12.294 -11.913 -11.295 -10.754 -10.176 -9.744 -9.3 -8.775 -8.563 -8.219 -7.943 -7.552
    -7.23 -6.849 -6.56 -6.19 -5.889 -5.483 -5.135 -4.809 -4.53 -4.157 -3.819 -3.469
    -3.119 -2.792 -2.488 -2.091 -1.81 -1.459 -1.143 -0.756 -0.452 -0.089 0.204 0.591
    0.895 1.293 1.562 1.96
""")
# Ouster OS-1-128 (ouster-sdk metadata of the shipped drive's unit), beam_altitude_angles.
_OS1_128 = _deg("""
    20.95 20.67 20.36 20.03 19.73 19.41 19.11 18.76 18.47 18.14 17.82 17.5 17.19 16.86 16.53 16.2
    15.89 15.56 15.23 14.9 14.57 14.23 13.9 13.57 13.25 12.91 12.57 12.22 11.9 11.55 11.2 10.87
    10.54 10.18 9.84 9.51 9.15 8.81 8.47 8.11 7.78 7.43 7.08 6.74 6.39 6.04 5.7 5.34
    4.98 4.64 4.29 3.93 3.58 3.24 2.88 2.53 2.17 1.82 1.47 1.12 0.78 0.41 0.07 -0.28
    -0.64 -0.99 -1.35 -1.7 -2.07 -2.4 -2.75 -3.11 -3.46 -3.81 -4.15 -4.5 -4.86 -5.22 -5.57 -5.9
    -6.27 -6.61 -6.97 -7.3 -7.67 -8.01 -8.35 -8.69 -9.05 -9.38 -9.71 -10.07 -10.42 -10.76 -11.09 -11.43
    -11.78 -12.12 -12.46 -12.78 -13.15 -13.46 -13.8 -14.12 -14.48 -14.79 -15.11 -15.46 -15.79 -16.12 -16.45 -16.76
    -17.11 -17.44 -17.74 -18.06 -18.39 -18.72 -19.02 -19.32 -19.67 -19.99 -20.27 -20.57 -20.92 -21.22 -21.54 -21.82
""")
# Velodyne VLP-32C (User Manual Table 9-2).
_VLP32C = _deg("""
    -25 -15.639 -11.31 -8.843 -7.254 -6.148 -5.333 -4.667 -4 -3.667 -3.333 -3 -2.667 -2.333 -2 -1.667
    -1.333 -1 -0.667 -0.333 0 0.333 0.667 1 1.333 1.667 2.333 3.333 4.667 7 10.333 15
""")
# Velodyne VLS-128 / Alpha Prime (velodyne_decoder calib_db.cpp).
_VLS128 = _deg("""
    -25 -19.582 -16.042 -13.565 -11.742 -10.346 -9.244 -8.352 -7.65 -7.15 -6.85 -6.65 -6.5 -6.39 -6.28 -6.17
    -6.06 -5.95 -5.84 -5.73 -5.62 -5.51 -5.4 -5.29 -5.18 -5.07 -4.96 -4.85 -4.74 -4.63 -4.52 -4.41
    -4.3 -4.19 -4.08 -3.97 -3.86 -3.75 -3.64 -3.53 -3.42 -3.31 -3.2 -3.09 -2.98 -2.87 -2.76 -2.65
    -2.54 -2.43 -2.32 -2.21 -2.1 -1.99 -1.88 -1.77 -1.66 -1.55 -1.44 -1.33 -1.22 -1.11 -1 -0.89
    -0.78 -0.67 -0.56 -0.45 -0.34 -0.23 -0.12 -0.01 0.1 0.21 0.32 0.43 0.54 0.65 0.76 0.87
    0.98 1.09 1.2 1.31 1.42 1.53 1.64 1.75 1.86 1.97 2.08 2.19 2.3 2.41 2.52 2.63
    2.74 2.85 2.96 3.07 3.18 3.29 3.4 3.51 3.62 3.73 3.84 3.95 4.06 4.17 4.28 4.39
    4.5 4.61 4.72 4.83 4.98 5.18 5.43 5.73 6.08 6.48 6.98 7.58 8.43 9.7 11.75 15
""")

DIFFUSE_BYTE = 100.0 / 255.0  # calibrated reflectivity bytes: a diffuse 100% target reads 100 of 255

SENSOR_PRESETS: dict[str, SensorPreset] = {}
"""Every preset by name; `register_preset` adds one."""


def register_preset(preset: SensorPreset) -> SensorPreset:
    """Add a preset (a sensor of your own); a second, different preset under a taken name is refused."""
    old = SENSOR_PRESETS.get(preset.name)
    if old is not None and old != preset:
        raise ValueError(f"sensor preset {preset.name!r} is already registered")
    SENSOR_PRESETS[preset.name] = preset
    return preset


def get_preset(name: str) -> SensorPreset:
    """The preset called `name`; an unknown name is one line with the close matches and every name."""
    try:
        return SENSOR_PRESETS[name]
    except KeyError:
        raise UnknownEntryError("sensor", name, SENSOR_PRESETS, what="preset") from None


for _p in (
    SensorPreset("v1", "the first world's generated pattern: 128 beams, -25..15 deg, denser over -5..3 deg",
                 None, 0.2, 250.0, 0.02, 0.03, "v1", 1.0),
    SensorPreset("hdl64e", "Velodyne HDL-64E S3: 64 beams, +2..-24.6 deg in two blocks", _HDL64E,
                 0.1728, 120.0, 0.02, 0.01, "physical", DIFFUSE_BYTE),
    SensorPreset("os1-128", "Ouster OS-1-128: 128 uniform beams, +21..-22 deg (45 deg nominal)", _OS1_128,
                 360.0 / 1024.0, 120.0, 0.03, 0.01, "physical", DIFFUSE_BYTE),
    SensorPreset("vlp32c", "Velodyne VLP-32C: 32 beams, +15..-25 deg, 0.33 deg near the horizon", _VLP32C,
                 0.2, 200.0, 0.03, 0.01, "physical", DIFFUSE_BYTE),
    SensorPreset("vls128", "Velodyne VLS-128 / Alpha Prime (ZOD): 128 beams, +15..-25 deg, 0.11 deg at the "
                 "horizon", _VLS128, 0.2, 245.0, 0.03, 0.01, "physical", 110.0 / 255.0),
):
    register_preset(_p)


def get_preset_checked(name: str) -> SensorPreset:
    """get_preset for validators: the unknown-name error as a ValueError (pydantic adds the path)."""
    try:
        return get_preset(name)
    except UnknownEntryError as exc:
        raise ValueError(str(exc)) from None


PresetName = Annotated[str, AfterValidator(lambda name: get_preset_checked(name).name)]
"""A config field holding a sensor preset name, checked against SENSOR_PRESETS."""


class SensorChoice(ConfigModel):
    """One sensor a scene may draw: a preset, its share, and the ranges its mounting is drawn from."""

    preset: PresetName = Field(description="a sensor preset name (sensors.SENSOR_PRESETS)")
    weight: float = Field(1.0, gt=0.0, description="relative share of the scenes that draw this sensor")
    sensor_height: tuple[float, float] = Field(
        (1.5, 2.1), description="mounting height above the ground, metres, drawn uniformly from (low, high)")
    azimuth_resolution: tuple[float, float] | None = Field(
        (0.1, 0.4), description="degrees per column, drawn uniformly from (low, high); null: the preset's")

    @model_validator(mode="after")
    def _check(self) -> SensorChoice:
        for name, pair, lo, hi in (("sensor_height", self.sensor_height, 0.0, 10.0),
                                   ("azimuth_resolution", self.azimuth_resolution, 0.0, 10.0)):
            if pair is not None and not lo < pair[0] <= pair[1] <= hi:
                raise ValueError(f"{name} must be (low, high) with {lo:g} < low <= high <= {hi:g}, got {pair}")
        return self


DEFAULT_SENSOR_CHOICES: tuple[dict[str, object], ...] = (
    {"preset": "vls128", "weight": 0.35},
    {"preset": "os1-128", "weight": 0.25},
    {"preset": "hdl64e", "weight": 0.25},
    {"preset": "vlp32c", "weight": 0.15},
)
"""A suggested mix: the ZOD-like sensor most often, every real preset present, v1 left out."""
