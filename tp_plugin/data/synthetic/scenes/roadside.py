"""What lines a street: the furniture strip of its sidewalks (poles, trees, bins, benches, bollards,
cabinets, shelters, planters), then building facades (urban) or yards with hedges, fences, houses set back
behind driveways (a car in some), trees and bins (suburban)."""

from __future__ import annotations

import numpy as np

from .. import props, shapes
from ..paths import Path
from .streets import Side, Street
from .world import SIDEWALK, World

FURNITURE = {"pole": 0.28, "tree": 0.25, "bin": 0.14, "bench": 0.08, "bollard": 0.12, "cabinet": 0.05, "shelter": 0.03,
             "planter": 0.05}
"""What stands in a sidewalk's furniture strip, by share."""
YARD = {"tree": 0.45, "bush": 0.4, "bin": 0.1, "trailer": 0.05}
"""What stands in a yard, by share."""


def furnish(world: World, st: Street, lo: float, hi: float, rng: np.random.Generator, clutter: float,
            parked_cars: float = 1.0) -> None:
    """Static clutter of a stretch: furniture strips, then what lines the street (buildings, yards with a
    car in some driveways, at a rate scaled by `parked_cars`)."""
    for side in (-1, 1):
        inner, outer = st.xs.sidewalk_span(side)
        d_furn = side * (inner + 0.2 * (outer - inner)) if outer > inner else side * (inner + 0.8)
        for s in np.arange(lo + float(rng.uniform(0, 8)), hi, float(rng.uniform(5.0, 12.0))):
            if st.cut(float(s), 2.0, side) or rng.random() > min(1.0, 0.7 * clutter):
                continue
            name = shapes.draw(rng, FURNITURE)
            x, y, th = st.pose(float(s), d_furn)
            world.prop(x, y, th + (np.pi if side > 0 else 0.0), props.PROPS[name](rng), allow=SIDEWALK, name=name)
        frontage = st.frontage[0 if side < 0 else 1]
        if frontage == "facades":
            _facades(world, st, side, lo, hi, rng)
        elif frontage == "yards":
            _yards(world, st, side, lo, hi, rng, clutter, parked_cars)


def _facades(world: World, st: Street, side: Side, lo: float, hi: float, rng: np.random.Generator) -> None:
    s = lo
    while s < hi:
        length = min(float(rng.uniform(8.0, 30.0)), hi - s)
        if length > 3.0 and rng.random() > 0.25 and not st.cut(s + length / 2, length / 2, side):
            depth, height = float(rng.uniform(8.0, 20.0)), float(rng.uniform(3.5, 18.0))
            x, y, th = st.pose(s + length / 2, side * (st.xs.facade(side) + float(rng.uniform(0.0, 2.0)) + depth / 2))
            world.prop(x, y, th, props.building(length, depth, height, rng), name="building")
        s += length + float(rng.uniform(0.0, 5.0))


def _yards(world: World, st: Street, side: Side, lo: float, hi: float, rng: np.random.Generator,
           clutter: float, parked_cars: float) -> None:
    base = st.xs.facade(side)
    s = lo
    while s < hi:
        length = float(rng.uniform(12.0, 25.0))
        if not st.cut(s + length / 2, length / 2, side):
            x, y, th = st.pose(s + length / 2, side * (base + 0.6))
            if rng.random() < 0.5 * clutter:
                world.prop(x, y, th, props.hedge(rng, length - float(rng.uniform(1.0, 4.0))), name="hedge")
            elif rng.random() < 0.4 * clutter:
                world.prop(x, y, th, props.wall(length - 3.0, float(rng.uniform(0.8, 1.6)), 0.06,
                                                 float(rng.uniform(0.2, 0.5))), name="fence")
            if rng.random() < 0.7:
                w, dp, h = float(rng.uniform(8.0, 14.0)), float(rng.uniform(7.0, 12.0)), float(rng.uniform(3.5, 8.0))
                front = float(rng.uniform(6.5, 11.0))  # the house stands back, a driveway in front of it
                x, y, th = st.pose(s + length / 2, side * (base + front + dp / 2))
                world.prop(x, y, th, props.building(w, dp, h, rng), name="building")
                if rng.random() < 0.45 * parked_cars:  # a car in the driveway, across the street
                    body = shapes.draw_body(rng, shapes.PARKED)
                    size = shapes.BODIES[body].size(rng)
                    d = side * (base + 0.3 + min(size[0], front - 0.6) / 2 + 0.2)
                    x, y, th = st.pose(s + float(rng.uniform(1.5, length - 1.5)), d)
                    heading = th + side * np.pi / 2 * float(rng.choice([1.0, -1.0])) + float(rng.normal(0.0, 0.05))
                    world.road_user(body, world.add_path(Path.straight((x, y), heading, 1.0, before=1.0)), 0.0, 0.0,
                                    rng, size=size)
            for _ in range(rng.poisson(1.2 * clutter)):
                x, y, th = st.pose(s + float(rng.uniform(0, length)), side * (base + float(rng.uniform(1.5, 6.0))))
                name = shapes.draw(rng, YARD)
                world.prop(x, y, float(rng.uniform(-np.pi, np.pi)), props.PROPS[name](rng), name=name)
        s += length
