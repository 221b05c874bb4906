"""The road a scene is built around, in arc-length (Frenet) coordinates, and the ego's speed profile.

A road is a planar curve given by its curvature along the arc length s: straight (zero), curved
(constant) or turning (a 90 degree arc between straight parts). Lanes, sidewalks and buildings are
placed at lateral offsets d from it (d > 0 to the left of the driving direction), so everything
follows the road's bends. The ego drives its centre line, d = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from .paths import STEP, Path

RoadKind = Literal["straight", "curved", "turning"]
ROAD_KINDS: tuple[RoadKind, ...] = ("straight", "curved", "turning")


@dataclass(frozen=True)
class Road(Path):
    """A curve tabulated from s_min to s_max: positions (x, y) and heading at every STEP metres."""

    kind: RoadKind
    curvature: np.ndarray  # (K,) 1/m, positive turns left

    @classmethod
    def from_curvature(cls, kind: RoadKind, s_min: float, s_max: float, curvature_fn) -> Road:
        """Integrate heading and position from a curvature function kappa(s), with s = 0 at the origin."""
        n_neg = int(np.ceil(-s_min / STEP))
        n_pos = int(np.ceil(s_max / STEP))
        s = np.arange(-n_neg, n_pos + 1, dtype=np.float64) * STEP
        kappa = np.asarray(curvature_fn(s), dtype=np.float64)
        zero = n_neg  # index of s == 0
        # Trapezoidal integration outward from s = 0 (heading 0, position (0, 0)), forward and
        # backward separately, so a sample's value does not depend on how far the table reaches.
        dtheta = 0.5 * (kappa[1:] + kappa[:-1]) * STEP
        heading = np.zeros(len(s))
        heading[zero + 1:] = np.cumsum(dtheta[zero:])
        heading[:zero] = -np.cumsum(dtheta[:zero][::-1])[::-1]
        # Midpoint headings per step keep the integration second order.
        mid = 0.5 * (heading[1:] + heading[:-1])
        steps = np.stack([np.cos(mid), np.sin(mid)], axis=1) * STEP
        xy = np.zeros((len(s), 2))
        xy[zero + 1:] = np.cumsum(steps[zero:], axis=0)
        xy[:zero] = -np.cumsum(steps[:zero][::-1], axis=0)[::-1]
        return cls(s=s, xy=xy, heading=heading, kind=kind, curvature=kappa)

    def curvature_at(self, s: np.ndarray) -> np.ndarray:
        return np.interp(s, self.s, self.curvature)


def make_road(kind: RoadKind, rng: np.random.Generator, s_min: float, s_max: float) -> Road:
    """A random road of the given kind covering [s_min, s_max]."""
    if kind == "straight":
        return Road.from_curvature(kind, s_min, s_max, np.zeros_like)
    if kind == "curved":
        constant = float(rng.choice([-1.0, 1.0]) / rng.uniform(150.0, 800.0))
        return Road.from_curvature(kind, s_min, s_max, lambda s: np.full_like(s, constant))
    radius = float(rng.uniform(20.0, 40.0))
    sign = float(rng.choice([-1.0, 1.0]))
    length = 0.5 * np.pi * radius
    start = float(rng.uniform(-0.8 * length, -3.0))  # the ego (s = 0 at the keyframe) is in the turn
    ramp = 4.0  # metres of clothoid-like entry and exit

    def kappa(s: np.ndarray) -> np.ndarray:
        up = np.clip((s - start) / ramp, 0.0, 1.0)
        down = np.clip((start + length + ramp - s) / ramp, 0.0, 1.0)
        return sign / radius * np.minimum(up, down)

    return Road.from_curvature(kind, s_min, s_max, kappa)


@dataclass(frozen=True)
class SpeedProfile:
    """Ego speed v(t) = clip(v0 + a t, 0, v_max) for any t (negative: before the keyframe).

    `distance(t)` is its exact signed integral with s(0) = 0: the ego is at s = 0 at the keyframe.
    """

    v0: float
    accel: float
    v_max: float = 30.0

    def speed(self, t: ArrayLike) -> np.ndarray:
        return np.clip(self.v0 + self.accel * np.asarray(t, dtype=np.float64), 0.0, self.v_max)

    def distance(self, t: ArrayLike) -> np.ndarray:
        return travelled(np.float64(self.v0), np.float64(self.accel), np.float64(self.v_max), t)


def travelled(v0: ArrayLike, accel: ArrayLike, v_max: ArrayLike, t: ArrayLike) -> np.ndarray:
    """Signed distance s(t), s(0) = 0, of speeds v(tau) = v0 + a tau clipped to [0, v_max] (any t).

    Elementwise over broadcast arrays (one speed profile per road user). With a = 0 the speed is the
    constant v0, which may be negative (a road user driving its path backwards: the v1 world's
    oncoming traffic).
    """
    v0, accel, v_max, t = (np.asarray(v, np.float64) for v in (v0, accel, v_max, t))
    steady = accel == 0.0
    a = np.where(steady, 1.0, accel)
    t_stop, t_max = -v0 / a, (v_max - v0) / a
    lo, hi = np.minimum(t_stop, t_max), np.maximum(t_stop, t_max)  # the speed is not clipped in between
    c = np.clip(t, lo, hi)
    # v(tau) = v0 + a clip(tau, lo, hi), so s(t) = v0 t + a * integral_0^t clip(tau, lo, hi) dtau.
    g = 0.5 * c * c + hi * np.maximum(t - hi, 0.0) - lo * np.maximum(lo - t, 0.0)
    return np.where(steady, v0 * t, v0 * t + accel * g)


def speed_at(v0: ArrayLike, accel: ArrayLike, v_max: ArrayLike, t: ArrayLike) -> np.ndarray:
    """The speed whose integral `travelled` is: v0 when a = 0, else clip(v0 + a t, 0, v_max)."""
    v0, accel, v_max, t = (np.asarray(v, np.float64) for v in (v0, accel, v_max, t))
    return np.where(accel == 0.0, v0 * np.ones_like(t), np.clip(v0 + accel * t, 0.0, v_max))


def make_speed_profile(kind: RoadKind, rng: np.random.Generator) -> SpeedProfile:
    """Varying ego speeds at the keyframe (and accelerations around it): sometimes standing, slower in turns."""
    if kind == "turning":
        return SpeedProfile(float(rng.uniform(3.0, 9.0)), float(rng.uniform(-1.0, 1.0)))
    if rng.random() < 0.1:
        return SpeedProfile(0.0, 0.0)
    return SpeedProfile(float(rng.uniform(2.0, 25.0)), float(rng.uniform(-2.0, 2.0)))
