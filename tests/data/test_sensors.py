"""Sensor presets against their published tables and datasheets, the real Ouster drive, and the
LidarConfig / SensorChoice rules (defaults from the preset, overrides, errors, per-scene sampling)."""

from __future__ import annotations

import glob
import os

import numpy as np
import pytest
from pydantic import ValidationError

from registry import to_dict
from tp_plugin.data.synthetic import LidarConfig, SpinningLidar
from tp_plugin.data.synthetic.sensors import (
    DEFAULT_SENSOR_CHOICES,
    SENSOR_PRESETS,
    SensorChoice,
    SensorPreset,
    register_preset,
)

from .conftest import REAL_DRIVE

# Typed from the sources, in each source's own laser order and unit (the presets store sorted degrees).
# HDL-64E S3: MRPT libs/obs/src/velodyne_default_calib_hdl64e-s3.h, vert_correction (radians), lasers 0-63.
HDL64E_S3_RAD = [
    -0.126182, -0.119537, 0.003561, 0.010307, -0.114497, -0.108036, -0.149445, -0.143444,
    -0.102780, -0.095696, -0.138635, -0.131811, -0.054439, -0.048731, -0.089616, -0.083935,
    -0.043427, -0.036488, -0.079062, -0.072558, -0.031588, -0.025460, -0.066659, -0.060551,
    0.015620, 0.022568, -0.019944, -0.013200, 0.027267, 0.034210, -0.007886, -0.001549,
    -0.390212, -0.383550, -0.197139, -0.187686, -0.375084, -0.367629, -0.428567, -0.421441,
    -0.356546, -0.347179, -0.411010, -0.400830, -0.284032, -0.277615, -0.335927, -0.330268,
    -0.268517, -0.260519, -0.321645, -0.313528, -0.249417, -0.240953, -0.303135, -0.293236,
    -0.177605, -0.170069, -0.229741, -0.223919, -0.162315, -0.153144, -0.214571, -0.207927,
]
# VLP-32C User Manual (63-9325) Table 9-2, lasers 0-31, degrees.
VLP32C_DEG = [
    -25, -1, -1.667, -15.639, -11.31, 0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148, -5.333, 1.333, 0.667, -4,
    -4.667, 1.667, 1, -3.667, -3.333, 3.333, 2.333, -2.667, -3, 7, 4.667, -2.333, -2, 15, 10.333, -1.333,
]
# VLS-128 / Alpha Prime: LidarView's calibration (velodyne_decoder calibrations/Alpha Prime.yml),
# vert_correction (radians), lasers 0-127.
VLS128_RAD = [
    -0.2049366, -0.03473205, 0.0593412, -0.09232792, -0.01361357, 0.08045968, -0.07120943, 0.02286381,
    -0.1134464, -0.01937315, 0.07470009, -0.07696902, 0.001745329, 0.1130973, -0.05585054, 0.03822271,
    -0.06736971, 0.02670354, -0.1613382, -0.03089233, 0.04782202, -0.1038471, -0.009773844, 0.0842994,
    -0.05201081, 0.04206244, -0.1096067, -0.01553343, 0.06318092, -0.08848819, 0.005585053, 0.132296,
    -0.005934119, 0.09040806, -0.06352998, 0.03054326, -0.4363323, -0.0424115, 0.05166174, -0.1000074,
    0.009424778, 0.1692969, -0.04817109, 0.04590216, -0.1335177, -0.0270526, 0.06702064, -0.08464847,
    0.05550147, -0.09616764, -0.002094395, 0.1000074, -0.07504915, 0.01902409, -0.2799857, -0.03857177,
    0.07086037, -0.08080874, 0.0132645, 0.2617994, -0.05969026, 0.03438299, -0.1195551, -0.02321288,
    -0.0980875, -0.004014257, 0.09477138, -0.06161012, 0.01710423, -0.3417704, -0.04049164, 0.05358161,
    -0.08272861, 0.01134464, 0.2050762, -0.04625123, 0.03246313, -0.124791, -0.02513274, 0.06894051,
    -0.03665191, 0.05742133, -0.09424778, -0.0001745329, 0.07853982, -0.0731293, 0.02094395, -0.2367539,
    -0.02129302, 0.07278023, -0.07888889, 0.01518436, 0.106116, -0.0577704, 0.03630285, -0.1160644,
    0.02478367, -0.1805718, -0.03281219, 0.06126106, -0.105767, -0.01169371, 0.08237954, -0.06928957,
    0.04014257, -0.1115265, -0.01745329, 0.07661995, -0.09040806, 0.003665191, 0.121824, -0.05393067,
    0.0869174, -0.06544985, 0.0286234, -0.1457699, -0.04433136, 0.04974188, -0.1019272, -0.007853982,
    0.1471312, -0.05009095, 0.0439823, -0.1076868, -0.02897247, 0.06510078, -0.08656833, 0.007504916,
]
# Ouster's published sensor geometry (the drive's metadata): lidar origin 36.18 mm above the sensor
# frame, beam origins 15.806 mm off the axis.
OUSTER_Z0, OUSTER_R0 = 0.03618, 0.015806


def table(name: str) -> np.ndarray:
    e = SENSOR_PRESETS[name].elevations
    assert e is not None
    return np.asarray(e)


def test_hdl64e_is_the_s3_calibration_in_two_blocks():
    t = table("hdl64e")
    src = np.degrees(HDL64E_S3_RAD)
    np.testing.assert_allclose(t, np.sort(src), atol=2e-3)
    upper, lower = np.sort(src[:32]), np.sort(src[32:])  # the two laser blocks of the S3
    assert upper.min() > lower.max()  # stacked, not interleaved
    assert np.mean(np.diff(upper)) == pytest.approx(1 / 3, abs=0.02)  # datasheet: ~1/3 deg upper block
    assert np.mean(np.diff(lower)) == pytest.approx(1 / 2, abs=0.02)  # ~1/2 deg lower block
    assert t.max() == pytest.approx(2.0, abs=0.1) and t.min() == pytest.approx(-24.9, abs=0.4)  # +2..-24.9


def test_os1_128_matches_the_beams_measured_on_the_real_drive():
    t = table("os1-128")
    files = sorted(glob.glob(os.path.join(REAL_DRIVE, "*.npy")))
    p = np.concatenate([np.load(f) for f in files]).astype(np.float64)
    rxy = np.hypot(p[:, 0], p[:, 1]) - OUSTER_R0
    el = np.sort(np.degrees(np.arctan2(p[:, 2] - OUSTER_Z0, rxy))[rxy > 2.0])
    rows = np.split(el, np.flatnonzero(np.diff(el) > 0.1) + 1)  # the beams are 0.34 deg apart
    assert len(rows) == 128
    np.testing.assert_allclose(t, [np.median(r) for r in rows], atol=0.01)
    # Datasheet: 128 beams spaced uniformly over a 45 deg nominal field (this unit: 0.28-0.37 deg apart,
    # wider in the middle, over 42.8 deg).
    assert np.diff(t).min() > 0.25 and np.diff(t).max() < 0.40 and 40.0 < t.max() - t.min() < 46.0


def test_vlp32c_is_the_manual_table():
    t = table("vlp32c")
    np.testing.assert_allclose(t, np.sort(VLP32C_DEG), atol=1e-9)
    assert t.min() == -25 and t.max() == 15
    band = t[(t >= -4.0) & (t <= 1.7)]  # dense near the horizon: 1/3 deg steps
    np.testing.assert_allclose(np.diff(band), 1 / 3, atol=2e-3)
    assert np.diff(t).max() > 4.0  # and sparse at the edges


def test_vls128_is_the_alpha_prime_calibration():
    t = table("vls128")
    np.testing.assert_allclose(t, np.sort(np.degrees(VLS128_RAD)), atol=2e-3)
    assert t.min() == pytest.approx(-25) and t.max() == pytest.approx(15)
    d = np.diff(t)
    assert d.min() == pytest.approx(0.11, abs=2e-3)  # datasheet: 0.11 deg minimum vertical resolution
    assert (d < 0.12).sum() > 100  # dense at the horizon


@pytest.mark.parametrize("name", ["hdl64e", "os1-128", "vlp32c", "vls128"])
def test_the_lidar_fires_the_preset_table(name):
    lidar = SpinningLidar(LidarConfig(preset=name))
    np.testing.assert_allclose(np.degrees(lidar.elevation), table(name), atol=1e-12)
    assert lidar.cfg.num_beams == len(table(name))


def test_preset_defaults_overrides_and_round_trip():
    os1 = LidarConfig(preset="os1-128")
    assert os1.columns == 1024 and os1.max_range == 120.0 and os1.returns == "physical"
    assert os1.beams is None and os1.vertical_fov is None
    mine = LidarConfig(preset="os1-128", azimuth_resolution=0.2, max_range=90.0, returns="v1")
    assert mine.columns == 1800 and mine.max_range == 90.0 and mine.returns == "v1"
    for cfg in (os1, mine, LidarConfig(), LidarConfig(beams=32, azimuth_resolution=0.8)):
        assert LidarConfig(**to_dict(cfg)) == cfg
    v1 = LidarConfig()
    assert (v1.preset, v1.beams, v1.columns, v1.max_range, v1.returns) == ("v1", 128, 1800, 250.0, "v1")


def test_config_errors_are_one_line_with_close_matches():
    with pytest.raises(ValidationError) as err:
        LidarConfig(preset="os1_128")
    assert "did you mean 'os1-128'" in str(err.value)
    with pytest.raises(ValidationError, match="beams shapes the generated 'v1' beam pattern only: preset 'hdl64e'"):
        LidarConfig(preset="hdl64e", beams=64)
    with pytest.raises(ValidationError, match="focus_fov"):
        LidarConfig(preset="vls128", focus_fov=(-2.0, 2.0))
    with pytest.raises(ValidationError, match="needs beams"):
        LidarConfig(beams=None)
    with pytest.raises(ValidationError, match="sensor_height must be"):
        SensorChoice(preset="vlp32c", sensor_height=(2.1, 1.5))
    with pytest.raises(ValueError, match="already registered"):
        register_preset(SensorPreset("v1", "another", (0.0,), 0.2, 100.0, 0.02, 0.0, "v1", 1.0))
    with pytest.raises(ValueError, match="strictly ascending"):
        SensorPreset("bad", "unsorted", (1.0, 0.0), 0.2, 100.0, 0.02, 0.0, "v1", 1.0)


def test_sample_draws_presets_by_weight_and_mountings_in_range():
    choices = tuple(SensorChoice(**c) for c in DEFAULT_SENSOR_CHOICES)
    rng = np.random.default_rng(0)
    drawn = [LidarConfig.sample(rng, choices, min_range=0.5) for _ in range(2000)]
    weights = np.array([c.weight for c in choices]) / sum(c.weight for c in choices)
    counts = np.array([sum(d.preset == c.preset for d in drawn) for c in choices])
    sigma = np.sqrt(2000 * weights * (1 - weights))
    assert np.all(np.abs(counts - 2000 * weights) < 4 * sigma), counts  # binomial oracle
    h = np.array([d.sensor_height for d in drawn])
    a = np.array([d.azimuth_resolution for d in drawn])
    assert h.min() >= 1.5 and h.max() <= 2.1 and a.min() >= 0.1 and a.max() <= 0.4
    assert abs(np.mean(h) - 1.8) < 0.02 and abs(np.mean(a) - 0.25) < 0.01  # uniform draws
    assert all(d.min_range == 0.5 for d in drawn)
    same = [LidarConfig.sample(np.random.default_rng(5), choices) for _ in range(2)]
    assert same[0] == same[1]
    keep = LidarConfig.sample(rng, (SensorChoice(preset="hdl64e", azimuth_resolution=None),))
    assert keep.azimuth_resolution == SENSOR_PRESETS["hdl64e"].azimuth_resolution
    with pytest.raises(ValueError, match="draws sensor_height"):
        LidarConfig.sample(rng, choices, sensor_height=1.7)
