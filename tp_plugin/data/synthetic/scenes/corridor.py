"""The v1 world's scene kind, `corridor`: one road, the ego on its centre line, two cross-sections.

Everything is placed in the road's Frenet coordinates (arc length s, lateral offset d, left > 0): a road
(straight, curved or a 90 degree turn) in an URBAN or SUBURBAN layout, vehicles in lanes and parking
strips heading along it, cyclists in bike lanes, pedestrians on sidewalks and sometimes crossing,
buildings, poles, trees and fences. Content is drawn per 50 m road segment from a generator seeded by
(seed, scene id, segment), so a scene is the same whatever time span is asked of it. This is the world
the v1 models were trained on, kept draw for draw (the `v1` dataset preset renders it bit for bit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from tp_plugin.registries import SCENES

from ...types import class_id
from .. import props, shapes
from ..paths import PathTable
from ..primitives import Primitives
from ..road import ROAD_KINDS, Road, make_road, make_speed_profile
from ..scene import Agents, EgoTrack, Scene
from .base import SceneKindConfig

SEGMENT = 50.0  # metres of road per content generator
BEHIND, AHEAD = 200.0, 300.0  # metres of road populated behind the earliest ego position and ahead of s = 0
MIN_SPAN = (-350.0, 450.0)  # always populated, so histories up to ~3 s see the very same scene
MAX_AGENT_SPEED = 25.0

VEHICLE, VULNERABLE, PEDESTRIAN = class_id("Vehicle"), class_id("VulnerableVehicle"), class_id("Pedestrian")


class CorridorConfig(SceneKindConfig):
    """The v1 corridor: no options besides its weight (its draws are frozen)."""

    urban: float = Field(0.6, ge=0.0, le=1.0, description="share of urban (else suburban) cross-sections")


class CorridorScenes:
    """Scenes of the `corridor` kind."""

    def __init__(self, cfg: CorridorConfig) -> None:
        self.cfg = cfg

    def generate(self, seed: int, scene_id: int, history: float, density: float, clutter: float) -> Scene:
        return generate_scene(seed, scene_id, history, density, clutter, urban=self.cfg.urban)


@dataclass(frozen=True)
class Layout:
    """Cross-section of a road type: lateral offsets (m) of lanes, parking, sidewalks and buildings."""

    same_lanes: tuple[float, ...]  # lanes driven in the ego's direction; the ego drives the first
    oncoming_lanes: tuple[float, ...]
    bike_lanes: tuple[tuple[float, int], ...]  # (d, direction +1 / -1)
    parking: tuple[float, ...]
    sidewalks: tuple[tuple[float, float], ...]  # (centre d, half width)
    pole_lines: tuple[float, ...]
    tree_bands: tuple[tuple[float, float], ...]  # (d_from, d_to)
    facades: tuple[float, ...]  # signed d where building fronts start (sign: side)
    building_size: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]  # length, depth, height
    gap_probability: float
    vehicle_rate: float  # probability that a 15 m lane slot holds a vehicle
    pedestrian_rate: float  # probability per 4 m of sidewalk
    cyclist_rate: float  # probability per 10 m of bike lane
    parked_rate: float  # probability per 6.5 m of parking lane


URBAN = Layout(
    same_lanes=(0.0, -3.5), oncoming_lanes=(3.5, 7.0), bike_lanes=((-5.6, 1), (9.1, -1)),
    parking=(-7.6, 11.1), sidewalks=((-10.4, 1.5), (13.9, 1.5)), pole_lines=(-9.2, 12.7),
    tree_bands=((-11.3, -11.8), (14.8, 15.3)), facades=(-12.4, 15.9),
    building_size=((8.0, 30.0), (8.0, 20.0), (3.5, 15.0)), gap_probability=0.35,
    vehicle_rate=0.35, pedestrian_rate=0.12, cyclist_rate=0.08, parked_rate=0.45,
)
SUBURBAN = Layout(
    same_lanes=(0.0,), oncoming_lanes=(3.5,), bike_lanes=((-2.7, 1), (6.2, -1)),
    parking=(), sidewalks=((-4.6, 0.9), (8.1, 0.9)), pole_lines=(-3.9, 7.4),
    tree_bands=((-8.0, -30.0), (11.5, 33.5)), facades=(-16.0, 19.5),
    building_size=((7.0, 14.0), (7.0, 12.0), (3.5, 8.0)), gap_probability=0.7,
    vehicle_rate=0.3, pedestrian_rate=0.03, cyclist_rate=0.05, parked_rate=0.0,
)


def generate_scene(seed: int, scene_id: int, history: float, density: float = 1.0,
                   clutter: float = 1.0, urban: float = 0.6) -> Scene:
    """The scene `scene_id` of world `seed`, populated for `history` seconds of drive up to the keyframe.

    Time t = 0 is the keyframe, with the ego at s = 0; earlier scans have t < 0.
    """
    if not history >= 0:
        raise ValueError(f"history must be >= 0 seconds, got {history!r}")
    rng = np.random.default_rng([seed, scene_id, 1])
    kind = ROAD_KINDS[int(rng.choice(len(ROAD_KINDS), p=[0.4, 0.35, 0.25]))]  # the same draw as choosing the names
    environment = "urban" if rng.random() < urban else "suburban"
    layout = URBAN if environment == "urban" else SUBURBAN
    speed = make_speed_profile(kind, rng)
    lane_speed = {d: _lane_speed(rng) for d in layout.same_lanes + layout.oncoming_lanes}
    lane_speed[layout.same_lanes[0]] = max(0.0, speed.v0 + float(rng.uniform(-2.0, 2.0)))
    drift = MAX_AGENT_SPEED * history
    s_lo = min(MIN_SPAN[0], float(speed.distance(-history)) - BEHIND - drift)
    s_hi = max(MIN_SPAN[1], AHEAD + drift)
    road = make_road(kind, rng, s_lo - drift - 20.0, s_hi + drift + 20.0)
    builder = _Builder(road)
    for k in range(int(np.floor(s_lo / SEGMENT)), int(np.floor(s_hi / SEGMENT)) + 1):
        seg_rng = np.random.default_rng([seed, scene_id, 2, k + 1_000_000])
        builder.segment(k, seg_rng, layout, lane_speed, density, clutter)
    return Scene(scene_id, "corridor", environment, PathTable([road]), EgoTrack(road, speed), builder.agents(),
                 builder.static_primitives())


def _lane_speed(rng: np.random.Generator) -> float:
    if rng.random() < 0.12:
        return 0.0  # queued traffic
    return float(rng.uniform(4.0, 22.0))


class _Builder:
    """Collects agents and static solids while segments are generated; places them in one go."""

    def __init__(self, road: Road) -> None:
        self.road = road
        self.rows: list[tuple] = []  # agent rows
        self.shape_rows: list[shapes.Row] = []
        self.shape_owner: list[int] = []
        self.static_items: list[tuple[float, float, float, float, int]] = []  # s, d, yaw, span, rows
        self.static_rows: list[shapes.Row] = []
        self.bodies: list[str] = []  # template name per agent row

    def _fits(self, s: np.ndarray, d: np.ndarray, span: np.ndarray) -> np.ndarray:
        """False on the inner side of a tight bend, where offset curves fold over."""
        ok = np.ones(len(s), bool)
        for f in (-0.5, 0.0, 0.5):
            ok &= 1.0 - d * self.road.curvature_at(s + f * span) > 0.5
        return ok

    def agent(self, track_id: int, label: int, size, s0, d0, vs=0.0, vd=0.0, heading=0.0,
              d_range=None, rows=(), body: str = "") -> None:
        d_lo, d_hi = d_range if d_range is not None else (d0, d0)
        self.bodies.append(body)
        row = len(self.rows)
        self.rows.append((track_id, label, *size, s0, d0, vs, vd, d_lo, d_hi, heading))
        self.shape_rows.extend(rows)
        self.shape_owner.extend([row] * len(rows))

    def place_static(self, s: float, d: float, rows: list[shapes.Row], yaw: float = 0.0, span: float = 0.0) -> None:
        """Template rows to stand at Frenet (s, d), turned by the road heading plus `yaw`."""
        if rows:
            self.static_items.append((s, d, yaw, span, len(rows)))
            self.static_rows.extend(rows)

    # -- one segment ------------------------------------------------------------------------------
    def segment(self, k: int, rng: np.random.Generator, lay: Layout, lane_speed: dict[float, float],
                density: float, clutter: float) -> None:
        s0, s1 = k * SEGMENT, (k + 1) * SEGMENT
        ids = iter(range((k + 100_000) * 1000, (k + 100_001) * 1000))
        # Vehicles in the lanes (5% motorcycles), never on top of the ego at t = 0.
        for d in lay.same_lanes + lay.oncoming_lanes:
            direction = 1.0 if d in lay.same_lanes else -1.0
            for slot in np.arange(s0 + 7.5, s1, 15.0):
                if rng.random() >= lay.vehicle_rate * density:
                    continue
                s = float(slot + rng.uniform(-1.0, 1.0))
                if d == lay.same_lanes[0] and -20.0 < s < 15.0:
                    continue
                self._vehicle(next(ids), rng, s, d + float(rng.uniform(-0.3, 0.3)),
                              direction * lane_speed[d], 0.0 if direction > 0 else np.pi)
        for d in lay.parking:
            for slot in np.arange(s0 + 3.25, s1, 6.5):
                if rng.random() < lay.parked_rate * density:
                    self._vehicle(next(ids), rng, float(slot + rng.uniform(-0.5, 0.5)), d, 0.0,
                                  float(rng.choice([0.0, np.pi]) + rng.normal(0, 0.03)), parked=True)
        for d, direction in lay.bike_lanes:
            for slot in np.arange(s0 + 5.0, s1, 10.0):
                if rng.random() < lay.cyclist_rate * density:
                    size = (rng.uniform(1.6, 2.0), rng.uniform(0.6, 0.8), rng.uniform(1.5, 1.85))
                    v = 0.0 if rng.random() < 0.1 else float(rng.uniform(3.0, 8.0))
                    self.agent(next(ids), VULNERABLE, size, float(slot), d, direction * v, 0.0,
                               0.0 if direction > 0 else np.pi, rows=shapes.cyclist(*size, rng), body="cyclist")
        for d, half in lay.sidewalks:
            for slot in np.arange(s0 + 2.0, s1, 4.0):
                if rng.random() < lay.pedestrian_rate * density:
                    size = _pedestrian_size(rng)
                    v = 0.0 if rng.random() < 0.3 else float(rng.uniform(0.6, 1.8)) * float(rng.choice([-1, 1]))
                    dd = d + float(rng.uniform(-0.6, 0.6)) * half
                    self.agent(next(ids), PEDESTRIAN, size, float(slot), dd, v, 0.0,
                               0.0 if v >= 0 else np.pi, rows=shapes.pedestrian(*size, rng), body="pedestrian")
        if lay.pedestrian_rate > 0.05 and rng.random() < 0.25 * density:  # someone crossing the road
            (d_a, _), (d_b, _) = lay.sidewalks
            size = _pedestrian_size(rng)
            forward = rng.random() < 0.5
            start = d_a if forward else d_b
            speed = float(rng.uniform(0.8, 1.6))
            self.agent(next(ids), PEDESTRIAN, size, float(rng.uniform(s0, s1)),
                       start + float(rng.uniform(0.0, abs(d_b - d_a))) * (1 if forward else -1),
                       0.0, speed if forward else -speed, np.pi / 2 if forward else -np.pi / 2,
                       d_range=(min(d_a, d_b), max(d_a, d_b)), rows=shapes.pedestrian(*size, rng), body="pedestrian")
        self._clutter(rng, lay, s0, s1, clutter)

    def _vehicle(self, track_id: int, rng: np.random.Generator, s: float, d: float, v: float,
                 heading: float, parked: bool = False) -> None:
        u = rng.random()
        if not parked and u < 0.05:
            size = (rng.uniform(1.9, 2.3), rng.uniform(0.7, 0.95), rng.uniform(1.4, 1.7))
            self.agent(track_id, VULNERABLE, size, s, d, v, 0.0, heading, rows=shapes.motorcycle(*size, rng),
                       body="motorcycle")
        elif not parked and u < 0.15:
            size = (rng.uniform(7.0, 12.0), rng.uniform(2.4, 2.6), rng.uniform(2.8, 3.8))
            self.agent(track_id, VEHICLE, size, s, d, v, 0.0, heading, rows=shapes.truck(*size, rng), body="truck")
        else:
            size = (np.clip(rng.normal(4.5, 0.35), 3.6, 5.4), np.clip(rng.normal(1.88, 0.08), 1.65, 2.1),
                    np.clip(rng.normal(1.58, 0.12), 1.35, 2.0))
            self.agent(track_id, VEHICLE, size, s, d, v, 0.0, heading, rows=shapes.car(*size, rng), body="car")

    def _clutter(self, rng: np.random.Generator, lay: Layout, s0: float, s1: float, amount: float) -> None:
        for facade in lay.facades:
            side = float(np.sign(facade))
            s = s0
            while s < s1:
                (l_lo, l_hi), (dp_lo, dp_hi), (h_lo, h_hi) = lay.building_size
                length = min(float(rng.uniform(l_lo, l_hi)), s1 - s)
                if length > 3.0 and rng.random() >= lay.gap_probability:
                    depth = float(rng.uniform(dp_lo, dp_hi))
                    height = float(rng.uniform(h_lo, h_hi))
                    d = facade + side * (float(rng.uniform(0.0, 4.0)) + depth / 2)
                    rows = [shapes.box(-length / 2, length / 2, -depth / 2, depth / 2, 0.0, height,
                                        float(rng.uniform(0.2, 0.7)))]
                    self.place_static(s + length / 2, d, rows, span=length)
                s += length + float(rng.uniform(0.0, 6.0))
        for d in lay.pole_lines:
            for s in np.arange(s0 + rng.uniform(0, 30), s1, rng.uniform(25.0, 35.0)):
                if rng.random() < min(1.0, 0.9 * amount):
                    self.place_static(float(s), d, props.pole(rng))
        for d_a, d_b in lay.tree_bands:
            n = rng.poisson(max(abs(d_b - d_a) / 3.0, 1.5) * 0.6 * amount)
            for _ in range(n):
                s, d = float(rng.uniform(s0, s1)), float(rng.uniform(min(d_a, d_b), max(d_a, d_b)))
                self.place_static(s, d, props.tree(rng) if rng.random() < 0.6 else props.bush(rng))
        if rng.random() < 0.5 * amount:  # a fence or guard rail along one side
            d = float(rng.choice(lay.pole_lines)) + float(rng.uniform(-0.4, 0.4))
            start = float(rng.uniform(s0, s1 - 10.0))
            length = float(rng.uniform(5.0, s1 - start))
            rows = [shapes.box(-length / 2, length / 2, -0.04, 0.04, 0.0, float(rng.uniform(0.8, 1.6)),
                                float(rng.uniform(0.2, 0.5)))]
            self.place_static(start + length / 2, d, rows, span=length)

    # -- results ----------------------------------------------------------------------------------
    def agents(self) -> Agents:
        rows = np.array(self.rows, dtype=np.float64).reshape(-1, 12)
        keep = self._fits(rows[:, 5], rows[:, 6], np.zeros(len(rows)))
        new_index = np.cumsum(keep) - 1
        owner = np.asarray(self.shape_owner, np.int64)
        kept_rows = keep[owner] if len(owner) else np.zeros(0, bool)
        shape = shapes.rows_to_primitives(self.shape_rows, new_index[owner] if len(owner) else [])
        shape = shape.take(np.flatnonzero(kept_rows))
        rows = rows[keep]
        n = len(rows)
        return Agents(
            track_id=rows[:, 0].astype(np.int64), label=rows[:, 1].astype(np.int64), size=rows[:, 2:5],
            path=np.zeros(n, np.int64), s0=rows[:, 5], v0=rows[:, 7], accel=np.zeros(n),
            v_max=np.full(n, MAX_AGENT_SPEED), d0=rows[:, 6], vd=rows[:, 8], d_lo=rows[:, 9], d_hi=rows[:, 10],
            heading=rows[:, 11], shape=shape, body=np.asarray(self.bodies, dtype="<U16")[keep])

    def static_primitives(self) -> Primitives:
        if not self.static_items:
            return Primitives.empty()
        s, d, yaw, span, n = np.array(self.static_items, dtype=np.float64).T
        owner = np.repeat(np.arange(len(s)), n.astype(np.int64))
        xy, theta = self.road.to_world(s, d)
        rot = (theta + yaw)[owner]
        local = shapes.rows_to_primitives(self.static_rows, np.full(len(owner), -1))
        c, si = np.cos(rot), np.sin(rot)
        center = np.stack([xy[owner, 0] + c * local.center[:, 0] - si * local.center[:, 1],
                           xy[owner, 1] + si * local.center[:, 0] + c * local.center[:, 1], local.center[:, 2]], 1)
        placed = local.placed(center, local.yaw + rot)
        return placed.take(np.flatnonzero(self._fits(s, d, span)[owner]))


def _pedestrian_size(rng: np.random.Generator) -> tuple[float, float, float]:
    height = float(np.clip(rng.normal(1.72, 0.1), 1.4, 2.0))
    return float(rng.uniform(0.5, 0.9)), float(rng.uniform(0.55, 0.9)), height


@SCENES.register("corridor", config=CorridorConfig,
                 summary="the v1 world: one road, the ego on its centre line, urban or suburban cross-section")
def build_corridor(cfg: CorridorConfig) -> CorridorScenes:
    """Scenes of the v1 corridor."""
    return CorridorScenes(cfg)
