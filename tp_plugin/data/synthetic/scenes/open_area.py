"""The `open_area` kind: a country road through open land, no buildings.

The road is straight, gently curved or a bend of 60-300 m radius (the ego sees the scene at any angle
to its own axis), two lanes with gravel shoulders, no curbs. Beside it: fields (grass), tree lines,
hedgerows, bushes, forest edges, hay bales, a trailer left at a field gate, fences and guard rails;
the ground rises or falls beyond a hinge line beside or ahead of the road. Traffic is sparse and fast;
cyclists and walkers use the shoulders; now and then a car stands on the shoulder.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from tp_plugin.registries import SCENES

from .. import props, shapes
from ..ground import MAX_GRADE, Ground
from ..paths import Path
from ..road import Road, RoadKind, SpeedProfile
from ..scene import Scene
from . import streets
from .base import PopulatedConfig
from .world import World, draw_density, reach, scene_rngs, segment_key

GRASS_REFLECTIVITY = (0.35, 0.55)
FIELD = {"tree": 0.35, "bush": 0.35, "bale": 0.15, "trailer": 0.05, "hedge": 0.07, "barrier": 0.03}
"""What stands in a field, by share."""


class OpenAreaConfig(PopulatedConfig):
    """Options of the `open_area` kind."""

    density: tuple[float, float] = Field((0.1, 1.5), description="per-scene multiplier of the road-user rates, "
                                         "drawn log-uniformly in [low, high]")
    bend: float = Field(0.35, ge=0.0, le=1.0, description="share of roads with a bend of 60-300 m radius")
    slope: float = Field(0.6, ge=0.0, le=1.0, description="share of scenes whose ground is graded beyond a hinge")
    forest: float = Field(0.3, ge=0.0, le=1.0, description="share of road sides along a forest edge")


class OpenAreaScenes:
    def __init__(self, cfg: OpenAreaConfig) -> None:
        self.cfg = cfg

    def generate(self, seed: int, scene_id: int, history: float, density: float, clutter: float) -> Scene:
        cfg, rngs = self.cfg, scene_rngs(seed, scene_id)
        rng = rngs(1)
        dens = draw_density(rng, cfg.density, cfg.empty, density)
        w = float(rng.uniform(2.9, 3.5))
        shoulder = float(rng.uniform(0.4, 2.0))
        xs = streets.CrossSection((1, 1), w, (0.0, 0.0), (0.0, 0.0), (shoulder, shoulder), 0.0, (0.0, 0.0))
        road_kind: RoadKind
        if rng.random() < cfg.bend:
            radius = float(rng.uniform(60.0, 300.0)) * float(rng.choice([-1.0, 1.0]))
            start = float(rng.uniform(-80.0, 20.0))
            length = float(rng.uniform(0.3, 1.0)) * np.pi / 2 * abs(radius)

            def kappa(s: np.ndarray) -> np.ndarray:
                return np.where((s > start) & (s < start + length), 1.0 / radius, 0.0)
            kind, bend = "bend", 1.0 / abs(radius)
            road_kind = "turning"
        else:
            c = float(rng.choice([0.0, 1.0]) * rng.choice([-1.0, 1.0]) / rng.uniform(400.0, 1500.0))

            def kappa(s: np.ndarray) -> np.ndarray:
                return np.full_like(s, c)
            kind, bend = ("curved" if c else "straight"), abs(c)
            road_kind = "curved" if c else "straight"
        v_ego = float(rng.uniform(8.0, 22.0))
        stopped = rng.random() < 0.1
        speed = SpeedProfile(0.0, 0.0) if stopped else SpeedProfile(v_ego, float(rng.uniform(-1.0, 1.0)), 25.0)
        back = reach(250.0, history, 25.0)
        road = Road.from_curvature(road_kind, -(back + 60.0), 420.0, kappa)
        st = streets.Street(road, xs, -back, 400.0, (2,), ("open", "open"), bend=bend)
        world = World()
        streets.lay(world, st)
        lanes = streets.lane_paths(world, st)
        ground = None
        if rng.random() < cfg.slope:
            grade = float(rng.uniform(0.03, MAX_GRADE * 0.8)) * float(rng.choice([-1.0, 1.0]))
            if rng.random() < 0.5:  # the land beside the road rises or falls
                side = float(rng.choice([-1.0, 1.0]))
                hx, hy, h = st.pose(0.0, side * (xs.sidewalk_span(1)[1] + float(rng.uniform(2.0, 15.0))))
                direction = (-side * np.sin(h), side * np.cos(h))
            else:  # the road climbs or dips ahead
                hx, hy, h = st.pose(float(rng.uniform(35.0, 90.0)), 0.0)
                direction = (np.cos(h), np.sin(h))
            ground = Ground(hinge=(hx, hy), direction=(float(direction[0]), float(direction[1])), grade=grade)
        sides = {side: rng.random() < cfg.forest for side in (-1, 1)}
        ego_lane = lanes[(-1, 0)]
        if stopped:
            shoulder_d = -(xs.curb_d(-1) + shoulder / 2 - 0.3)
            ego_lane = world.add_path(road.offset(shoulder_d))
        lane_speed = {key: (float(rng.uniform(12.0, 24.0)), 0.0) for key in lanes}
        lane_speed[(-1, 0)] = (max(0.0, v_ego + float(rng.uniform(-2.0, 2.0))), 0.0)
        for k, lo, hi in streets.segments(st):
            seg = rngs(2, segment_key(k))
            for side in (-1, 1):
                self._land(world, st, side, lo, hi, seg, clutter, sides[side])
            for (side, i), path in lanes.items():
                a, b = (lo, hi) if side < 0 else (-hi, -lo)
                streets.traffic(world, path, a, b, seg, 0.4 * dens, lane_speed[(side, i)], shapes.TRAFFIC)
            streets.cyclists(world, st, lanes, lo, hi, seg, 0.06 * dens)
            streets.people(world, st, lo, hi, seg, 0.03 * dens, history)
            if seg.random() < 0.3 * min(dens, 1.5):  # a car on the shoulder
                side = int(seg.choice([-1, 1]))
                x, y, h = st.pose(float(seg.uniform(lo, hi)), side * (xs.curb_d(side) + shoulder / 2 + 0.4))
                path = world.add_path(Path.straight((x, y), h + (0.0 if side < 0 else np.pi), 1.0, before=1.0))
                world.road_user(shapes.draw_body(seg, shapes.PARKED), path, 0.0, 0.0, seg)
        sloped = ", slope" if ground is not None else ""
        return world.finish(scene_id, "open_area", f"{kind} road{sloped}", ego_lane, speed, ground=ground)

    @staticmethod
    def _land(world: World, st: streets.Street, side: int, lo: float, hi: float, rng: np.random.Generator,
              clutter: float, forest: bool) -> None:
        edge = st.xs.sidewalk_span(side)[1]
        if -150.0 <= lo < 250.0 and round(lo / streets.SEGMENT) % 2 == 0:  # fields near the ego, 100 m a patch
            x, y, h = st.pose(lo + streets.SEGMENT, side * (edge + 40.0))
            world.patch(x, y, h, streets.SEGMENT, 39.5, float(rng.uniform(*GRASS_REFLECTIVITY)))
        if forest:  # a forest edge: dense trees from some metres off the road
            start = edge + float(rng.uniform(4.0, 12.0))
            for _ in range(rng.poisson(22.0 * clutter)):
                x, y, _ = st.pose(float(rng.uniform(lo, hi)), side * (start + float(rng.exponential(12.0))))
                tree = rng.random() < 0.85
                rows = props.leafy_tree(rng) if tree else props.leafy_bush(rng)
                world.prop(x, y, float(rng.uniform(-np.pi, np.pi)), rows, name="tree" if tree else "bush")
            return
        if rng.random() < 0.4 * clutter:  # a tree line along the road
            d = side * (edge + float(rng.uniform(2.5, 6.0)))
            for s in np.arange(lo + float(rng.uniform(0.0, 10.0)), hi, float(rng.uniform(8.0, 16.0))):
                x, y, _ = st.pose(float(s), d)
                world.prop(x, y, 0.0, props.leafy_tree(rng), name="tree")
        if rng.random() < 0.35 * clutter:  # a hedgerow or a fence along the field
            d = side * (edge + float(rng.uniform(1.5, 8.0)))
            length = float(rng.uniform(0.2, 1.0)) * (hi - lo)
            x, y, h = st.pose(lo + length / 2, d)
            hedge = rng.random() < 0.6
            rows = props.hedge(rng, length) if hedge else \
                props.wall(length, float(rng.uniform(1.0, 1.4)), 0.05, float(rng.uniform(0.2, 0.4)))
            world.prop(x, y, h, rows, name="hedge" if hedge else "fence")
        if rng.random() < 0.2 * clutter:  # a guard rail at the shoulder
            length = float(rng.uniform(0.4, 1.0)) * (hi - lo)
            x, y, h = st.pose(lo + length / 2, side * (edge + 0.4))
            world.prop(x, y, h, [shapes.box(-length / 2, length / 2, -0.05, 0.05, 0.45, 0.75, 0.4)], name="guard rail")
        for _ in range(rng.poisson(6.0 * clutter)):  # things in the fields
            x, y, _ = st.pose(float(rng.uniform(lo, hi)), side * (edge + float(rng.uniform(3.0, 70.0))))
            name = shapes.draw(rng, FIELD)
            world.prop(x, y, float(rng.uniform(-np.pi, np.pi)), props.PROPS[name](rng), name=name)


@SCENES.register("open_area", config=OpenAreaConfig, summary="open land: a country road, fields, trees, hedges and "
                 "slopes, no buildings; sparse traffic")
def build_open_area(cfg: OpenAreaConfig) -> OpenAreaScenes:
    """Scenes of the open-area kind."""
    return OpenAreaScenes(cfg)
