"""The toolkit the generated scene kinds build with: a map of one scene, filled piece by piece.

A kind lays out its paths (lanes, aisles, walkways), zones (road surface and walking strips where no
clutter may stand), raised slabs (sidewalks), walkable areas, ground patches, then props (static solids,
placed only where their footprint is free) and candidate road users. `finish` keeps the road users that
fit: none overlapping a prop, the ego or another kept road user at any time of a fixed horizon before
the keyframe (so what is kept does not depend on the history asked for), pedestrians only where people
walk; then it moves everything into the keyframe's ego frame and returns the Scene.

Props and zones are oriented rectangles in a bucketed index, checked exactly (separating axes) with a
small gap, so two props never overlap, nor a prop and a zone it may not stand on; road users too are
checked exactly, at every time of the horizon.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from registry.errors import suggest

from ...types import class_id
from .. import shapes
from ..ground import Ground
from ..paths import Path, PathTable
from ..primitives import Primitives
from ..road import SpeedProfile, travelled
from ..scene import Agents, EgoTrack, Scene, slab_top
from .geometry import BoxIndex, circles_meet, in_quads_pairs, obb_overlap

ROAD, KEEP, PROP, SIDEWALK = 1, 2, 4, 8  # marks of indexed rectangles: traffic area, kept free, a prop, a sidewalk
PROP_GAP = 0.05  # metres every rectangle grows by when a prop is checked (two props stay 0.1 m apart)
HORIZON = np.round(np.arange(-30, 1) * 0.1, 10)  # seconds at which road users must not collide
EGO_SIZE = (4.8, 2.0)  # the ego's footprint, centred on its origin
EGO_FLAT = np.linspace(-10.0, 0.0, 41)  # seconds over which the ego stays on flat ground (else no grade)
PEDESTRIAN = class_id("Pedestrian")


@dataclass
class _Candidate:
    body: str
    size: tuple[float, float, float]
    rows: list[shapes.Row]
    path: int
    s0: float
    v0: float
    accel: float
    v_max: float


class World:
    """The scene being built, in a map frame (see the module docstring)."""

    def __init__(self) -> None:
        self.index = BoxIndex()
        self.paths: list[Path] = []
        self.candidates: list[_Candidate] = []
        self.props: list[tuple[float, float, float, list[shapes.Row]]] = []
        self.prop_boxes: list[tuple[float, float, float, float, float]] = []
        self.prop_names: list[str] = []
        self.slabs: list[tuple[float, float, float, float, float, float, float]] = []
        self.walk: list[np.ndarray] = []
        self.roads: list[np.ndarray] = []
        self.patches: list[tuple[float, float, float, float, float, float]] = []

    # -- layout ---------------------------------------------------------------------------------
    def add_path(self, path: Path) -> int:
        self.paths.append(path)
        return len(self.paths) - 1

    def shifted_path(self, path_id: int, s0: float) -> int:
        """A copy of a path whose station 0 is its old station s0 (the ego's place at the keyframe)."""
        p = self.paths[path_id]
        return self.add_path(Path(p.s - s0, p.xy, p.heading))

    def zone(self, x: float, y: float, yaw: float, hx: float, hy: float, mark: int) -> None:
        """Mark a rectangle ROAD (traffic), KEEP (a walking strip, a crossing) or SIDEWALK: no prop stands
        there unless its placement allows the mark."""
        self.index.add((x, y, yaw, hx, hy), mark)

    def road_area(self, quad: np.ndarray) -> None:
        """A convex area (4, 2) of road surface (for the scene's record: where vehicles drive)."""
        self.roads.append(np.asarray(quad, np.float64))

    def walkable(self, quad: np.ndarray) -> None:
        """A convex area (4, 2), corners counter-clockwise, where people may walk."""
        self.walk.append(np.asarray(quad, np.float64))

    def slab(self, x: float, y: float, yaw: float, hx: float, hy: float, top: float, refl: float) -> None:
        """A raised surface (a sidewalk with its curb): a thin box people and props stand on."""
        self.slabs.append((x, y, yaw, hx, hy, top, refl))

    def patch(self, x: float, y: float, yaw: float, hx: float, hy: float, refl: float) -> None:
        """A ground patch of another material (grass, concrete, a marking)."""
        self.patches.append((x, y, hx, hy, yaw, refl))

    def prop(self, x: float, y: float, yaw: float, rows: list[shapes.Row], allow: int = 0, name: str = "") -> bool:
        """Place static solids at (x, y) turned by yaw if their footprint is free; whether it was.

        `allow` lists zone marks the prop may stand on anyway (ROAD for a trailer in a parking stall, say);
        `name` says what it is (a PROPS name, "building", "fence", ...), for the scene's record.
        """
        if not rows:
            return False
        fx, fy, hx, hy = shapes.footprint(rows)
        c, s = math.cos(yaw), math.sin(yaw)
        box = (x + c * fx - s * fy, y + s * fx + c * fy, yaw, hx, hy)
        if self.index.hits(box, (ROAD | KEEP | PROP | SIDEWALK) & ~allow, PROP_GAP):
            return False
        self.index.add(box, PROP)
        self.props.append((x, y, yaw, rows))
        self.prop_boxes.append(box)
        self.prop_names.append(name)
        return True

    def road_user(self, body: str, path: int, s0: float, v0: float, rng: np.random.Generator,
                  accel: float = 0.0, v_max: float = 30.0, size: tuple[float, float, float] | None = None) -> None:
        """A candidate road user of `body` (shapes.BODIES) at station s0 of path `path` at t = 0."""
        spec = shapes.BODIES[body]
        size = spec.size(rng) if size is None else size
        self.candidates.append(_Candidate(body, size, spec.template(*size, rng), path, float(s0), float(v0),
                                          float(accel), float(v_max)))

    # -- result ---------------------------------------------------------------------------------
    def _resolve(self, table: PathTable, ego_path: int, ego_speed: SpeedProfile) -> list[int]:
        """Indices of the candidates kept (see the module docstring), in candidate order."""
        cand = self.candidates
        if not cand:
            return []
        t = HORIZON
        path = np.array([c.path for c in cand])
        s = (np.array([c.s0 for c in cand])[:, None]
             + travelled(np.array([c.v0 for c in cand])[:, None], np.array([c.accel for c in cand])[:, None],
                         np.array([c.v_max for c in cand])[:, None], t[None, :]))
        xy, yaw = table.pose(np.repeat(path, len(t)), s.ravel(), np.zeros(s.size))
        half = np.array([c.size[:2] for c in cand]) / 2
        boxes = np.concatenate([xy, yaw[:, None], np.repeat(half, len(t), axis=0)], 1).reshape(len(cand), len(t), 5)
        exy, eyaw = table.pose(np.full(len(t), ego_path), ego_speed.distance(t), np.zeros(len(t)))
        ego = np.concatenate([exy, eyaw[:, None], np.tile(np.array(EGO_SIZE) / 2, (len(t), 1))], 1)
        ok = np.ones(len(cand), bool)
        radius = np.hypot(half[:, 0], half[:, 1])
        lo, hi = boxes[:, :, :2].min(1), boxes[:, :, :2].max(1)
        centre, reach = (lo + hi) / 2, np.hypot(*((hi - lo) / 2).T) + radius + 0.2  # a circle around each sweep
        # Pedestrians walk where people walk, at every time.
        walk = np.array(self.walk).reshape(-1, 4, 2)
        ped = np.flatnonzero([shapes.BODIES[c.body].label == "Pedestrian" for c in cand])
        if len(ped):
            ok[ped[~self._walking(boxes[ped, :, :2], walk)]] = False
        # No road user inside a prop or the ego, at any time.
        props = np.array(self.prop_boxes).reshape(-1, 5)
        if len(props):
            near = np.hypot(centre[:, None, 0] - props[None, :, 0], centre[:, None, 1] - props[None, :, 1]) \
                < reach[:, None] + np.hypot(props[:, 3], props[:, 4])[None, :]
            i, j = np.nonzero(near)
            k = np.tile(np.arange(len(t)), len(i))
            i, j = np.repeat(i, len(t)), np.repeat(j, len(t))
            close = circles_meet(boxes[i, k], props[j], 0.2)
            i, j, k = i[close], j[close], k[close]
            hit = obb_overlap(boxes[i, k], props[j], 0.05)
            ok[np.unique(i[hit])] = False
        flat, ego_t = boxes.reshape(-1, 5), np.tile(ego, (len(cand), 1))
        hit_ego = circles_meet(flat, ego_t, 0.5)
        hit_ego[hit_ego] = obb_overlap(flat[hit_ego], ego_t[hit_ego], 0.2)
        ok &= ~hit_ego.reshape(len(cand), len(t)).any(1)
        # Between road users: a conflict matrix over the horizon, then the earlier candidate wins.
        conflict = np.zeros((len(cand), len(cand)), bool)
        near = np.hypot(centre[:, None, 0] - centre[None, :, 0], centre[:, None, 1] - centre[None, :, 1]) \
            < reach[:, None] + reach[None, :]
        i, j = np.nonzero(np.triu(near, 1))
        k = np.tile(np.arange(len(t)), len(i))
        i, j = np.repeat(i, len(t)), np.repeat(j, len(t))
        close = circles_meet(boxes[i, k], boxes[j, k], 0.3)
        i, j, k = i[close], j[close], k[close]
        hit = obb_overlap(boxes[i, k], boxes[j, k], 0.1)
        conflict[i[hit], j[hit]] = conflict[j[hit], i[hit]] = True
        kept: list[int] = []
        for row in np.flatnonzero(ok):
            if not conflict[row, kept].any():
                kept.append(int(row))
        return kept

    @staticmethod
    def _walking(xy: np.ndarray, walk: np.ndarray) -> np.ndarray:
        """Per road user (xy: (P, T, 2) positions over time), whether it is in a walkable quad at every time."""
        if not len(walk):
            return np.zeros(len(xy), bool)
        q_lo, q_hi = walk.min(1), walk.max(1)  # (W, 2) bounding boxes of the quads
        p_lo, p_hi = xy.min(1), xy.max(1)
        near = ((q_lo[None] <= p_hi[:, None]) & (q_hi[None] >= p_lo[:, None])).all(-1)  # (P, W)
        i, j = np.nonzero(near)
        inside = np.zeros(xy.shape[:2], bool)
        if len(i):
            steps = xy.shape[1]
            hit = in_quads_pairs(xy[i].reshape(-1, 2), np.repeat(walk[j], steps, axis=0)).reshape(len(i), steps)
            np.logical_or.at(inside, i, hit)
        return np.asarray(inside.all(1), bool)

    def finish(self, scene_id: int, kind: str, environment: str, ego_path: int, ego_speed: SpeedProfile,
               ground: Ground | None = None) -> Scene:
        """The Scene, moved so that the ego is at the origin heading along +x at t = 0.

        `ground` (map frame; default flat asphalt) gets the patches; its grade is dropped if the ego would
        drive on it in the last EGO_FLAT seconds (the ego frame stands on flat ground)."""
        table = PathTable(self.paths)
        kept = self._resolve(table, ego_path, ego_speed)
        agents = self._agents(kept)
        g = ground if ground is not None else Ground()
        if self.patches:
            a = np.array(self.patches, np.float64)
            g = replace(g, patch_center=a[:, 0:2], patch_half=a[:, 2:4], patch_yaw=a[:, 4], patch_reflectivity=a[:, 5])
        ego_xy, _ = table.pose(np.full(len(EGO_FLAT), ego_path), ego_speed.distance(EGO_FLAT), np.zeros(len(EGO_FLAT)))
        if np.abs(g.height(ego_xy[:, 0], ego_xy[:, 1])).max() > 1e-9:  # the ego drives on the flat part
            g = replace(g, grade=0.0)
        slabs = np.array([sl[:6] for sl in self.slabs]).reshape(-1, 6)
        static, group = self._static(lambda xy: g.height(xy[:, 0], xy[:, 1]) + slab_top(slabs, xy))
        x0, y0 = self.paths[ego_path].to_world(ego_speed.distance(0.0), 0.0)[0]
        yaw0 = float(self.paths[ego_path].heading_at(ego_speed.distance(0.0)))
        c, s = np.cos(-yaw0), np.sin(-yaw0)
        shift = np.array([-(c * x0 - s * y0), -(s * x0 + c * y0), 0.0])
        table = table.transformed(-yaw0, shift)
        slabs = np.concatenate([slabs[:, :2] @ np.array([[c, s], [-s, c]]) + shift[:2], slabs[:, 2:3] - yaw0,
                                slabs[:, 3:]], 1)
        rot = np.array([[c, s], [-s, c]])
        walk = np.array(self.walk).reshape(-1, 4, 2) @ rot + shift[:2]
        roads = np.array(self.roads).reshape(-1, 4, 2) @ rot + shift[:2]
        return Scene(scene_id, kind, environment, table, EgoTrack(table.paths[ego_path], ego_speed), agents,
                     static.transformed(-yaw0, shift), g.transformed(-yaw0, shift), slabs, group, walk, roads,
                     np.array(self.prop_names, dtype="<U16"))

    def _agents(self, kept: list[int]) -> Agents:
        cand = [self.candidates[k] for k in kept]
        n = len(cand)
        if not n:
            return Agents.empty()
        rows, owner = [], []
        for i, c in enumerate(cand):
            rows += c.rows
            owner += [i] * len(c.rows)
        z = np.zeros(n)
        return Agents(
            track_id=np.arange(n, dtype=np.int64),
            label=np.array([class_id(shapes.BODIES[c.body].label) for c in cand], np.int64),
            size=np.array([c.size for c in cand], np.float64), path=np.array([c.path for c in cand], np.int64),
            s0=np.array([c.s0 for c in cand]), v0=np.array([c.v0 for c in cand]),
            accel=np.array([c.accel for c in cand]), v_max=np.array([c.v_max for c in cand]),
            d0=z, vd=z.copy(), d_lo=z.copy(), d_hi=z.copy(), heading=z.copy(),
            shape=shapes.rows_to_primitives(rows, owner), body=np.array([c.body for c in cand], dtype="<U16"))

    def _static(self, surface: Callable[[np.ndarray], np.ndarray]) -> tuple[Primitives, np.ndarray]:
        """Props (standing on `surface`, a height at map (x, y)) then slabs as map-frame primitives, and the
        prop of each (-1 for slabs)."""
        rows: list[shapes.Row] = []
        place: list[tuple[float, float, float]] = []
        group: list[int] = []
        for k, (x, y, yaw, prop_rows) in enumerate(self.props):
            rows += prop_rows
            place += [(x, y, yaw)] * len(prop_rows)
            group += [k] * len(prop_rows)
        lift = surface(np.array([(x, y) for x, y, _ in place]).reshape(-1, 2))
        for x, y, yaw, hx, hy, top, refl in self.slabs:
            rows.append(shapes.box(-hx, hx, -hy, hy, 0.0, top, refl))
            place.append((x, y, yaw))
            group.append(-1)
        if not rows:
            return Primitives.empty(), np.zeros(0, np.int64)
        lift = np.concatenate([lift, np.zeros(len(self.slabs))])
        local = shapes.rows_to_primitives(rows, np.full(len(rows), -1))
        px, py, pyaw = np.array(place).T
        c, s = np.cos(pyaw), np.sin(pyaw)
        center = np.stack([px + c * local.center[:, 0] - s * local.center[:, 1],
                           py + s * local.center[:, 0] + c * local.center[:, 1], local.center[:, 2] + lift], 1)
        placed = local.placed(center, local.yaw + pyaw)
        return placed, np.array(group, np.int64)


HISTORY_FREE = 6.0  # seconds of history for which a scene is the same whatever history is asked for


def reach(base: float, history: float, speed: float, unit: float = 50.0) -> float:
    """Metres of world to lay out behind the ego: `base`, plus `speed` metres a second of history beyond
    HISTORY_FREE, rounded up to whole `unit`s (segments), so shorter histories see the very same scene."""
    return unit * float(np.ceil((base + speed * max(0.0, history - HISTORY_FREE)) / unit))


SCENE_STREAM = 21  # the generated kinds draw from generators seeded (seed, scene id, SCENE_STREAM, key...)


def scene_rngs(seed: int, scene_id: int) -> Callable[..., np.random.Generator]:
    """rngs(*key): a generator of its own for each key (non-negative integers) of one scene."""
    return lambda *key: np.random.default_rng([seed, scene_id, SCENE_STREAM, *key])


def segment_key(k: int) -> int:
    """A non-negative generator key of a (possibly negative) segment index."""
    return k + 1_000_000


def draw_density(rng: np.random.Generator, density: tuple[float, float], empty: float, scale: float) -> float:
    """A scene's road-user multiplier: 0 with probability `empty`, else log-uniform in `density` x scale."""
    u, v = rng.random(), rng.random()
    if u < empty:
        return 0.0
    lo, hi = np.log(density[0]), np.log(density[1])
    return float(np.exp(lo + v * (hi - lo))) * scale


def check_shares(shares: dict[str, float], names: tuple[str, ...], what: str) -> None:
    """Refuse a share table with an unknown name (with the close match), a negative share or no positive one."""
    for k, v in shares.items():
        if k not in names:
            raise ValueError(f"{what}: unknown name {k!r}{suggest(k, names)}; known: {', '.join(names)}")
        if not v >= 0:
            raise ValueError(f"{what}: the share of {k!r} must be >= 0, got {v}")
    if not sum(shares.values()) > 0:
        raise ValueError(f"{what}: at least one share must be > 0")


pick = shapes.draw
"""A name drawn by its share."""
