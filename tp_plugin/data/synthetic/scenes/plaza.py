"""The `plaza` kind: a pedestrian square beside a slow street, where most road users are people.

The square (30-110 m by 25-70 m) opens off one side of the street behind a row of bollards, buildings
round its other sides and across the street. On it: trees in planters, benches, bins, a row of kiosks
or market stalls, a fountain, shelters and cabinets; people walking across it on paths of their own
(straight or curving), standing in groups, children; cyclists riding across. The ego drives the
street slowly, or waits while people cross on the zebra in front of the square.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from tp_plugin.registries import SCENES

from .. import props, shapes
from ..paths import Path
from ..primitives import CYLINDER
from ..road import Road, SpeedProfile
from ..scene import Scene
from . import roadside, streets
from .base import PopulatedConfig
from .geometry import rect_quad
from .world import KEEP, World, draw_density, pick, reach, scene_rngs, segment_key

SQUARE = {"tree": 0.25, "planter": 0.15, "bench": 0.22, "bin": 0.15, "bollard": 0.08, "shelter": 0.04, "cabinet": 0.05,
          "barrier": 0.06}
"""What stands on the square, by share."""


class PlazaConfig(PopulatedConfig):
    """Options of the `plaza` kind."""

    people: tuple[float, float] = Field((10.0, 70.0), description="people on the square at density 1, drawn "
                                        "uniformly in [low, high]")
    stopped: float = Field(0.3, ge=0.0, le=1.0, description="share of scenes where the ego stands")


class PlazaScenes:
    def __init__(self, cfg: PlazaConfig) -> None:
        self.cfg = cfg

    def generate(self, seed: int, scene_id: int, history: float, density: float, clutter: float) -> Scene:
        cfg, rngs = self.cfg, scene_rngs(seed, scene_id)
        rng = rngs(1)
        dens = draw_density(rng, cfg.density, cfg.empty, density)
        xs = streets.draw_cross_section(rng, pick(rng, {"two_lane": 0.6, "narrow": 0.4}))
        back = reach(150.0, history, 10.0)
        road = Road.from_curvature("straight", -(back + 60.0), 300.0, np.zeros_like)
        length, depth = float(rng.uniform(30.0, 110.0)), float(rng.uniform(25.0, 70.0))
        x0 = float(rng.uniform(-length + 10.0, 40.0))  # the square's first station along the street
        y0 = xs.sidewalk_span(1)[1]  # it starts where the left sidewalk ends
        st = streets.Street(road, xs, -back, 300.0, (2,), ("facades", "facades"))
        st.side_cuts[1].append((x0 + 1.0, x0 + length - 1.0))  # the square's side: its sidewalk is the square
        world = World()
        streets.lay(world, st)
        lanes = streets.lane_paths(world, st)
        cx, cy = x0 + length / 2, y0 + depth / 2
        world.walkable(rect_quad(cx, cy, 0.0, length / 2, depth / 2 + 0.2))
        world.walkable(rect_quad(cx, (y0 + xs.curb_d(1)) / 2, 0.0, length / 2, (y0 - xs.curb_d(1)) / 2 + 0.2))
        world.patch(cx, cy, 0.0, length / 2, depth / 2, float(rng.uniform(0.25, 0.4)))  # paving stones
        zebra = x0 + float(rng.uniform(0.2, 0.8)) * length
        self._zebra(world, st, zebra)
        self._edges(world, rngs(4), st, x0, length, y0, depth, zebra)
        stopped = rng.random() < cfg.stopped
        speed = SpeedProfile(0.0, 0.0) if stopped else SpeedProfile(float(rng.uniform(2.0, 9.0)),
                                                                     float(rng.uniform(-1.0, 0.8)), 12.0)
        lane = int(rng.integers(0, xs.lanes[0]))
        s_ego = zebra - float(rng.uniform(6.0, 25.0)) if stopped else float(rng.uniform(x0 - 30.0, x0 + length))
        ego = world.add_path(Path(road.s - s_ego, road.offset(xs.lane_d(-1, lane)).xy, road.heading))
        self._furniture(world, rngs(5), x0, length, y0, depth, clutter)
        self._crossers(world, rngs(6), st, zebra, dens, crossing=stopped or rng.random() < 0.5)
        self._square_life(world, rngs(7), x0, length, y0, depth, dens, history,
                          float(rng.uniform(*cfg.people)))
        lane_speed = {key: (float(rng.uniform(3.0, 9.0)), 0.0) for key in lanes}
        for k, lo, hi in streets.segments(st):
            seg = rngs(2, segment_key(k))
            roadside.furnish(world, st, lo, hi, seg, clutter, min(dens, 1.6))
            streets.parked(world, st, -1, lo, hi, seg, 0.5 * min(dens, 1.6), 0.08 * min(dens, 2.0))
            for (side, i), path in lanes.items():
                a, b = (lo, hi) if side < 0 else (-hi, -lo)
                streets.traffic(world, path, a, b, seg, 0.25 * dens, lane_speed[(side, i)], shapes.TRAFFIC)
            streets.people(world, st, lo, hi, seg, 0.15 * dens, history)
            streets.cyclists(world, st, lanes, lo, hi, seg, 0.08 * dens)
        env = f"{length:.0f} x {depth:.0f} m square, ego {'waiting' if stopped else 'driving'}"
        return world.finish(scene_id, "plaza", env, ego, speed)

    @staticmethod
    def _zebra(world: World, st: streets.Street, s: float) -> None:
        right, left = st.xs.curb_d(-1), st.xs.curb_d(1)
        x, y, th = st.pose(s, (left - right) / 2)
        world.patch(x, y, th, 1.5, (left + right) / 2, 0.6)
        world.zone(x, y, th, 2.0, (left + right) / 2 + 1.0, KEEP)
        r_out, l_out = st.xs.sidewalk_span(-1)[1], st.xs.sidewalk_span(1)[1]
        x, y, th = st.pose(s, (l_out - r_out) / 2)
        world.walkable(rect_quad(x, y, th, 1.5, (l_out + r_out) / 2 + 0.3))
        st.clear.append((s - 3.0, s + 3.0))

    @staticmethod
    def _crossers(world: World, rng: np.random.Generator, st: streets.Street, s: float, dens: float,
                  crossing: bool) -> None:
        right, left = st.xs.curb_d(-1), st.xs.curb_d(1)
        for _ in range(rng.poisson(2.5 * min(dens, 2.5))):
            forward = rng.random() < 0.5
            d_start, d_end = (-right - 0.8, left + 0.8) if forward else (left + 0.8, -right - 0.8)
            d0 = d_start + float(rng.uniform(0.0, 1.0)) * (d_end - d_start) if crossing else d_start
            x, y, th = st.pose(s + float(rng.uniform(-1.2, 1.2)), d0)
            heading = th + (np.pi / 2 if forward else -np.pi / 2)
            path = world.add_path(Path.straight((x, y), heading, abs(d_end - d0) + 0.1, before=abs(d0 - d_start)))
            world.road_user("pedestrian", path, 0.0, float(rng.uniform(0.9, 1.6)) if crossing else 0.0, rng)

    @staticmethod
    def _edges(world: World, rng: np.random.Generator, st: streets.Street, x0: float, length: float, y0: float,
               depth: float, zebra: float) -> None:
        """Bollards between the square and the sidewalk; buildings round the square's three other sides."""
        for x in np.arange(x0 + 1.0, x0 + length - 1.0, float(rng.uniform(1.8, 4.0))):
            if abs(x - zebra) > 2.5 and rng.random() < 0.85:
                world.prop(float(x), y0 + 0.6, 0.0, props.bollard(rng), name="bollard")
        for (bx, by, yaw, span) in ((x0 + length / 2, y0 + depth, 0.0, length),
                                    (x0, y0 + depth / 2, np.pi / 2, depth),
                                    (x0 + length, y0 + depth / 2, np.pi / 2, depth)):
            s = -span / 2
            while s < span / 2:
                w = min(float(rng.uniform(8.0, 25.0)), span / 2 - s)
                d, h = float(rng.uniform(8.0, 16.0)), float(rng.uniform(6.0, 20.0))
                c, si = np.cos(yaw), np.sin(yaw)
                # Outwards from the square: +y for the far side, -x / +x for the two ends.
                out = np.array([0.0, 1.0]) if yaw == 0.0 else np.array([-1.0 if bx == x0 else 1.0, 0.0])
                px = bx + c * (s + w / 2) + out[0] * (d / 2 + 1.0)
                py = by + si * (s + w / 2) + out[1] * (d / 2 + 1.0)
                if w > 4.0:
                    world.prop(float(px), float(py), yaw, props.building(w, d, h, rng), name="building")
                s += w + float(rng.uniform(0.0, 3.0))

    @staticmethod
    def _furniture(world: World, rng: np.random.Generator, x0: float, length: float, y0: float, depth: float,
                   clutter: float) -> None:
        cx, cy = x0 + length / 2, y0 + depth / 2
        if rng.random() < 0.5:  # a fountain
            r = float(rng.uniform(2.5, 6.0))
            world.prop(cx + float(rng.uniform(-length / 5, length / 5)), cy + float(rng.uniform(-depth / 5, depth / 5)),
                       0.0, [(CYLINDER, (0.0, 0.0, 0.35), (r, r, 0.35), 0.0, 0.35),
                             (CYLINDER, (0.0, 0.0, 1.2), (0.4, 0.4, 1.2), 0.0, 0.4)], name="fountain")
        if rng.random() < 0.6:  # a row of kiosks or market stalls
            y = y0 + float(rng.uniform(0.3, 0.8)) * depth
            for x in np.arange(x0 + 4.0, x0 + length - 4.0, float(rng.uniform(3.5, 6.0))):
                if rng.random() < 0.75:
                    world.prop(float(x), y, 0.0, props.kiosk(rng), name="kiosk")
        for _ in range(rng.poisson(length * depth / 120.0 * clutter)):
            name = shapes.draw(rng, SQUARE)
            world.prop(float(rng.uniform(x0 + 1.0, x0 + length - 1.0)), float(rng.uniform(y0 + 2.0, y0 + depth - 1.0)),
                       float(rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2])), props.PROPS[name](rng), name=name)

    @staticmethod
    def _square_life(world: World, rng: np.random.Generator, x0: float, length: float, y0: float, depth: float,
                     dens: float, history: float, people: float) -> None:
        if dens == 0:
            return
        n = rng.poisson(people * min(dens, 2.5) * length * depth / 3000.0)
        for _ in range(n):
            x, y = float(rng.uniform(x0 + 1.0, x0 + length - 1.0)), float(rng.uniform(y0 + 1.0, y0 + depth - 1.0))
            body = "child" if rng.random() < 0.12 else "pedestrian"
            u = rng.random()
            if u < 0.3:  # a group standing together
                for k in range(int(rng.integers(1, 5))):
                    a = float(rng.uniform(-np.pi, np.pi))
                    px, py = x + 0.9 * np.cos(a) * (k > 0), y + 0.9 * np.sin(a) * (k > 0)
                    path = world.add_path(Path.straight((px, py), a + np.pi, 1.0, before=1.0))
                    world.road_user(body, path, 0.0, 0.0, rng)
                continue
            heading = float(rng.uniform(-np.pi, np.pi))
            pieces = [(float(rng.uniform(3.0, 15.0)), float(rng.choice([0.0, 1.0]) * rng.uniform(-0.15, 0.15)))
                      for _ in range(3)]
            v = float(rng.uniform(0.7, 1.7))
            path = world.add_path(Path.from_pieces((x, y), heading, pieces, before=3.0 + v * (3.0 + history)))
            world.road_user(body, path, 0.0, v, rng)
        for _ in range(rng.poisson(3.0 * min(dens, 2.0))):  # cyclists riding across
            y = float(rng.uniform(y0 + 2.0, y0 + depth - 2.0))
            forward = rng.random() < 0.5
            x = float(rng.uniform(x0 + 3.0, x0 + length - 3.0))
            path = world.add_path(Path.straight((x, y), 0.0 if forward else np.pi, 20.0, before=20.0 + 5.0 * history))
            world.road_user("cyclist", path, 0.0, float(rng.uniform(2.5, 5.5)), rng)


@SCENES.register("plaza", config=PlazaConfig, summary="a pedestrian plaza beside a slow street: many people, "
                 "cyclists, benches, kiosks, bollards")
def build_plaza(cfg: PlazaConfig) -> PlazaScenes:
    """Scenes of the plaza kind."""
    return PlazaScenes(cfg)
