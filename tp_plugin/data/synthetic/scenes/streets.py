"""Streets for the generated scene kinds: a cross-section along a reference path, and what fills it.

Right-hand traffic: along the path's direction the forward lanes lie to its right (d < 0) and the
lanes driven the other way to its left. From the centre line outwards, on each side: the lanes, a
bike lane, a parking lane, the curb, the sidewalk (a raised slab whose inner 40% is the furniture
strip with poles, trees, bins and benches, and whose outer 60% is kept free for walking), a setback,
then the buildings (urban), yards with hedges and trees (suburban) or nothing (`roadside` places
those and the street furniture; this module the surfaces and road users). Content is drawn per
SEGMENT metres of station from a generator of its own (the kind's `scene_rngs(...)(key, segment)`), so a
street is the same whatever stretch of it a scene asks for.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .. import shapes
from ..paths import Path
from .geometry import rect_quad
from .world import KEEP, ROAD, SIDEWALK, World

SEGMENT = 50.0
BAY_WIDTH, BAY_LENGTH = 2.6, 5.0  # metres of an angled or perpendicular parking bay
PIECE = 10.0  # metres per slab and walkable piece along a street
ZONE_PIECE = 30.0  # metres per marked zone (the grid marks where props may not stand)

Side = int  # -1: right of the path (the forward lanes), +1: left

@dataclass(frozen=True)
class CrossSection:
    """Widths (metres) across a street, see the module docstring."""

    lanes: tuple[int, int]  # forward (right side), backward (left side)
    lane_width: float
    bike: tuple[float, float]  # bike lane width right, left (0: none)
    parking: tuple[float, float]  # parking lane width right, left (0: none)
    sidewalk: tuple[float, float]  # sidewalk width right, left (0: none, a shoulder)
    curb: float  # height of the raised sidewalks (0: at grade)
    setback: tuple[float, float] = (1.0, 1.0)  # from the sidewalk's outer edge to the buildings
    median: float = 0.0
    bays: tuple[float, float] = (0.0, 0.0)  # angle (degrees) of the parking bays to the street, 0: parallel

    @staticmethod
    def _i(side: Side) -> int:
        return 0 if side < 0 else 1

    def lane_d(self, side: Side, i: int) -> float:
        """Offset of lane i (0 nearest the centre) on a side."""
        return side * (self.median / 2 + (i + 0.5) * self.lane_width)

    def lanes_end(self, side: Side) -> float:
        return self.median / 2 + self.lanes[self._i(side)] * self.lane_width

    def bike_d(self, side: Side) -> float:
        return side * (self.lanes_end(side) + self.bike[self._i(side)] / 2)

    def parking_d(self, side: Side) -> float:
        k = self._i(side)
        return side * (self.lanes_end(side) + self.bike[k] + self.parking[k] / 2)

    def curb_d(self, side: Side) -> float:
        """Distance (unsigned) from the centre line to the curb: the edge of the road surface."""
        k = self._i(side)
        return self.lanes_end(side) + self.bike[k] + self.parking[k]

    def sidewalk_span(self, side: Side) -> tuple[float, float]:
        """(inner, outer) distance of the sidewalk (unsigned)."""
        e = self.curb_d(side)
        return e, e + self.sidewalk[self._i(side)]

    def facade(self, side: Side) -> float:
        return self.sidewalk_span(side)[1] + self.setback[self._i(side)]


def _bays(rng: np.random.Generator, xs: CrossSection, share: float) -> CrossSection:
    """With probability `share`, angled or perpendicular bays instead of parallel parking on one side."""
    if rng.random() >= share:
        return xs
    side = int(rng.integers(0, 2))
    angle = float(rng.choice([45.0, 60.0, 90.0]))
    theta = np.deg2rad(angle)
    depth = float(BAY_LENGTH * np.sin(theta) + BAY_WIDTH * np.cos(theta))
    parking = tuple(depth if k == side else xs.parking[k] for k in range(2))
    bays = tuple(angle if k == side else 0.0 for k in range(2))
    return replace(xs, parking=parking, bays=bays)  # type: ignore[arg-type]


def draw_cross_section(rng: np.random.Generator, style: str) -> CrossSection:
    """A random cross-section of a street style: multi (2-3 lanes a way), two_lane, narrow, one_way; the
    last two may have angled or perpendicular parking bays along one side."""
    w = float(rng.uniform(2.9, 3.6))
    curb = float(rng.uniform(0.1, 0.17))
    if style == "multi":
        n = int(rng.integers(2, 4))
        lanes = (n, n if rng.random() < 0.8 else n - 1)
        bike = (1.6, 1.6) if rng.random() < 0.4 else (0.0, 0.0)
        parking = (2.3, 2.3) if rng.random() < 0.3 else (0.0, 0.0)
        return CrossSection(lanes, w, bike, parking, (float(rng.uniform(2.5, 5.0)),) * 2, curb,
                            (float(rng.uniform(0.0, 3.0)),) * 2, float(rng.choice([0.0, 0.0, 2.0, 4.0])))
    if style == "one_way":
        lanes = (int(rng.integers(1, 3)), 0)
        bike = (1.5 if rng.random() < 0.4 else 0.0, 0.0)
        return _bays(rng, CrossSection(lanes, w, bike, (2.2, 2.2 if rng.random() < 0.7 else 0.0),
                                       (float(rng.uniform(1.5, 3.0)),) * 2, curb, (0.0, 0.0)), 0.35)
    if style == "narrow":
        return CrossSection((1, 1), float(rng.uniform(2.6, 3.0)), (0.0, 0.0),
                            (2.0 if rng.random() < 0.6 else 0.0, 2.0 if rng.random() < 0.3 else 0.0),
                            (float(rng.uniform(1.2, 2.2)),) * 2, curb, (0.0, 0.0))
    bike = (1.5, 1.5) if rng.random() < 0.5 else (0.0, 0.0)
    parking = (2.2 if rng.random() < 0.5 else 0.0, 2.2 if rng.random() < 0.5 else 0.0)
    return _bays(rng, CrossSection((1, 1), w, bike, parking, (float(rng.uniform(1.8, 4.0)),) * 2, curb,
                                   (float(rng.uniform(0.0, 5.0)),) * 2), 0.3)


@dataclass
class Street:
    """A cross-section laid along `path` between stations s_lo and s_hi; no sidewalk, parking or building
    inside the `cuts` (station intervals: junctions, entrances), no parking or prop in `clear` ones."""

    path: Path
    xs: CrossSection
    s_lo: float
    s_hi: float
    key: tuple[int, ...]  # generator key of this street's segments
    frontage: tuple[str, str] = ("facades", "facades")  # right, left: facades, yards or open
    cuts: list[tuple[float, float]] = field(default_factory=list)
    bend: float = 0.0  # the largest |curvature| of the path, 1/m
    clear: list[tuple[float, float]] = field(default_factory=list)  # no prop or parked car (a crossing)
    side_cuts: dict[int, list[tuple[float, float]]] = field(default_factory=lambda: {-1: [], 1: []})  # one side's

    def _cuts(self, side: Side | None) -> list[tuple[float, float]]:
        return self.cuts + (self.side_cuts[side] if side is not None else [])

    def cut(self, s: float, pad: float = 0.0, side: Side | None = None) -> bool:
        """Whether station s (give or take pad) is in a cut or a clear interval (of that side, if given)."""
        return any(a - pad <= s <= b + pad for a, b in self._cuts(side) + self.clear)

    def pose(self, s: float, d: float) -> tuple[float, float, float]:
        """Map (x, y) and the street's heading at station s, offset d."""
        return self.path.point(s, d)

    def pieces(self, lo: float, hi: float, piece: float = 0.0, side: Side | None = None) -> list[tuple[float, float]]:
        """(start, end) stations of at most `piece` (default PIECE) long pieces covering [lo, hi] minus the cuts
        (and that side's)."""
        piece = piece or PIECE
        spans = [(lo, hi)]
        for c0, c1 in self._cuts(side):
            spans = [part for a, b in spans for part in ((a, min(b, c0)), (max(a, c1), b)) if part[1] - part[0] > 0.3]
        out = []
        for a, b in spans:
            n = max(1, int(np.ceil((b - a) / piece)))
            edges = np.linspace(a, b, n + 1)
            out += [(float(edges[i]), float(edges[i + 1])) for i in range(n)]
        return out


def segments(st: Street) -> list[tuple[int, float, float]]:
    """(index, start, end) of the SEGMENT-long stretches of a street (its ends are whole segments)."""
    k0, k1 = int(np.floor(st.s_lo / SEGMENT + 1e-9)), int(np.ceil(st.s_hi / SEGMENT - 1e-9))
    return [(k, k * SEGMENT, (k + 1) * SEGMENT) for k in range(k0, k1)]


def lay(world: World, st: Street) -> None:
    """The street's surfaces: the road (ROAD zone), raised sidewalks (slabs, walkable, walking strip KEEP)."""
    xs = st.xs
    right, left = xs.curb_d(-1), xs.curb_d(1)
    piece = min(ZONE_PIECE, max(5.0, float(np.sqrt(1.2 / st.bend)) if st.bend > 0 else ZONE_PIECE))
    bend = piece**2 * st.bend / 8 + 0.05  # how far a zone's chord strays from a bent street
    for a in np.arange(st.s_lo, st.s_hi, PIECE):
        b = min(a + PIECE, st.s_hi)
        x, y, th = st.pose((a + b) / 2, (left - right) / 2)
        world.road_area(rect_quad(x, y, th, (b - a) / 2 + 0.05, (left + right) / 2))
    for a in np.arange(st.s_lo, st.s_hi, piece):  # marks on the grid: longer pieces
        b = min(a + piece, st.s_hi)
        x, y, th = st.pose((a + b) / 2, (left - right) / 2)
        world.zone(x, y, th, (b - a) / 2 + 0.3, (left + right) / 2 + bend, ROAD)
    for side in (-1, 1):
        inner, outer = xs.sidewalk_span(side)
        if outer - inner < 0.5:
            continue
        width = outer - inner
        for a, b in st.pieces(st.s_lo, st.s_hi, side=side):
            x, y, th = st.pose((a + b) / 2, side * (inner + outer) / 2)
            if xs.curb > 0:
                world.slab(x, y, th, (b - a) / 2, width / 2, xs.curb, 0.3)
            world.walkable(rect_quad(x, y, th, (b - a) / 2 + 0.05, width / 2))
        walk_in = inner + 0.4 * width
        for a, b in st.pieces(st.s_lo, st.s_hi, piece, side):
            x, y, th = st.pose((a + b) / 2, side * (inner + outer) / 2)
            world.zone(x, y, th, (b - a) / 2, width / 2 + bend, SIDEWALK)
            x, y, th = st.pose((a + b) / 2, side * (walk_in + outer) / 2)
            world.zone(x, y, th, (b - a) / 2, (outer - walk_in) / 2 + bend, KEEP)


def lane_paths(world: World, st: Street) -> dict[tuple[int, int], int]:
    """A path per lane, (side, lane) -> path id; the left side's lanes run against the reference path."""
    out = {}
    for side in (-1, 1):
        for i in range(st.xs.lanes[0 if side < 0 else 1]):
            p = st.path.offset(st.xs.lane_d(side, i))
            out[(side, i)] = world.add_path(p if side < 0 else p.reversed())
    return out


def lane_station(st: Street, side: Side, s: float) -> float:
    """The station on a lane path (see lane_paths) of reference station s."""
    return s if side < 0 else -s


def traffic(world: World, path: int, lo: float, hi: float, rng: np.random.Generator, rate: float,
            speed: tuple[float, float], mix: dict[str, float]) -> None:
    """Vehicles along lane-path stations [lo, hi]: one per slot with probability `rate`, all at the
    lane's speed profile (v0, accel), so that they keep their gaps."""
    slot = max(9.0, 1.3 * speed[0] + 7.0)
    for s in np.arange(lo + float(rng.uniform(0.0, slot)), hi, slot):
        if rng.random() < rate:
            body = shapes.draw_body(rng, mix)
            world.road_user(body, path, float(s) + float(rng.uniform(-1.5, 1.5)), speed[0], rng, accel=speed[1])


def queue(world: World, path: int, front: float, lo: float, rng: np.random.Generator, rate: float,
          mix: dict[str, float]) -> None:
    """A standing queue on a lane path, bumper to bumper back from station `front` (not beyond `lo`):
    each next vehicle is there with probability `rate`, so its length is geometric."""
    s = front
    while s > lo and rng.random() < rate:
        body = shapes.draw_body(rng, mix)
        size = shapes.BODIES[body].size(rng)
        world.road_user(body, path, s - size[0] / 2, 0.0, rng, size=size)
        s -= size[0] + float(rng.uniform(1.5, 3.5))


def parked(world: World, st: Street, side: Side, lo: float, hi: float, rng: np.random.Generator, rate: float,
           people: float = 0.0) -> None:
    """Parallel-parked vehicles in a side's parking lane, each on a path of its own (standing); in a gap
    between two of them, with probability `people` a gap, someone standing or stepping to the sidewalk."""
    width = st.xs.parking[0 if side < 0 else 1]
    if width <= 0:
        return
    if st.xs.bays[0 if side < 0 else 1] > 0:
        _bays_parked(world, st, side, lo, hi, rng, rate)
        return
    s = lo + float(rng.uniform(0.0, 3.0))
    while s < hi:
        if rng.random() < people and not st.cut(s + 1.5, 2.0, side):
            gap = float(rng.uniform(1.8, 2.6))
            x, y, th = st.pose(s + gap / 2, st.xs.parking_d(side))
            world.walkable(rect_quad(x, y, th, gap / 2, width / 2 + 0.1))
            toward = th - side * np.pi / 2  # facing the curb
            walking = rng.random() < 0.5
            heading = toward if walking or rng.random() < 0.5 else toward + np.pi
            start = np.array([x, y]) - 0.3 * np.array([np.cos(heading), np.sin(heading)])
            path = world.add_path(Path.straight(start, heading, width / 2 + 0.2, before=0.5))
            world.road_user("pedestrian", path, 0.0, float(rng.uniform(0.6, 1.2)) if walking else 0.0, rng)
            s += gap
            continue
        body = shapes.draw_body(rng, shapes.PARKED)
        size = shapes.BODIES[body].size(rng)
        s_c = s + size[0] / 2
        if rng.random() < rate and not st.cut(s_c, size[0], side):
            x, y, th = st.pose(s_c, st.xs.parking_d(side) + side * float(rng.uniform(-0.15, 0.25)))
            th += float(rng.choice([0.0, np.pi]) if st.xs.lanes[1] == 0 else (0.0 if side < 0 else np.pi))
            th += float(rng.normal(0.0, 0.03))
            world.road_user(body, world.add_path(Path.straight((x, y), th, 1.0, before=1.0)), 0.0, 0.0, rng, size=size)
        s += size[0] + float(rng.uniform(0.6, 3.0))


def _bays_parked(world: World, st: Street, side: Side, lo: float, hi: float, rng: np.random.Generator,
                 rate: float) -> None:
    """Vehicles in angled or perpendicular bays: entered forwards turning towards the curb (nose in),
    perpendicular ones sometimes reversed in."""
    k = 0 if side < 0 else 1
    theta = float(np.deg2rad(st.xs.bays[k]))
    pitch = BAY_WIDTH / np.sin(theta)
    # The direction of the traffic that parks here, and whether it turns right (to its right curb) or left.
    travel_sign = 1.0 if (side < 0 or st.xs.lanes[1] == 0) else -1.0
    turn = -side * travel_sign  # +1 turns left into the bay, -1 right
    first = np.ceil(lo / pitch) * pitch  # bays on a grid of the street's stations, whatever the stretch
    for s in np.arange(first, hi, pitch):
        if rng.random() >= rate or st.cut(float(s), pitch, side):
            continue
        body = shapes.draw_body(rng, shapes.PARKED)
        size = shapes.BODIES[body].size(rng)
        x, y, h = st.pose(float(s), st.xs.parking_d(side))
        heading = h + (0.0 if travel_sign > 0 else np.pi) + turn * theta
        if theta > 1.5 and rng.random() < 0.3:
            heading += np.pi  # reversed in
        heading += float(rng.normal(0.0, 0.03))
        world.road_user(body, world.add_path(Path.straight((x, y), heading, 1.0, before=1.0)), 0.0, 0.0, rng, size=size)


def people(world: World, st: Street, lo: float, hi: float, rng: np.random.Generator, rate: float,
           history: float) -> None:
    """Pedestrians on the sidewalks: walking the walking strip either way, or standing."""
    for side in (-1, 1):
        inner, outer = st.xs.sidewalk_span(side)
        if outer - inner < 0.8:
            continue
        for s in np.arange(lo + 2.0, hi, 4.0):
            if rng.random() >= rate or st.cut(float(s), 3.0, side):
                continue
            body = "child" if rng.random() < 0.08 else "pedestrian"
            d = side * float(rng.uniform(inner + 0.45 * (outer - inner), outer - 0.35))
            if rng.random() < 0.3:  # standing, facing anywhere
                x, y, _ = st.pose(float(s), d)
                path = world.add_path(Path.straight((x, y), float(rng.uniform(-np.pi, np.pi)), 1.0, before=1.0))
                world.road_user(body, path, 0.0, 0.0, rng)
                continue
            v = float(rng.uniform(0.8, 1.7))
            lane = st.path.offset(d)
            forward = rng.random() < 0.5
            path = world.add_path(lane if forward else lane.reversed())
            world.road_user(body, path, float(s) if forward else -float(s), v, rng)


def cyclists(world: World, st: Street, paths: dict[tuple[int, int], int], lo: float, hi: float,
             rng: np.random.Generator, rate: float) -> None:
    """Cyclists in the bike lanes, or at the edge of the outer lane where there is none."""
    for side in (-1, 1):
        k = 0 if side < 0 else 1
        if st.xs.bike[k] > 0:
            lane = st.path.offset(st.xs.bike_d(side))
            path = world.add_path(lane if side < 0 else lane.reversed())
        elif st.xs.lanes[k] > 0:
            d = side * (st.xs.lanes_end(side) - 0.9)
            lane = st.path.offset(d)
            path = world.add_path(lane if side < 0 else lane.reversed())
        else:
            continue
        for s in np.arange(lo + 5.0, hi, 10.0):
            if rng.random() < rate:
                v = 0.0 if rng.random() < 0.1 else float(rng.uniform(3.0, 8.0))
                world.road_user("cyclist", path, float(s) if side < 0 else -float(s), v, rng)
