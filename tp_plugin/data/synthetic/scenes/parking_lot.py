"""The `parking_lot` kind: a lot beside an access street, stalls perpendicular (two-way aisles) or angled
at 45 or 60 degrees (one-way aisles), from nearly empty to full.

Parked cars stand in their stalls nose in or out, each on a short path of its own heading; some
stalls hold a trailer (clutter of no class), a motorcycle or a person loading; cars creep along the
aisles, people walk the aisles and between the parked cars. Islands between stall rows carry light
poles, trees and low hedges; a hedge or fence runs round the lot with an entrance to the street.
The ego drives an aisle slowly, waits in one, or passes by on the street.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field, model_validator

from tp_plugin.registries import SCENES

from .. import props, shapes
from ..paths import Path
from ..road import Road, SpeedProfile
from ..scene import Scene
from . import roadside, streets
from .base import PopulatedConfig
from .geometry import rect_quad
from .world import ROAD, World, check_shares, draw_density, pick, reach, scene_rngs, segment_key

ANGLES = ("90", "60", "45")
STALL_WIDTH, STALL_LENGTH = 2.6, 5.0
MARGIN = 2.5  # metres between the lot's long edges and its stall rows
ISLAND = {"pole": 0.35, "tree": 0.3, "hedge": 0.2, "bollard": 0.1, "cabinet": 0.05}
"""What stands on an island between stall rows, by share."""
EDGE = {"bin": 0.25, "cabinet": 0.15, "kiosk": 0.1, "shelter": 0.1, "container": 0.1, "barrier": 0.15, "pole": 0.15}
"""What stands beyond the lot's far side, by share."""


class ParkingLotConfig(PopulatedConfig):
    """Options of the `parking_lot` kind."""

    angles: dict[str, float] = Field(default_factory=lambda: {"90": 0.55, "60": 0.25, "45": 0.2},
                                     description="stall angles to the aisle (90, 60, 45 degrees) and their shares")
    ego_in_lot: float = Field(0.7, ge=0.0, le=1.0, description="share of scenes with the ego in an aisle "
                              "(else on the access street)")

    @model_validator(mode="after")
    def _check_angles(self) -> ParkingLotConfig:
        check_shares(self.angles, ANGLES, "angles")
        return self


class ParkingLotScenes:
    def __init__(self, cfg: ParkingLotConfig) -> None:
        self.cfg = cfg

    def generate(self, seed: int, scene_id: int, history: float, density: float, clutter: float) -> Scene:
        cfg, rngs = self.cfg, scene_rngs(seed, scene_id)
        rng = rngs(1)
        theta = np.deg2rad(float(pick(rng, cfg.angles)))
        dens = draw_density(rng, cfg.density, cfg.empty, density)
        occupancy = 0.0 if dens == 0 else float(np.clip(rng.uniform(0.15, 0.85) * min(dens, 1.8), 0.03, 0.97))
        depth = STALL_LENGTH * np.sin(theta) + STALL_WIDTH * np.cos(theta)  # of a stall row, across the aisle
        pitch = STALL_WIDTH / np.sin(theta)  # of stalls along the aisle
        aisle = 6.5 if theta > 1.5 else (5.0 if theta > 1.0 else 4.2)
        island = float(rng.choice([0.0, 1.8, 2.4]))
        modules = int(rng.integers(1, 4))
        width = float(rng.uniform(45.0, 110.0))
        lot_depth = 2 * MARGIN + modules * (2 * depth + aisle) + (modules - 1) * island
        world = World()
        # The access street along the lot's south edge (map y < 0); its left sidewalk touches the lot.
        xs = streets.draw_cross_section(rng, pick(rng, {"two_lane": 0.7, "narrow": 0.3}))
        xs = streets.CrossSection(xs.lanes, xs.lane_width, xs.bike, (xs.parking[0], 0.0), xs.sidewalk, xs.curb,
                                  (xs.setback[0], 0.0), xs.median)
        y_street = -xs.sidewalk_span(1)[1] - 0.3
        back = reach(150.0, history, 12.0)
        road = Road.from_curvature("straight", -(back + 205.0), 260.0, np.zeros_like).transformed(
            0.0, (width / 2, y_street))
        entrance = float(rng.uniform(6.0, width - 12.0))
        frontage = pick(rng, {"facades": 0.5, "yards": 0.5})
        st = streets.Street(road, xs, -(back + 200.0), 250.0, (2,), (frontage, "open"))
        st.clear.append((entrance - width / 2 - 1.0, entrance - width / 2 + 7.0))
        streets.lay(world, st)
        lanes = streets.lane_paths(world, st)
        # The lot: one walkable, kept-free surface; aisles are drivable paths.
        world.walkable(rect_quad(width / 2, lot_depth / 2, 0.0, width / 2, lot_depth / 2))
        world.patch(width / 2, lot_depth / 2, 0.0, width / 2, lot_depth / 2, float(rng.uniform(0.1, 0.2)))
        one_way = theta < 1.5
        aisles: list[tuple[float, float]] = []  # (y of the aisle centre, direction +1 / -1 along x)
        y = MARGIN
        for m in range(modules):
            aisles.append((y + depth + aisle / 2, 1.0 if (not one_way or m % 2 == 0) else -1.0))
            world.zone(width / 2, y + depth + aisle / 2, 0.0, width / 2 + 2.0, depth + aisle / 2, ROAD)
            world.road_area(rect_quad(width / 2, y + depth + aisle / 2, 0.0, width / 2, depth + aisle / 2))
            y += 2 * depth + aisle
            if m < modules - 1:
                self._island(world, rngs(4, m), width, y, island, clutter)
                y += island
        self._perimeter(world, rngs(5), width, lot_depth, entrance, clutter)
        aisle_paths = [world.add_path(Path.straight((-30.0 if d > 0 else width + 30.0, ya), 0.0 if d > 0 else np.pi,
                                                    width + 60.0, before=20.0 + 6.0 * history)) for ya, d in aisles]
        # The ego first (its place decides nothing else), then stalls, aisles, the street.
        in_lot = rng.random() < cfg.ego_in_lot
        if in_lot:
            k = int(rng.integers(0, len(aisles)))
            s0 = 30.0 + float(rng.uniform(8.0, width - 8.0))
            speed = SpeedProfile(0.0, 0.0) if rng.random() < 0.35 else SpeedProfile(float(rng.uniform(1.0, 4.5)),
                                                                                     float(rng.uniform(-0.5, 0.5)), 6.0)
            ego = world.shifted_path(aisle_paths[k], s0)
        else:
            s0 = float(rng.uniform(-20.0, width + 20.0)) - width / 2
            speed = SpeedProfile(0.0, 0.0) if rng.random() < 0.15 else \
                SpeedProfile(float(rng.uniform(3.0, 12.0)), float(rng.uniform(-1.0, 1.0)), 14.0)
            ego = world.shifted_path(lanes[(-1, int(rng.integers(0, xs.lanes[0])))], s0)
        self._stalls(world, rngs(6), aisles, depth, aisle, pitch, theta, width, occupancy, dens, history)
        self._aisle_life(world, rngs(7), aisles, aisle_paths, aisle, width, dens, history)
        lane_speed = {key: (float(rng.uniform(4.0, 12.0)), 0.0) for key in lanes}
        for k, lo, hi in streets.segments(st):
            seg = rngs(2, segment_key(k))
            roadside.furnish(world, st, lo, hi, seg, clutter, min(dens, 1.6))
            streets.parked(world, st, -1, lo, hi, seg, 0.45 * min(dens, 1.6))
            for (side, i), path in lanes.items():
                a, b = (lo, hi) if side < 0 else (-hi, -lo)
                streets.traffic(world, path, a, b, seg, 0.3 * dens, lane_speed[(side, i)], shapes.TRAFFIC)
            streets.people(world, st, lo, hi, seg, 0.08 * dens, history)
            streets.cyclists(world, st, lanes, lo, hi, seg, 0.04 * dens)
        where = "in lot" if in_lot else "street"
        env = f"{round(float(np.rad2deg(theta)))} deg lot, occupancy {occupancy:.2f}, ego {where}"
        return world.finish(scene_id, "parking_lot", env, ego, speed)

    @staticmethod
    def _stalls(world: World, rng: np.random.Generator, aisles: list[tuple[float, float]], depth: float,
                aisle: float, pitch: float, theta: float, width: float, occupancy: float, dens: float,
                history: float) -> None:
        n = int((width - 1.0 - STALL_WIDTH * abs(np.cos(theta))) // pitch)
        for ya, direction in aisles:
            for row in (-1, 1):  # the row below (south of) the aisle, and above it
                y_row = ya + row * (aisle / 2 + depth / 2)
                for k in range(n):
                    x = 0.5 + STALL_WIDTH * abs(np.cos(theta)) / 2 + (k + 0.5) * pitch
                    # A stall's axis points from the aisle into the row, leaning along the aisle's direction.
                    axis = np.arctan2(row * np.sin(theta), direction * np.cos(theta))
                    u = rng.random()
                    if u < occupancy:
                        nose_in = theta < 1.5 or rng.random() < 0.7
                        heading = axis if nose_in else axis + np.pi
                        heading += float(rng.normal(0.0, 0.03))
                        body = shapes.draw_body(rng, shapes.PARKED)
                        size = shapes.BODIES[body].size(rng)
                        cx = x + float(rng.normal(0.0, 0.12))
                        cy = y_row + row * float(rng.uniform(-0.2, 0.3))
                        path = world.add_path(Path.straight((cx, cy), heading, 1.0, before=1.0))
                        world.road_user(body, path, 0.0, 0.0, rng, size=size)
                    elif u < occupancy + 0.02:
                        world.prop(x, y_row, axis, props.trailer(rng), allow=ROAD, name="trailer")
                    elif u < occupancy + 0.02 + 0.08 * min(dens, 2.0):
                        # Someone walking out of the empty stall to the aisle, or standing in it.
                        walking = rng.random() < 0.6
                        start = np.array([x, y_row]) + np.array([np.cos(axis), np.sin(axis)]) * depth * 0.3
                        heading = axis + np.pi
                        length = depth * 0.3 + depth / 2 + aisle / 2 - 0.8
                        travelled = float(rng.uniform(0.0, length)) if walking else 0.0
                        v = float(rng.uniform(0.8, 1.5)) if walking else 0.0
                        p0 = start + travelled * np.array([np.cos(heading), np.sin(heading)])
                        path = world.add_path(Path.straight(p0, heading, length - travelled + 0.1, before=travelled))
                        world.road_user("child" if rng.random() < 0.1 else "pedestrian", path, 0.0, v, rng)

    @staticmethod
    def _aisle_life(world: World, rng: np.random.Generator, aisles: list[tuple[float, float]], paths: list[int],
                    aisle: float, width: float, dens: float, history: float) -> None:
        for (ya, _), path in zip(aisles, paths, strict=True):
            for _ in range(rng.poisson(0.8 * dens)):  # cars looking for a stall
                body = shapes.draw_body(rng, shapes.PARKED)
                v = 0.0 if rng.random() < 0.25 else float(rng.uniform(1.5, 4.5))
                world.road_user(body, path, 30.0 + float(rng.uniform(0.0, width)), v, rng, v_max=6.0)
            for _ in range(rng.poisson(1.5 * dens)):  # people walking the aisle near its edge
                edge = ya + float(rng.choice([-1.0, 1.0])) * (aisle / 2 - 0.7)
                forward = rng.random() < 0.5
                x0 = float(rng.uniform(2.0, width - 2.0))
                v = float(rng.uniform(0.8, 1.5))
                heading = 0.0 if forward else np.pi
                to_end = (width - 1.0 - x0) if forward else (x0 - 1.0)
                from_start = (x0 - 1.0) if forward else (width - 1.0 - x0)
                p = world.add_path(Path.straight((x0, edge), heading, max(to_end, 0.2), before=max(from_start, 0.0)))
                world.road_user("pedestrian", p, 0.0, v, rng)

    @staticmethod
    def _island(world: World, rng: np.random.Generator, width: float, y: float, island: float, clutter: float) -> None:
        if island <= 0:
            return
        yc = y + island / 2
        world.slab(width / 2, yc, 0.0, width / 2 - 1.0, island / 2, 0.15, 0.3)
        for x in np.arange(float(rng.uniform(4.0, 12.0)), width - 3.0, float(rng.uniform(8.0, 25.0))):
            name = shapes.draw(rng, ISLAND)
            rows = props.hedge(rng, float(rng.uniform(2.0, 6.0))) if name == "hedge" else props.PROPS[name](rng)
            if rng.random() < min(1.0, 0.8 * clutter):
                world.prop(float(x), yc, 0.0, rows, name=name)

    @staticmethod
    def _perimeter(world: World, rng: np.random.Generator, width: float, depth: float, entrance: float,
                   clutter: float) -> None:
        """A hedge or fence along the far side and the street side (with the entrance), things along the edges."""
        fence = rng.random() < 0.4
        for x0, x1, y in ((0.0, width, depth - MARGIN / 2), (0.0, entrance, MARGIN / 2),
                          (entrance + 7.0, width, MARGIN / 2)):
            length = x1 - x0 - 1.0
            if length < 2.0 or rng.random() > min(1.0, 0.8 * clutter):
                continue
            rows = props.wall(length, float(rng.uniform(1.0, 1.8)), 0.05, 0.3) if fence else \
                [shapes.box(-length / 2, length / 2, -0.4, 0.4, 0.0, float(rng.uniform(0.8, 1.6)), 0.5)]
            world.prop((x0 + x1) / 2, y, 0.0, rows, name="fence" if fence else "hedge")
        for _ in range(rng.poisson(3.0 * clutter)):  # a few things beyond the far side
            name = shapes.draw(rng, EDGE)
            world.prop(float(rng.uniform(1.0, width - 1.0)), depth + float(rng.uniform(2.0, 5.0)),
                       float(rng.choice([0.0, np.pi / 2])), props.PROPS[name](rng), name=name)


@SCENES.register("parking_lot", config=ParkingLotConfig, summary="a parking lot with perpendicular or angled "
                 "stalls, aisles, people between the cars; ego in the lot")
def build_parking_lot(cfg: ParkingLotConfig) -> ParkingLotScenes:
    """Scenes of the parking-lot kind."""
    return ParkingLotScenes(cfg)
