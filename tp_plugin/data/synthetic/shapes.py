"""Solid templates of road users, in an object frame (x forward, z up, origin on the
ground under the box centre). A road user's annotated box is (0, 0, height/2) with size (length, width, height).

`car`, `truck`, `motorcycle`, `cyclist` and `pedestrian` are the v1 world's (their draws are frozen);
`BODIES` are the road users of the generated scene kinds, each with its size distribution (sedan,
hatchback, SUV, van, pickup, bus, box truck, truck with trailer, motorcycle, cyclist, adult and child
pedestrian). Static clutter is in `props`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .primitives import BOX, CYLINDER, ELLIPSOID, Primitives

Medium = tuple[float, float, float, float, float]
"""(mean free path, window period, window width, floor period, window height) of a solid the beam enters
(tp_plugin.data.synthetic.primitives); window values 0: no windows."""
Row = (tuple[int, tuple[float, float, float], tuple[float, float, float], float, float]
       | tuple[int, tuple[float, float, float], tuple[float, float, float], float, float, Medium])
"""(kind, centre, half extents, yaw, reflectivity[, medium]) of one primitive."""


def box(x0, x1, y0, y1, z0, z1, refl) -> Row:
    return (BOX, ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2), ((x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2),
            0.0, refl)


def car(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    paint = float(rng.uniform(0.08, 0.6))
    body_top = 0.58 * height
    rows = [
        box(-length / 2, length / 2, -width / 2, width / 2, 0.2, body_top, paint),
        box(-0.32 * length, 0.22 * length, -0.46 * width, 0.46 * width, body_top, height, 0.5 * paint + 0.03),
    ]
    for sx in (-0.33, 0.33):
        for sy in (-1.0, 1.0):
            y = sy * (width / 2 - 0.13)
            rows.append(box(sx * length - 0.32, sx * length + 0.32, y - 0.12, y + 0.12, 0.0, 0.64, 0.06))
    return rows


def truck(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    paint = float(rng.uniform(0.2, 0.7))
    cab = min(2.4, 0.3 * length)
    return [
        box(length / 2 - cab, length / 2, -width / 2, width / 2, 0.5, 0.85 * height, paint),
        box(-length / 2, length / 2 - cab - 0.2, -width / 2, width / 2, 1.0, height, float(rng.uniform(0.3, 0.8))),
        box(-length / 2 + 0.3, length / 2 - 0.3, -0.4 * width, 0.4 * width, 0.3, 1.0, 0.08),
    ]


def motorcycle(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    return [
        box(-length / 2, length / 2, -0.2 * width, 0.2 * width, 0.15, 0.55 * height, float(rng.uniform(0.1, 0.5))),
        (ELLIPSOID, (-0.1 * length, 0.0, 0.72 * height), (0.3, 0.28, 0.28 * height), 0.0, float(rng.uniform(0.1, 0.5))),
    ]


def cyclist(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    clothes = float(rng.uniform(0.1, 0.55))
    return [
        box(-0.47 * length, 0.47 * length, -0.06, 0.06, 0.05, 0.55 * height, 0.3),  # frame and wheels
        box(0.3 * length, 0.38 * length, -width / 2, width / 2, 0.55 * height, 0.62 * height, 0.3),  # handlebar
        box(-0.12 * length, 0.05 * length, -0.16, 0.16, 0.3 * height, 0.6 * height, clothes),  # legs
        (ELLIPSOID, (0.0, 0.0, 0.76 * height), (0.2, 0.2, 0.17 * height), -0.4, clothes),  # torso
        (ELLIPSOID, (0.1 * length, 0.0, 0.94 * height), (0.11, 0.1, 0.06 * height), 0.0, 0.3),  # head
    ]


def pedestrian(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    clothes = float(rng.uniform(0.08, 0.5))
    leg = 0.13 * length / 0.7
    return [
        (CYLINDER, (0.0, 0.0, 0.27 * height), (leg, leg, 0.27 * height), 0.0, clothes),  # legs
        (ELLIPSOID, (0.0, 0.0, 0.68 * height), (0.15 * length / 0.7, 0.3 * width / 0.7, 0.17 * height), 0.0,
         clothes),  # torso and arms
        (ELLIPSOID, (0.0, 0.0, 0.93 * height), (0.1, 0.09, 0.07 * height), 0.0, 0.3),  # head
    ]


def rows_to_primitives(rows: list[Row], instance: ArrayLike) -> Primitives:
    """A primitive table from template rows and the instance id of each row."""
    if not rows:
        return Primitives.empty()
    media = np.array([r[5] if len(r) > 5 else (0.0,) * 5 for r in rows], np.float64)  # type: ignore[misc]
    return Primitives(
        np.array([r[0] for r in rows], np.int8),
        np.array([r[1] for r in rows], np.float64),
        np.array([r[2] for r in rows], np.float64),
        np.array([r[3] for r in rows], np.float64),
        np.array([r[4] for r in rows], np.float64),
        np.asarray(instance, np.int64),
        media[:, 0].copy(),
        media[:, 1:].copy(),
    )


def footprint(rows: list[Row], below: float = 1.2) -> tuple[float, float, float, float]:
    """(cx, cy, hx, hy): the axis-aligned box, in the object frame, around the parts of a template that
    reach below `below` metres (a tree's trunk, not its crown); all parts if none does."""
    low = [r for r in rows if r[1][2] - r[2][2] < below] or rows
    xs, ys = [], []
    for row in low:
        kind, (cx, cy, _), (hx, hy, _), yaw = row[:4]
        if kind == BOX:
            c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
            ex, ey = c * hx + s * hy, s * hx + c * hy
        else:
            ex = ey = max(hx, hy)
        xs += [cx - ex, cx + ex]
        ys += [cy - ey, cy + ey]
    return (min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2, (max(xs) - min(xs)) / 2, (max(ys) - min(ys)) / 2


# -- vehicle bodies ------------------------------------------------------------------------------------
# Each template fills the annotated box (length, width, height) of its road user: x forward, origin on
# the ground under the box centre.

def truck_wheels(length: float, width: float, axles: tuple[float, ...], radius: float = 0.33) -> list[Row]:
    """Wheels at axle positions (fractions of the length from the centre), on both sides."""
    rows = []
    for ax in axles:
        for side in (-1.0, 1.0):
            y = side * (width / 2 - 0.14)
            rows.append(box(ax * length - radius, ax * length + radius, y - 0.13, y + 0.13, 0.0, 2 * radius, 0.06))
    return rows


def _car_like(length: float, width: float, height: float, rng: np.random.Generator, *, waist: float,
              cabin: tuple[float, float], cabin_width: float = 0.46) -> list[Row]:
    """Body up to `waist` (a fraction of the height), a cabin over x in `cabin` (fractions of the length)."""
    paint = float(rng.uniform(0.08, 0.65))
    top = waist * height
    glass = 0.4 * paint + float(rng.uniform(0.02, 0.06))
    return [
        box(-length / 2, length / 2, -width / 2, width / 2, 0.22, top, paint),
        box(cabin[0] * length, cabin[1] * length, -cabin_width * width, cabin_width * width, top, height, glass),
        *truck_wheels(length, width, (-0.33, 0.33)),
    ]


def sedan(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    return _car_like(length, width, height, rng, waist=0.6, cabin=(-0.3, 0.18))


def hatchback(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    return _car_like(length, width, height, rng, waist=0.6, cabin=(-0.47, 0.16))


def suv(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    return _car_like(length, width, height, rng, waist=0.62, cabin=(-0.45, 0.2), cabin_width=0.47)


def van(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    paint = float(rng.uniform(0.25, 0.75))
    return [
        box(-length / 2, 0.3 * length, -width / 2, width / 2, 0.3, height, paint),  # cargo box and cabin
        box(0.3 * length, length / 2, -0.48 * width, 0.48 * width, 0.3, 0.52 * height, paint),  # bonnet
        box(0.27 * length, 0.31 * length, -0.45 * width, 0.45 * width, 0.52 * height, 0.85 * height, 0.05),
        *truck_wheels(length, width, (-0.32, 0.3)),
    ]


def pickup(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    paint = float(rng.uniform(0.1, 0.7))
    bed_floor, wall = 0.5 * height, 0.06
    bed_end = -0.1 * length
    return [
        box(-length / 2, length / 2, -width / 2, width / 2, 0.35, bed_floor, paint),  # chassis and doors
        box(0.28 * length, length / 2, -width / 2, width / 2, bed_floor, 0.6 * height, paint),  # bonnet
        box(bed_end, 0.28 * length, -0.47 * width, 0.47 * width, bed_floor, height, 0.4 * paint + 0.04),  # cab
        box(-length / 2, bed_end, -width / 2, -width / 2 + wall, bed_floor, 0.72 * height, paint),  # bed walls
        box(-length / 2, bed_end, width / 2 - wall, width / 2, bed_floor, 0.72 * height, paint),
        box(-length / 2, -length / 2 + wall, -width / 2, width / 2, bed_floor, 0.72 * height, paint),  # tailgate
        *truck_wheels(length, width, (-0.33, 0.32), radius=0.38),
    ]


def bus(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    paint = float(rng.uniform(0.3, 0.8))
    return [
        box(-length / 2, length / 2, -width / 2, width / 2, 0.32, height, paint),
        box(-0.46 * length, 0.5 * length + 0.01, -width / 2 - 0.01, width / 2 + 0.01, 0.5 * height, 0.88 * height,
            0.05),  # the window band, proud of the body
        *truck_wheels(length, width, (-0.3, 0.36), radius=0.48),
    ]


def truck_trailer(length: float, width: float, height: float, rng: np.random.Generator) -> list[Row]:
    """A tractor unit pulling a semi-trailer: one Vehicle box around both."""
    cab = 2.3
    cab_h = min(height, float(rng.uniform(3.0, 3.6)))
    trailer_front = length / 2 - cab - 0.6
    return [
        box(length / 2 - cab, length / 2, -width / 2 + 0.02, width / 2 - 0.02, 0.55, cab_h,
            float(rng.uniform(0.2, 0.7))),
        box(length / 2 - cab - 2.2, length / 2 - cab, -0.4 * width, 0.4 * width, 0.5, 1.15, 0.08),  # tractor chassis
        box(-length / 2, trailer_front, -width / 2, width / 2, 1.15, height, float(rng.uniform(0.35, 0.85))),
        *truck_wheels(length, width, (0.5 - 1.0 / length, 0.5 - (cab + 1.6) / length, -0.4, -0.33), radius=0.5),
    ]


Template = Callable[[float, float, float, np.random.Generator], list[Row]]
Sizer = Callable[[np.random.Generator], tuple[float, float, float]]


def _normal(mean: float, std: float, lo: float, hi: float) -> Callable[[np.random.Generator], float]:
    return lambda rng: float(np.clip(rng.normal(mean, std), lo, hi))


def _sizer(length, width, height) -> Sizer:
    return lambda rng: (length(rng), width(rng), height(rng))


@dataclass(frozen=True)
class Body:
    """A kind of road user's body: its class, size distribution (l, w, h in metres) and template."""

    label: str  # a CLASS_NAMES entry
    size: Sizer
    template: Template


BODIES: dict[str, Body] = {
    "sedan": Body("Vehicle", _sizer(_normal(4.75, 0.22, 4.3, 5.2), _normal(1.82, 0.05, 1.7, 1.95),
                                    _normal(1.46, 0.05, 1.36, 1.56)), sedan),
    "hatchback": Body("Vehicle", _sizer(_normal(4.1, 0.2, 3.6, 4.45), _normal(1.76, 0.05, 1.62, 1.86),
                                        _normal(1.49, 0.05, 1.4, 1.6)), hatchback),
    "suv": Body("Vehicle", _sizer(_normal(4.65, 0.25, 4.2, 5.1), _normal(1.9, 0.06, 1.8, 2.05),
                                  _normal(1.7, 0.07, 1.58, 1.85)), suv),
    "van": Body("Vehicle", _sizer(_normal(5.2, 0.4, 4.6, 6.0), _normal(2.0, 0.05, 1.9, 2.1),
                                  _normal(2.15, 0.2, 1.85, 2.6)), van),
    "pickup": Body("Vehicle", _sizer(_normal(5.5, 0.25, 5.1, 6.0), _normal(2.0, 0.06, 1.85, 2.1),
                                     _normal(1.85, 0.07, 1.7, 2.0)), pickup),
    "bus": Body("Vehicle", _sizer(lambda rng: float(rng.choice([rng.uniform(10.5, 13.5), 18.0])),
                                  _normal(2.55, 0.02, 2.5, 2.6), _normal(3.15, 0.1, 2.95, 3.4)), bus),
    "truck": Body("Vehicle", _sizer(lambda rng: float(rng.uniform(7.0, 10.0)), _normal(2.5, 0.03, 2.4, 2.6),
                                    lambda rng: float(rng.uniform(3.0, 3.8))), truck),
    "truck_trailer": Body("Vehicle", _sizer(lambda rng: float(rng.uniform(15.0, 16.8)), _normal(2.55, 0.02, 2.5, 2.6),
                                            lambda rng: float(rng.uniform(3.8, 4.0))), truck_trailer),
    "motorcycle": Body("VulnerableVehicle", _sizer(lambda rng: float(rng.uniform(1.9, 2.3)),
                                                   lambda rng: float(rng.uniform(0.7, 0.95)),
                                                   lambda rng: float(rng.uniform(1.4, 1.7))), motorcycle),
    "cyclist": Body("VulnerableVehicle", _sizer(lambda rng: float(rng.uniform(1.6, 2.0)),
                                                lambda rng: float(rng.uniform(0.6, 0.8)),
                                                lambda rng: float(rng.uniform(1.5, 1.85))), cyclist),
    "pedestrian": Body("Pedestrian", lambda rng: (float(rng.uniform(0.5, 0.9)), float(rng.uniform(0.55, 0.9)),
                                                  float(np.clip(rng.normal(1.72, 0.1), 1.4, 2.0))), pedestrian),
    "child": Body("Pedestrian", lambda rng: (float(rng.uniform(0.4, 0.6)), float(rng.uniform(0.45, 0.6)),
                                             float(rng.uniform(1.05, 1.4))), pedestrian),
}
"""Every body a road user of the generated scene kinds can have."""

TRAFFIC = {"sedan": 0.27, "hatchback": 0.2, "suv": 0.22, "van": 0.08, "pickup": 0.05, "bus": 0.03, "truck": 0.05,
           "truck_trailer": 0.03, "motorcycle": 0.07}
"""Bodies of moving traffic, by share."""
PARKED = {"sedan": 0.3, "hatchback": 0.27, "suv": 0.26, "van": 0.1, "pickup": 0.06, "motorcycle": 0.01}
"""Bodies of parked vehicles, by share."""


def draw(rng: np.random.Generator, shares: dict[str, float]) -> str:
    """A name drawn by its share (one uniform draw of `rng`)."""
    u = float(rng.random()) * sum(shares.values())
    for name, share in shares.items():
        if u < share:
            return name
        u -= share
    return name


draw_body = draw
"""A body name drawn from a mix of shares (TRAFFIC, PARKED)."""
