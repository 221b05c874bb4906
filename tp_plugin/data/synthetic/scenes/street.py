"""The `street` kind: one street, straight or gently curved, of a drawn style, the ego in any lane.

Styles: `multi` (2-3 lanes a way, maybe a median, bike lanes or parking), `two_lane`, `narrow` (one
narrow lane a way) and `one_way` (1-2 lanes, parking on both sides). Urban streets are lined with
buildings, suburban ones with yards (hedges, fences, houses, trees). The ego drives any lane of its
direction at its own speed or stands (a queue, a red light); traffic in each lane keeps the lane's
speed; parked cars, cyclists, people on the sidewalks and at a zebra crossing.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field, model_validator

from tp_plugin.registries import SCENES

from .. import shapes
from ..paths import Path
from ..road import Road, SpeedProfile
from ..scene import Scene
from . import roadside, streets
from .base import PopulatedConfig
from .geometry import rect_quad
from .world import KEEP, World, check_shares, draw_density, pick, reach, scene_rngs, segment_key

STYLES = ("multi", "two_lane", "narrow", "one_way")


class StreetConfig(PopulatedConfig):
    """Options of the `street` kind."""

    styles: dict[str, float] = Field(
        default_factory=lambda: {"multi": 0.3, "two_lane": 0.35, "narrow": 0.15, "one_way": 0.2},
        description="street styles (multi, two_lane, narrow, one_way) and their shares")
    curved: float = Field(0.35, ge=0.0, le=1.0, description="share of gently curved streets (radius 150-800 m)")
    urban: float = Field(0.6, ge=0.0, le=1.0, description="share of streets lined with buildings (else yards)")
    stopped: float = Field(0.15, ge=0.0, le=1.0, description="share of scenes where the ego stands")

    @model_validator(mode="after")
    def _check_shares(self) -> StreetConfig:
        check_shares(self.styles, STYLES, "styles")
        return self


def ego_speed(rng: np.random.Generator, stopped: float, v_lo: float, v_hi: float) -> SpeedProfile:
    if rng.random() < stopped:
        return SpeedProfile(0.0, 0.0) if rng.random() < 0.6 else SpeedProfile(0.0, float(rng.uniform(0.5, 2.0)))
    return SpeedProfile(float(rng.uniform(v_lo, v_hi)), float(rng.uniform(-1.5, 1.5)))


class StreetScenes:
    def __init__(self, cfg: StreetConfig) -> None:
        self.cfg = cfg

    def generate(self, seed: int, scene_id: int, history: float, density: float, clutter: float) -> Scene:
        cfg, rngs = self.cfg, scene_rngs(seed, scene_id)
        rng = rngs(1)
        style = pick(rng, cfg.styles)
        xs = streets.draw_cross_section(rng, style)
        curved = rng.random() < cfg.curved
        kappa = float(rng.choice([-1.0, 1.0]) / rng.uniform(150.0, 800.0)) if curved else 0.0
        frontage = "facades" if rng.random() < cfg.urban else "yards"
        dens = draw_density(rng, cfg.density, cfg.empty, density)
        speed = ego_speed(rng, cfg.stopped, 3.0, 16.0)
        lane = int(rng.integers(0, xs.lanes[0]))
        back = reach(200.0, history, 20.0)
        road = Road.from_curvature("curved" if curved else "straight", -(back + 60.0), 360.0,
                                   lambda s: np.full_like(s, kappa))
        st = streets.Street(road, xs, -back, 300.0, (2,), (frontage, frontage), bend=abs(kappa))
        world = World()
        streets.lay(world, st)
        paths = streets.lane_paths(world, st)
        lane_speed = {key: (0.0, 0.0) if rng.random() < 0.12 else (float(rng.uniform(5.0, 16.0)),
                                                                  float(rng.uniform(-1.0, 1.0)))
                      for key in paths}
        lane_speed[(-1, lane)] = (max(0.0, speed.v0 + float(rng.uniform(-1.5, 1.5))), speed.accel)
        mix = dict(shapes.TRAFFIC)
        if style in ("narrow", "one_way"):
            mix.update(bus=0.005, truck_trailer=0.0, truck=0.01)
        for k, lo, hi in streets.segments(st):
            seg = rngs(2, segment_key(k))
            if seg.random() < 0.3 * min(1.0, dens):
                _zebra(world, st, float(seg.uniform(lo + 8.0, hi - 8.0)), seg, dens)
            roadside.furnish(world, st, lo, hi, seg, clutter, min(dens, 1.6))
            for side in (-1, 1):
                streets.parked(world, st, side, lo, hi, seg, 0.55 * min(dens, 1.6), 0.05 * min(dens, 2.0))
            for (side, i), path in paths.items():
                a, b = (lo, hi) if side < 0 else (-hi, -lo)
                streets.traffic(world, path, a, b, seg, 0.45 * dens, lane_speed[(side, i)], mix)
            streets.cyclists(world, st, paths, lo, hi, seg, 0.06 * dens)
            streets.people(world, st, lo, hi, seg, 0.12 * dens, history)
        env = f"{style} {'curved' if curved else 'straight'} {frontage}"
        return world.finish(scene_id, "street", env, paths[(-1, lane)], speed)


def _zebra(world: World, st: streets.Street, s: float, rng: np.random.Generator, dens: float) -> None:
    """A zebra crossing at station s: a bright patch, walkable, no prop or parked car on it, people on it."""
    right, left = st.xs.curb_d(-1), st.xs.curb_d(1)
    x, y, th = st.pose(s, (left - right) / 2)
    world.patch(x, y, th, 1.5, (left + right) / 2, 0.6)
    world.zone(x, y, th, 2.0, (left + right) / 2 + 1.0, KEEP)
    r_out, l_out = st.xs.sidewalk_span(-1)[1], st.xs.sidewalk_span(1)[1]
    x, y, th = st.pose(s, (l_out - r_out) / 2)
    world.walkable(rect_quad(x, y, th, 1.5, (l_out + r_out) / 2))
    st.clear.append((s - 3.0, s + 3.0))
    for _ in range(rng.poisson(1.5 * min(dens, 2.0))):
        forward = rng.random() < 0.5  # from the right sidewalk to the left one
        d_start, d_end = (-right - 0.8, left + 0.8) if forward else (left + 0.8, -right - 0.8)
        moving = rng.random() < 0.8
        d0 = d_start + float(rng.uniform(0.0, 1.0)) * (d_end - d_start) if moving else d_start
        sx, sy, _ = st.pose(s + float(rng.uniform(-1.0, 1.0)), d0)
        heading = th + (np.pi / 2 if forward else -np.pi / 2)
        path = world.add_path(Path.straight((sx, sy), heading, abs(d_end - d0) + 0.1, before=abs(d0 - d_start)))
        world.road_user("pedestrian", path, 0.0, float(rng.uniform(0.9, 1.6)) if moving else 0.0, rng)


@SCENES.register("street", config=StreetConfig, summary="a street: 1-3 lanes a way or a narrow one-way, bike lanes, "
                 "parking, raised sidewalks; ego in any lane")
def build_street(cfg: StreetConfig) -> StreetScenes:
    """Scenes of the street kind."""
    return StreetScenes(cfg)
