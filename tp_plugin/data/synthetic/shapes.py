"""Solid templates of road users and static clutter, in an object frame (x forward, z up, origin on the
ground under the box centre). A road user's annotated box is (0, 0, height/2) with size (length, width, height).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .primitives import BOX, CYLINDER, ELLIPSOID, Primitives

Row = tuple[int, tuple[float, float, float], tuple[float, float, float], float, float]
"""(kind, centre, half extents, yaw, reflectivity) of one primitive."""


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


def pole(rng: np.random.Generator) -> list[Row]:
    r = float(rng.uniform(0.07, 0.14))
    height = float(rng.uniform(4.5, 9.0))
    rows: list[Row] = [(CYLINDER, (0.0, 0.0, height / 2), (r, r, height / 2), 0.0, float(rng.uniform(0.25, 0.6)))]
    if rng.random() < 0.35:  # a retro-reflective sign
        rows.append((BOX, (0.0, 0.0, 2.6), (0.03, 0.35, 0.35), 0.0, 0.95))
    return rows


def tree(rng: np.random.Generator) -> list[Row]:
    r = float(rng.uniform(0.12, 0.3))
    trunk = float(rng.uniform(1.8, 3.5))
    rx = float(rng.uniform(1.2, 3.5))
    rz = float(rng.uniform(1.2, 3.0))
    return [
        (CYLINDER, (0.0, 0.0, trunk / 2), (r, r, trunk / 2), 0.0, 0.3),
        (ELLIPSOID, (0.0, 0.0, trunk + 0.8 * rz), (rx, rx * float(rng.uniform(0.8, 1.2)), rz),
         float(rng.uniform(0, np.pi)), float(rng.uniform(0.35, 0.6))),
    ]


def bush(rng: np.random.Generator) -> list[Row]:
    rz = float(rng.uniform(0.4, 1.0))
    return [(ELLIPSOID, (0.0, 0.0, 0.6 * rz), (float(rng.uniform(0.5, 1.6)), float(rng.uniform(0.5, 1.6)), rz),
             float(rng.uniform(0, np.pi)), float(rng.uniform(0.35, 0.55)))]


def rows_to_primitives(rows: list[Row], instance: ArrayLike) -> Primitives:
    """A primitive table from template rows and the instance id of each row."""
    if not rows:
        return Primitives.empty()
    return Primitives(
        np.array([r[0] for r in rows], np.int8),
        np.array([r[1] for r in rows], np.float64),
        np.array([r[2] for r in rows], np.float64),
        np.array([r[3] for r in rows], np.float64),
        np.array([r[4] for r in rows], np.float64),
        np.asarray(instance, np.int64),
    )
