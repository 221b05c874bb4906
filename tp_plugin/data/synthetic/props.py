"""Templates of static clutter, in an object frame (x along its length, z up, standing on the ground at
the origin): solids that are no class, so that "a box-shaped return" is not enough to be a road user.

`pole`, `tree` and `bush` are the v1 world's (their draws are frozen). `PROPS` names every template the
generated scene kinds place: bins, benches, bollards, hedges, kiosks, shelters, barriers, trailers
without a tractor, containers, cabinets, planters, bales, poles, trees, bushes. Their trees, bushes and
hedges are foliage the beam enters (`leafy`), and most of their buildings have windows through which
the beam sees the inside (`building`): see tp_plugin.data.synthetic.primitives.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .primitives import BOX, CYLINDER, ELLIPSOID
from .shapes import Medium, Row, box, truck_wheels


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


FOLIAGE_FREE_PATH = {"tree": (0.5, 2.5), "bush": (0.25, 0.9), "hedge": (0.15, 0.5)}
"""Range (m) of the mean free path of a beam inside a tree crown, a bush and a hedge (dense foliage stops a
beam within a few tens of centimetres, a thin crown lets some beams through)."""
WINDOWED_SHARE = 0.85  # share of the generated scenes' buildings with windows


def leafy(rows: list[Row], rng: np.random.Generator, kind: str) -> list[Row]:
    """`rows` with their foliage (the ellipsoids of a tree or bush, the box of a hedge) made a medium."""
    mfp = float(rng.uniform(*FOLIAGE_FREE_PATH[kind]))
    medium: Medium = (mfp, 0.0, 0.0, 0.0, 0.0)
    foliage = BOX if kind == "hedge" else ELLIPSOID
    return [(*r[:5], medium) if r[0] == foliage else r for r in rows]  # type: ignore[misc]


def leafy_tree(rng: np.random.Generator) -> list[Row]:
    """`tree` with a crown the beam enters."""
    return leafy(tree(rng), rng, "tree")


def leafy_bush(rng: np.random.Generator) -> list[Row]:
    """`bush` the beam enters."""
    return leafy(bush(rng), rng, "bush")


def bin_(rng: np.random.Generator) -> list[Row]:
    if rng.random() < 0.5:  # a wheelie bin
        w = float(rng.uniform(0.55, 0.75))
        return [box(-w / 2, w / 2, -0.36, 0.36, 0.0, float(rng.uniform(0.95, 1.1)), float(rng.uniform(0.1, 0.5)))]
    r = float(rng.uniform(0.22, 0.35))
    h = float(rng.uniform(0.8, 1.0))
    return [(CYLINDER, (0.0, 0.0, h / 2), (r, r, h / 2), 0.0, float(rng.uniform(0.15, 0.5)))]


def bench(rng: np.random.Generator) -> list[Row]:
    length = float(rng.uniform(1.5, 2.2))
    refl = float(rng.uniform(0.2, 0.5))
    return [
        box(-length / 2, length / 2, -0.25, 0.2, 0.42, 0.48, refl),  # seat
        box(-length / 2, length / 2, 0.2, 0.26, 0.48, 0.88, refl),  # backrest
        box(-length / 2, -length / 2 + 0.08, -0.25, 0.26, 0.0, 0.42, 0.3),  # legs
        box(length / 2 - 0.08, length / 2, -0.25, 0.26, 0.0, 0.42, 0.3),
    ]


def bollard(rng: np.random.Generator) -> list[Row]:
    r = float(rng.uniform(0.06, 0.13))
    h = float(rng.uniform(0.7, 1.1))
    return [(CYLINDER, (0.0, 0.0, h / 2), (r, r, h / 2), 0.0, float(rng.uniform(0.3, 0.9)))]


def hedge(rng: np.random.Generator, length: float | None = None) -> list[Row]:
    length = float(rng.uniform(2.0, 12.0)) if length is None else length
    w = float(rng.uniform(0.6, 1.3))
    height = float(rng.uniform(0.8, 2.0))
    return leafy([box(-length / 2, length / 2, -w / 2, w / 2, 0.0, height, float(rng.uniform(0.4, 0.6)))], rng,
                 "hedge")


def kiosk(rng: np.random.Generator) -> list[Row]:
    lx, ly, h = float(rng.uniform(1.5, 3.5)), float(rng.uniform(1.5, 3.0)), float(rng.uniform(2.4, 3.2))
    refl = float(rng.uniform(0.25, 0.7))
    return [
        box(-lx / 2, lx / 2, -ly / 2, ly / 2, 0.0, h - 0.2, refl),
        box(-lx / 2 - 0.3, lx / 2 + 0.3, -ly / 2 - 0.3, ly / 2 + 0.3, h - 0.2, h, float(rng.uniform(0.2, 0.6))),  # roof
    ]


def shelter(rng: np.random.Generator) -> list[Row]:
    """A bus or tram shelter: a back wall, side panels and a roof, open to the front."""
    length, depth, h = float(rng.uniform(3.0, 6.0)), float(rng.uniform(1.3, 1.8)), float(rng.uniform(2.3, 2.7))
    glass = float(rng.uniform(0.05, 0.2))
    return [
        box(-length / 2, length / 2, depth / 2 - 0.05, depth / 2, 0.1, h - 0.1, glass),
        box(-length / 2, -length / 2 + 0.05, -depth / 2, depth / 2, 0.1, h - 0.1, glass),
        box(length / 2 - 0.05, length / 2, -depth / 2, depth / 2, 0.1, h - 0.1, glass),
        box(-length / 2, length / 2, -depth / 2, depth / 2, h - 0.1, h, float(rng.uniform(0.3, 0.6))),
    ]


def barrier(rng: np.random.Generator) -> list[Row]:
    if rng.random() < 0.5:  # a concrete jersey barrier
        length = float(rng.uniform(2.0, 4.0))
        return [box(-length / 2, length / 2, -0.3, 0.3, 0.0, 0.3, 0.35),
                box(-length / 2, length / 2, -0.12, 0.12, 0.3, float(rng.uniform(0.8, 1.0)), 0.35)]
    length = float(rng.uniform(2.5, 3.5))  # a construction fence panel on two feet
    return [box(-length / 2, length / 2, -0.03, 0.03, 0.15, float(rng.uniform(1.8, 2.1)), float(rng.uniform(0.2, 0.5))),
            box(-length / 2, -length / 2 + 0.6, -0.3, 0.3, 0.0, 0.15, 0.3),
            box(length / 2 - 0.6, length / 2, -0.3, 0.3, 0.0, 0.15, 0.3)]


def trailer(rng: np.random.Generator) -> list[Row]:
    """A trailer standing without a tractor: a car trailer, a box trailer or a parked semi-trailer."""
    paint = float(rng.uniform(0.2, 0.8))
    u = rng.random()
    if u < 0.35:  # an open car trailer: a flat bed with low sides and a drawbar
        length, width = float(rng.uniform(2.2, 3.5)), float(rng.uniform(1.3, 1.8))
        return [box(-length / 2, length / 2, -width / 2, width / 2, 0.45, 0.75, paint),
                box(length / 2, length / 2 + 1.0, -0.05, 0.05, 0.35, 0.45, 0.3),
                *truck_wheels(length, width, (0.0,), radius=0.3)]
    if u < 0.75:  # a box trailer
        length, width, h = float(rng.uniform(3.0, 5.0)), float(rng.uniform(1.6, 2.1)), float(rng.uniform(1.8, 2.5))
        return [box(-length / 2, length / 2, -width / 2, width / 2, 0.5, h, paint),
                box(length / 2, length / 2 + 1.2, -0.05, 0.05, 0.4, 0.5, 0.3),
                *truck_wheels(length, width, (-0.05, 0.1), radius=0.32)]
    length, h = float(rng.uniform(12.0, 13.6)), float(rng.uniform(3.8, 4.0))  # a semi-trailer on its landing legs
    return [box(-length / 2, length / 2, -1.27, 1.27, 1.2, h, paint),
            box(length / 2 - 3.2, length / 2 - 3.0, -1.0, 1.0, 0.0, 1.2, 0.3),
            *truck_wheels(length, 2.55, (-0.42, -0.35), radius=0.5)]


def container(rng: np.random.Generator) -> list[Row]:
    length = float(rng.choice([6.06, 12.19]))
    return [box(-length / 2, length / 2, -1.22, 1.22, 0.0, 2.59, float(rng.uniform(0.2, 0.7)))]


def cabinet(rng: np.random.Generator) -> list[Row]:
    """An electrical cabinet or a ticket machine."""
    lx, ly, h = float(rng.uniform(0.6, 1.4)), float(rng.uniform(0.35, 0.6)), float(rng.uniform(1.2, 1.9))
    return [box(-lx / 2, lx / 2, -ly / 2, ly / 2, 0.0, h, float(rng.uniform(0.2, 0.6)))]


def planter(rng: np.random.Generator) -> list[Row]:
    side = float(rng.uniform(0.8, 1.8))
    h = float(rng.uniform(0.4, 0.8))
    rz = float(rng.uniform(0.3, 0.7))
    return [box(-side / 2, side / 2, -side / 2, side / 2, 0.0, h, 0.35),
            (ELLIPSOID, (0.0, 0.0, h + 0.6 * rz), (0.45 * side, 0.45 * side, rz), 0.0, float(rng.uniform(0.4, 0.55)))]


def bale(rng: np.random.Generator) -> list[Row]:
    """A round hay bale standing on its end."""
    r = float(rng.uniform(0.6, 0.8))
    h = float(rng.uniform(1.1, 1.3))
    return [(CYLINDER, (0.0, 0.0, h / 2), (r, r, h / 2), 0.0, float(rng.uniform(0.4, 0.6)))]


def wall(length: float, height: float, thickness: float, refl: float) -> list[Row]:
    """A fence, wall or guard rail along x."""
    return [box(-length / 2, length / 2, -thickness / 2, thickness / 2, 0.0, height, refl)]


def building(length: float, depth: float, height: float, rng: np.random.Generator) -> list[Row]:
    """A block; most (WINDOWED_SHARE) have a grid of windows through which the beam returns from inside."""
    row = box(-length / 2, length / 2, -depth / 2, depth / 2, 0.0, height, float(rng.uniform(0.2, 0.7)))
    if rng.random() >= WINDOWED_SHARE:
        return [row]
    period, floor = float(rng.uniform(2.5, 4.5)), float(rng.uniform(2.8, 3.8))
    medium: Medium = (float(rng.uniform(1.5, 6.0)), period, period * float(rng.uniform(0.45, 0.75)), floor,
                      floor * float(rng.uniform(0.4, 0.7)))
    return [(*row, medium)]


PROPS: dict[str, Callable[[np.random.Generator], list[Row]]] = {
    "bin": bin_, "bench": bench, "bollard": bollard, "hedge": hedge, "kiosk": kiosk, "shelter": shelter,
    "barrier": barrier, "trailer": trailer, "container": container, "cabinet": cabinet, "planter": planter,
    "bale": bale, "pole": pole, "tree": leafy_tree, "bush": leafy_bush,
}
"""Static clutter by name: solids of no class (the detector must learn they are not road users)."""
