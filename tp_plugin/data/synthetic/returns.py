"""Return models: from the geometric hit of each ray to a detected point (or none), its range and intensity.

A model is a function `(cfg, r, cos_inc, rho, rng, ideal, intensity_scale) -> (kept, range, intensity)`
over the rays that hit a surface: r the true range, cos_inc the cosine of the incidence angle, rho the
surface's near-infrared reflectivity. Rays that hit nothing (the sky) never return. `ideal` keeps
every hit, without noise. `RETURN_MODELS` maps the names `LidarConfig.returns` takes.

**v1** (the first world, kept bit for bit): a return is detected with probability
(1 - dropout) / (1 + exp((r - r_eff) / (0.08 r_eff))), r_eff = max_range sqrt(rho sqrt(cos_inc) / 0.8);
intensity = rho sqrt(cos_inc) + N(0, 0.02), in [1/255, 1].

**physical**: a diffuse (Lambertian) target filling the beam returns a power proportional to
rho cos(incidence) / r^2. Against the detection threshold, in log power,

    ln_snr = ln(rho cos_inc / 0.8) + 2 ln(max_range / r)
    p = (1 - dropout) * sigmoid(ln_snr / EDGE + ln 9)

so that an 80% target seen head-on is detected with 90% probability at `max_range` (how datasheets
state range) and a 10% one at max_range / sqrt(8), with a soft edge of EDGE in log power. Nothing is
returned beyond RANGE_LIMIT * max_range. Far and grazing ground goes dark first: on flat ground seen
from height h, cos_inc = h / r, so its power falls as r^-3. EDGE and the asphalt reflectivity
(ground.ASPHALT) are fitted (binomial likelihood) to the ground-return rate of the real Ouster
OS-1-128 drive in tests/assets against the range where each beam meets the road, with the datasheet's
120 m: docs/data.md has both curves. Range noise N(0, range_noise); intensity is the calibrated
reflectivity byte / 255 of the sensor: intensity_scale * rho * cos_inc, with a log-normal spread
INTENSITY_SPREAD, rounded to 1/255.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .config import LidarConfig

REFERENCE_REFLECTIVITY = 0.8  # v1: a target this bright at normal incidence is seen up to max_range
FALLOFF_WIDTH = 0.08  # v1: relative width of the detection-probability edge around r_eff
EDGE = 0.56  # physical: width of the detection edge in ln(received power), fitted on the Ouster drive
RANGE_LIMIT = 2.0  # physical: nothing beyond this many max_range (the Ouster drive's farthest point: 247 m)
INTENSITY_SPREAD = 0.3  # physical: std of ln(intensity) around its expected value
LN9 = float(np.log(9.0))

Apply = Callable[["LidarConfig", np.ndarray, np.ndarray, np.ndarray, np.random.Generator, bool, float],
                 tuple[np.ndarray, ...]]


def v1_returns(cfg: LidarConfig, r: np.ndarray, cos_inc: np.ndarray, rho: np.ndarray,
               rng: np.random.Generator, ideal: bool, intensity_scale: float) -> tuple[np.ndarray, ...]:
    """The first world's fading, noise and intensity (intensity_scale unused: intensity is rho seen)."""
    seen = rho * np.sqrt(np.clip(cos_inc, 0.0, 1.0))
    if ideal:
        return np.ones(len(r), bool), r, np.clip(seen, 1.0 / 255.0, 1.0)
    r_eff = cfg.max_range * np.sqrt(np.clip(seen / REFERENCE_REFLECTIVITY, 0.0, 1.0))
    with np.errstate(over="ignore", divide="ignore"):
        z = (r - r_eff) / (FALLOFF_WIDTH * np.maximum(r_eff, 1e-6))
        p_detect = (1.0 - cfg.dropout) / (1.0 + np.exp(np.minimum(z, 50.0)))
    kept = rng.random(len(r)) < p_detect
    r = r + rng.normal(0.0, cfg.range_noise, len(r))
    intensity = np.clip(seen + rng.normal(0.0, 0.02, len(r)), 1.0 / 255.0, 1.0)
    return kept, r, intensity


def detection_probability(cfg: LidarConfig, r: np.ndarray, cos_inc: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """The physical model's probability that a hit at range r returns a point (dropout included)."""
    power = np.maximum(rho * np.clip(cos_inc, 0.0, 1.0), 1e-12) / REFERENCE_REFLECTIVITY
    ln_snr = np.log(power) + 2.0 * np.log(cfg.max_range / np.maximum(r, 1e-6))
    return (1.0 - cfg.dropout) / (1.0 + np.exp(-np.clip(ln_snr / EDGE + LN9, -50.0, 50.0)))


def physical_returns(cfg: LidarConfig, r: np.ndarray, cos_inc: np.ndarray, rho: np.ndarray,
                     rng: np.random.Generator, ideal: bool, intensity_scale: float) -> tuple[np.ndarray, ...]:
    """Detection from received power (see the module docstring), range noise, intensity bytes."""
    mean = intensity_scale * rho * np.clip(cos_inc, 0.0, 1.0)
    if ideal:
        kept = np.ones(len(r), bool)
        intensity = mean
    else:
        kept = rng.random(len(r)) < detection_probability(cfg, r, cos_inc, rho)
        r = r + rng.normal(0.0, cfg.range_noise, len(r))
        intensity = mean * np.exp(rng.normal(0.0, INTENSITY_SPREAD, len(r)))
    return kept, r, np.clip(np.round(intensity * 255.0) / 255.0, 1.0 / 255.0, 1.0)


@dataclass(frozen=True)
class ReturnModel:
    """A return model: its function and how far (in max_range) a return can come from."""

    apply: Apply
    range_factor: float

    def range_limit(self, cfg: LidarConfig) -> float:
        return self.range_factor * cfg.max_range


RETURN_MODELS: dict[str, ReturnModel] = {
    "v1": ReturnModel(v1_returns, 1.0),
    "physical": ReturnModel(physical_returns, RANGE_LIMIT),
}
