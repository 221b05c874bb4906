"""The `yard` kind: an unmarked yard (a depot, a dealer's or a farm yard, event parking on a field) where
vehicles stand and creep at any heading.

Nothing in a yard says which way a vehicle points: no lanes, stalls, curbs or rows, so a detector can
read a vehicle's heading only from the vehicle's own points (every other kind lines vehicles up with a
road, a queue or a stall row, and a model can learn the heading from that context instead). The yard is
a rectangle of gravel or asphalt at any angle to the ego, fenced or hedged on some sides; vehicles of
every parked body stand anywhere in it at a uniform heading, a few drive slowly straight on; trailers,
containers, bins, barriers, bales and bushes stand about at any heading; people walk between them.
The ego stands in the yard or creeps across it. A yard is no road: the scene records it as walkable ground
(people walk anywhere in it) and lays no road area, so props may stand anywhere on it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from pydantic import Field

from tp_plugin.registries import SCENES

from .. import props, shapes
from ..paths import Path
from ..road import SpeedProfile
from ..scene import Scene
from .base import PopulatedConfig
from .geometry import rect_quad
from .world import World, draw_density, scene_rngs

STUFF = {"trailer": 0.2, "container": 0.15, "bin": 0.15, "barrier": 0.15, "bale": 0.1, "cabinet": 0.05,
         "bush": 0.1, "pole": 0.1}
"""What stands about in a yard, by share."""
VEHICLES_PER_HA = 45.0  # parked vehicles a hectare at density 1 (a full car park holds ~350)
PEOPLE_PER_HA = 25.0
HISTORY_MARGIN = 5.0  # metres of path before a road user's t = 0 beyond what it drives in the history


class YardConfig(PopulatedConfig):
    """Options of the `yard` kind."""

    size: tuple[float, float] = Field((40.0, 110.0), description="side lengths of the yard drawn in [low, high], "
                                      "metres")
    moving: float = Field(0.15, ge=0.0, le=1.0, description="share of the yard's vehicles driving slowly")
    ego_stopped: float = Field(0.5, ge=0.0, le=1.0, description="share of scenes where the ego stands")


class _Yard(NamedTuple):
    """The yard's rectangle in map coordinates: centred on the origin, half sides hx, hy, turned by yaw."""

    yaw: float
    hx: float
    hy: float

    @property
    def area_ha(self) -> float:
        return 4 * self.hx * self.hy / 1e4

    def to_map(self, u: float, v: float) -> tuple[float, float]:
        """A point given in the yard's own axes, in map coordinates."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return float(c * u - s * v), float(s * u + c * v)

    def spot(self, rng: np.random.Generator, inset: float) -> tuple[float, float]:
        """A uniform point of the yard, `inset` metres inside its edges, in map coordinates."""
        u, v = rng.uniform(-1.0, 1.0, 2) * (max(self.hx - inset, 0.0), max(self.hy - inset, 0.0))
        return self.to_map(u, v)


class YardScenes:
    def __init__(self, cfg: YardConfig) -> None:
        self.cfg = cfg

    def generate(self, seed: int, scene_id: int, history: float, density: float, clutter: float) -> Scene:
        cfg = self.cfg
        rngs = scene_rngs(seed, scene_id)
        rng = rngs(1)
        dens = draw_density(rng, cfg.density, cfg.empty, density)
        lo, hi = sorted(cfg.size)
        hx, hy = (float(rng.uniform(lo, hi)) / 2 for _ in range(2))
        yard = _Yard(float(rng.uniform(-np.pi, np.pi)), hx, hy)  # the yard's edges at any angle to the ego
        world = World()
        world.walkable(rect_quad(0.0, 0.0, yard.yaw, hx, hy))
        world.patch(0.0, 0.0, yard.yaw, hx, hy, float(rng.uniform(0.08, 0.3)))
        # The ego near the yard's middle, heading anywhere; it stands or creeps.
        stopped = rng.random() < cfg.ego_stopped
        speed = SpeedProfile(0.0, 0.0) if stopped else SpeedProfile(float(rng.uniform(1.0, 4.0)), 0.0, 5.0)
        ex, ey = float(rng.uniform(-0.4, 0.4) * hx), float(rng.uniform(-0.4, 0.4) * hy)
        ego_heading = float(rng.uniform(-np.pi, np.pi))
        before = speed.v0 * history + HISTORY_MARGIN
        ego = world.add_path(Path.straight((ex, ey), ego_heading, 150.0, before=before))
        self._edges(world, rngs(2), yard, clutter)
        self._stuff(world, rngs(3), yard, clutter)
        self._vehicles(world, rngs(4), yard, dens, history)
        self._people(world, rngs(5), yard, dens, history)
        env = f"{2 * hx:.0f} x {2 * hy:.0f} m yard, ego {'waiting' if stopped else 'creeping'}"
        return world.finish(scene_id, "yard", env, ego, speed)

    @staticmethod
    def _edges(world: World, rng: np.random.Generator, yard: _Yard, clutter: float) -> None:
        """A fence or a hedge along some of the yard's four sides."""
        hx, hy = yard.hx, yard.hy
        for ox, oy, side_yaw, length in ((0.0, -hy, 0.0, 2 * hx), (0.0, hy, 0.0, 2 * hx),
                                         (-hx, 0.0, np.pi / 2, 2 * hy), (hx, 0.0, np.pi / 2, 2 * hy)):
            if rng.random() > min(1.0, 0.5 * clutter):
                continue
            fence = rng.random() < 0.5
            rows = props.wall(length, float(rng.uniform(1.0, 2.0)), 0.05, float(rng.uniform(0.2, 0.4))) if fence \
                else props.hedge(rng, length)
            world.prop(*yard.to_map(ox, oy), yard.yaw + side_yaw, rows, name="fence" if fence else "hedge")

    @staticmethod
    def _stuff(world: World, rng: np.random.Generator, yard: _Yard, clutter: float) -> None:
        for _ in range(rng.poisson(40.0 * yard.area_ha * clutter)):
            name = shapes.draw(rng, STUFF)
            x, y = yard.spot(rng, 2.0)
            world.prop(x, y, float(rng.uniform(-np.pi, np.pi)), props.PROPS[name](rng), name=name)

    def _vehicles(self, world: World, rng: np.random.Generator, yard: _Yard, dens: float, history: float) -> None:
        for _ in range(rng.poisson(VEHICLES_PER_HA * yard.area_ha * dens)):
            body = shapes.draw_body(rng, shapes.PARKED if rng.random() < 0.85 else shapes.TRAFFIC)
            x, y = yard.spot(rng, 3.0)
            heading = float(rng.uniform(-np.pi, np.pi))
            v = float(rng.uniform(1.0, 3.5)) if rng.random() < self.cfg.moving else 0.0
            path = world.add_path(Path.straight((x, y), heading, 40.0, before=v * history + HISTORY_MARGIN))
            world.road_user(body, path, 0.0, v, rng, v_max=4.0)

    @staticmethod
    def _people(world: World, rng: np.random.Generator, yard: _Yard, dens: float, history: float) -> None:
        for _ in range(rng.poisson(PEOPLE_PER_HA * yard.area_ha * dens)):
            x, y = yard.spot(rng, 1.0)
            heading = float(rng.uniform(-np.pi, np.pi))
            v = float(rng.uniform(0.8, 1.5)) if rng.random() < 0.7 else 0.0
            # a walker stays in the yard over the scene's horizon or is dropped (World keeps people on walkable ground)
            path = world.add_path(Path.straight((x, y), heading, 20.0, before=v * history + 1.0))
            world.road_user("child" if rng.random() < 0.1 else "pedestrian", path, 0.0, v, rng)


@SCENES.register("yard", config=YardConfig, summary="an unmarked yard: vehicles stand and creep at any heading, "
                 "things stand about, people walk; ego in the yard")
def build_yard(cfg: YardConfig) -> YardScenes:
    """Scenes of the yard kind."""
    return YardScenes(cfg)
