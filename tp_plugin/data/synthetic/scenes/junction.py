"""The `junction` kind: a main street crossed by another (an X) or met by one (a T), perpendicular or
skewed, sometimes a second T further along: a small road network with cross traffic.

A signal phase per junction gives one road the green: its traffic drives through or turns (right
turns from the outer lane, left turns from the inner one, on arcs from lane to lane: headings are the
tangents of those paths), while the other road's approaches queue at their stop lines and people
walk the crossings beside the moving traffic. The ego is on the main street: waiting at the stop line
or in the queue, approaching and braking, driving through, or turning into the cross street.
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

EGO_MODES = ("wait", "approach", "through", "turn")
REACH = 300.0  # metres of street on each side of the junction (whole segments)
STOP_GAP = 1.0  # metres between a crossing's far edge and the stop line
TURN_IN = 120.0  # metres of a turning path before its arc: station TURN_IN is where the arc starts


class JunctionConfig(PopulatedConfig):
    """Options of the `junction` kind."""

    x_share: float = Field(0.5, ge=0.0, le=1.0, description="share of X junctions (else T)")
    skewed: float = Field(0.35, ge=0.0, le=1.0, description="share of junctions whose angle is 65-115 deg, "
                          "not 90")
    second: float = Field(0.4, ge=0.0, le=1.0, description="share of scenes with a second T junction along "
                          "the main street")
    ego: dict[str, float] = Field(
        default_factory=lambda: {"wait": 0.3, "approach": 0.2, "through": 0.3, "turn": 0.2},
        description="what the ego does: wait (at the line or in the queue), approach (braking), through, turn")
    urban: float = Field(0.7, ge=0.0, le=1.0, description="share of junctions lined with buildings (else yards)")

    @model_validator(mode="after")
    def _check_shares(self) -> JunctionConfig:
        check_shares(self.ego, EGO_MODES, "ego")
        return self


class _Junction:
    """One junction on the main street at station `at`, the cross street leaving at angle `alpha`."""

    def __init__(self, world: World, main: streets.Street, main_lanes: dict, at: float, alpha: float, tee: bool,
                 xs: streets.CrossSection, frontage: str, back: float) -> None:
        self.world, self.main, self.main_lanes, self.at, self.alpha, self.tee = world, main, main_lanes, at, alpha, tee
        x0, y0, h0 = main.pose(at, 0.0)
        self.heading = h0 + alpha
        lo = 0.0 if tee else -(REACH + back)
        path = Road.from_curvature("straight", min(lo, 0.0) - 5.0, REACH + 5.0, np.zeros_like).transformed(
            self.heading, (x0, y0))
        self.cross = streets.Street(path, xs, lo, REACH, (0,), (frontage, frontage))
        sin = max(abs(np.sin(alpha)), 0.2)
        # Half the extent of each street across the other, along the other's stations.
        self.a_main = (max(xs.sidewalk_span(-1)[1], xs.sidewalk_span(1)[1])) / sin + \
            abs(np.cos(alpha)) / sin * max(main.xs.curb_d(-1), main.xs.curb_d(1)) + 0.5
        self.a_cross = max(main.xs.sidewalk_span(-1)[1], main.xs.sidewalk_span(1)[1]) / sin + \
            abs(np.cos(alpha)) / sin * max(xs.curb_d(-1), xs.curb_d(1)) + 0.5
        main.cuts.append((at - self.a_main, at + self.a_main))
        self.cross.cuts.append((-self.a_cross, self.a_cross))

    def lay(self) -> dict:
        streets.lay(self.world, self.cross)
        self.cross_lanes = streets.lane_paths(self.world, self.cross)
        cross_arms = (1,) if self.tee else (-1, 1)
        for st, a, arms in ((self.main, self.a_main, (-1, 1)), (self.cross, self.a_cross, cross_arms)):
            for arm in arms:
                self._crossing(st, (self.at if st is self.main else 0.0) + arm * (a + 1.6))
        self.corners()
        return self.cross_lanes

    def corners(self) -> None:
        """Walkable corners where the sidewalks of the two streets meet (at grade: curb ramps)."""
        cx, cy, h_main = self.main.pose(self.at, 0.0)
        h_cross = self.cross.pose(0.0, 0.0)[2]
        n_main = np.array([-np.sin(h_main), np.cos(h_main)])  # left normals
        n_cross = np.array([-np.sin(h_cross), np.cos(h_cross)])
        m = np.stack([n_main, n_cross])  # (d_main, d_cross) = m @ (p - centre)
        for side_m in (-1, 1):
            for side_c in (-1, 1):
                # A T's arm leaves to one side of the main street: only the corners on that side.
                if self.tee and side_m * np.sign(np.sin(self.alpha)) < 0:
                    continue
                e_m, o_m = self.main.xs.sidewalk_span(side_m)
                e_c, o_c = self.cross.xs.sidewalk_span(side_c)
                spans = ((e_m, e_c), (o_m + 3.0, e_c), (o_m + 3.0, o_c + 3.0), (e_m, o_c + 3.0))
                offsets = [(side_m * dm, side_c * dc) for dm, dc in spans]
                pts = np.array([np.linalg.solve(m, np.array(d)) for d in offsets]) + np.array([cx, cy])
                (ux, uy), (vx, vy) = pts[1] - pts[0], pts[2] - pts[0]
                area = ux * vy - uy * vx
                self.world.walkable(pts if area > 0 else pts[::-1])

    def _crossing(self, st: streets.Street, s: float) -> None:
        right, left = st.xs.curb_d(-1), st.xs.curb_d(1)
        x, y, th = st.pose(s, (left - right) / 2)
        self.world.patch(x, y, th, 1.5, (left + right) / 2, 0.6)
        self.world.zone(x, y, th, 1.5, (left + right) / 2 + 0.5, KEEP)
        r_out, l_out = st.xs.sidewalk_span(-1)[1], st.xs.sidewalk_span(1)[1]
        x, y, th = st.pose(s, (l_out - r_out) / 2)
        self.world.walkable(rect_quad(x, y, th, 1.6, (l_out + r_out) / 2))

    def stop(self, st: streets.Street) -> float:
        """Distance from the junction centre (along `st`) of its stop lines."""
        return (self.a_main if st is self.main else self.a_cross) + 3.2 + STOP_GAP

    def approaches(self, green_main: bool):
        """(street, lane path, station of the stop line on that path, direction sign, green) per approach lane."""
        out = []
        for st, lanes, centre, arms in ((self.main, self.main_lanes, self.at, (-1, 1)),
                                        (self.cross, self.cross_lanes, 0.0, (1,) if self.tee else (-1, 1))):
            green = green_main == (st is self.main)
            for (side, i), path in lanes.items():
                for arm in arms:
                    # Lanes on side -1 run with the street's stations: they approach from the arm s < centre.
                    if (side < 0) != (arm < 0):
                        continue
                    s_stop = centre + arm * self.stop(st)
                    out.append((st, side, i, path, streets.lane_station(st, side, s_stop), green))
        return out

    def exits(self, st_in: streets.Street) -> list[tuple[streets.Street, int]]:
        """(street, side) of the lanes a vehicle coming along st_in may turn into."""
        other = self.cross if st_in is self.main else self.main
        sides = [-1] if (other is self.cross and self.tee) else [-1, 1]  # a T's arm: only its lanes leaving
        return [(other, side) for side in sides if other.xs.lanes[0 if side < 0 else 1] > 0]

    def turn(self, st_in: streets.Street, side_in: int, st_out: streets.Street, side_out: int,
             rng: np.random.Generator, before: float) -> tuple[Path, int, bool]:
        """A turning path from st_in's lanes on side_in into st_out's on side_out: along the in-lane, an arc,
        then along the out-lane. Right turns go from the outer lane to the outer one (radius 6-10 m), left
        turns from the inner lane to the inner one (10-16 m). Returns (path, in-lane, right turn)."""
        h_in = st_in.path.point(0.0)[2] + (np.pi if side_in > 0 else 0.0)
        h_out = st_out.path.point(0.0)[2] + (np.pi if side_out > 0 else 0.0)
        delta = float(np.angle(np.exp(1j * (h_out - h_in))))
        right = delta < 0
        n_in, n_out = st_in.xs.lanes[0 if side_in < 0 else 1], st_out.xs.lanes[0 if side_out < 0 else 1]
        i_in, i_out = (n_in - 1, n_out - 1) if right else (0, 0)
        radius = float(rng.uniform(6.0, 10.0)) if right else float(rng.uniform(10.0, 16.0))
        ax, ay, _ = st_in.path.point(0.0, st_in.xs.lane_d(side_in, i_in))
        bx, by, _ = st_out.path.point(0.0, st_out.xs.lane_d(side_out, i_out))
        ua, ub = np.array([np.cos(h_in), np.sin(h_in)]), np.array([np.cos(h_out), np.sin(h_out)])
        t, _ = np.linalg.solve(np.array([[ua[0], -ub[0]], [ua[1], -ub[1]]]), np.array([bx - ax, by - ay]))
        corner = np.array([ax, ay]) + t * ua  # where the two lane lines meet
        tangent = radius * np.tan(abs(delta) / 2)
        start = corner - (tangent + TURN_IN) * ua
        path = Path.from_pieces(start, h_in, [(TURN_IN, 0.0), (radius * abs(delta), np.sign(delta) / radius),
                                              (REACH, 0.0)], before=before)
        return path, i_in, right


class JunctionScenes:
    def __init__(self, cfg: JunctionConfig) -> None:
        self.cfg = cfg

    def generate(self, seed: int, scene_id: int, history: float, density: float, clutter: float) -> Scene:
        cfg, rngs = self.cfg, scene_rngs(seed, scene_id)
        rng = rngs(1)
        main_xs = streets.draw_cross_section(rng, pick(rng, {"multi": 0.35, "two_lane": 0.5, "narrow": 0.15}))
        frontage = "facades" if rng.random() < cfg.urban else "yards"
        dens = draw_density(rng, cfg.density, cfg.empty, density)
        back = reach(100.0, history, 15.0)
        main_road = Road.from_curvature("straight", -(REACH + back + 5.0), REACH + 5.0, np.zeros_like)
        main = streets.Street(main_road, main_xs, -(REACH + back), REACH, (0,), (frontage, frontage))
        world = World()
        junctions = []
        n_j = 2 if rng.random() < cfg.second else 1
        for j in range(n_j):
            tee = j > 0 or rng.random() >= cfg.x_share
            alpha = np.pi / 2 if rng.random() >= cfg.skewed else float(rng.uniform(np.deg2rad(65), np.deg2rad(115)))
            if tee and rng.random() < 0.5:
                alpha = -alpha  # the T's arm to the right
            at = 0.0 if j == 0 else float(rng.choice([-1.0, 1.0]) * rng.uniform(90.0, 160.0))
            xs = streets.draw_cross_section(rng, pick(rng, {"two_lane": 0.5, "narrow": 0.25, "one_way": 0.25}))
            if xs.lanes[1] == 0 and rng.random() < 0.5:  # a one-way cross street may run either way
                xs = streets.CrossSection((xs.lanes[0], 0), xs.lane_width, xs.bike, xs.parking, xs.sidewalk, xs.curb,
                                          xs.setback, xs.median)
            junctions.append(_Junction(world, main, {}, at, alpha, tee, xs, frontage, back))
        streets.lay(world, main)
        main_lanes = streets.lane_paths(world, main)
        for jn in junctions:
            jn.main_lanes = main_lanes
            jn.lay()
        green_main = [rng.random() < 0.5 for _ in junctions]
        mode = pick(rng, cfg.ego)
        jn0 = junctions[0]
        lane = int(rng.integers(0, main_xs.lanes[0]))
        ego_path, speed = self._ego(world, rng, mode, jn0, main_lanes, lane, history)
        if mode in ("wait", "approach"):
            green_main[0] = False
        elif mode in ("through", "turn"):
            green_main[0] = True
        # Road users near the junctions first (queues, turns, crossings), then the rest of the streets.
        for j, jn in enumerate(junctions):
            self._junction_traffic(world, rngs(3, j), jn, green_main[j], dens, history)
        lane_speed = {key: (float(rng.uniform(6.0, 14.0)), float(rng.uniform(-0.8, 0.8))) for key in main_lanes}
        every = [(main, main_lanes, 0)] + [(jn.cross, jn.cross_lanes, 1 + j) for j, jn in enumerate(junctions)]
        for st, lanes, key in every:
            for k, lo, hi in streets.segments(st):
                seg = rngs(2, key, segment_key(k))
                roadside.furnish(world, st, lo, hi, seg, clutter, min(dens, 1.6))
                for side in (-1, 1):
                    streets.parked(world, st, side, lo, hi, seg, 0.5 * min(dens, 1.6), 0.05 * min(dens, 2.0))
                streets.cyclists(world, st, lanes, lo, hi, seg, 0.05 * dens)
                streets.people(world, st, lo, hi, seg, 0.1 * dens, history)
                if st is main:  # free-flowing traffic away from the junctions
                    for (side, i), path in lanes.items():
                        if any(abs(lo - jn.at) < 60 or abs(hi - jn.at) < 60 for jn in junctions):
                            continue
                        a, b = (lo, hi) if side < 0 else (-hi, -lo)
                        streets.traffic(world, path, a, b, seg, 0.3 * dens, lane_speed[(side, i)], shapes.TRAFFIC)
        kinds = "+".join(("T" if jn.tee else "X") + ("" if abs(abs(jn.alpha) - np.pi / 2) < 1e-9 else "~")
                         for jn in junctions)
        return world.finish(scene_id, "junction", f"{kinds} ego {mode}", ego_path, speed)

    @staticmethod
    def _ego(world: World, rng: np.random.Generator, mode: str, jn: _Junction, lanes: dict, lane: int,
             history: float = 0.0) -> tuple[int, SpeedProfile]:
        stop = jn.stop(jn.main)
        if mode == "wait":
            queue = float(rng.choice([0.0, 0.0, 1.0, 2.0])) * 6.5
            path = world.add_path(jn.main.path.offset(jn.main.xs.lane_d(-1, lane)))
            offset = -(stop + 2.6 + queue)
            profile = SpeedProfile(0.0, 0.0) if rng.random() < 0.7 else SpeedProfile(0.0, float(rng.uniform(0.5, 1.5)))
            return world.shifted_path(path, offset), profile
        if mode == "approach":
            v0 = float(rng.uniform(3.0, 12.0))
            path = world.add_path(jn.main.path.offset(jn.main.xs.lane_d(-1, lane)))
            dist = float(rng.uniform(10.0, 60.0))
            accel = -min(0.5 * v0 * v0 / dist, 3.0) * float(rng.uniform(0.6, 1.0))
            return world.shifted_path(path, -(stop + dist)), SpeedProfile(v0, accel, v_max=16.0)
        if mode == "through":
            path = world.add_path(jn.main.path.offset(jn.main.xs.lane_d(-1, lane)))
            return world.shifted_path(path, float(rng.uniform(-60.0, 40.0))), SpeedProfile(
                float(rng.uniform(4.0, 13.0)), float(rng.uniform(-1.0, 1.0)), v_max=16.0)
        # Turning into the cross street, from the lane the turn needs.
        exits = jn.exits(jn.main)
        if not exits:
            return JunctionScenes._ego(world, rng, "through", jn, lanes, lane)
        st_out, side_out = exits[int(rng.integers(0, len(exits)))]
        turn, _, right = jn.turn(jn.main, -1, st_out, side_out, rng, 30.0 + 10.0 * history)
        radius_reach = 12.0 if right else 20.0
        s0 = TURN_IN + float(rng.uniform(-15.0, radius_reach))
        return world.shifted_path(world.add_path(turn), s0), SpeedProfile(
            float(rng.uniform(2.5, 7.0)), float(rng.uniform(-0.5, 1.0)), v_max=12.0)

    @staticmethod
    def _junction_traffic(world: World, rng: np.random.Generator, jn: _Junction, green_main: bool, dens: float,
                          history: float) -> None:
        for st, side, i, path, s_stop, green in jn.approaches(green_main):
            if not green:
                rate = min(0.9, 0.5 + 0.3 * dens) if dens > 0 else 0.0
                streets.queue(world, path, s_stop, s_stop - 120.0, rng, rate, shapes.TRAFFIC)
                continue
            v = float(rng.uniform(5.0, 12.0))
            for st_out, side_out in jn.exits(st):
                turn, i_in, _ = jn.turn(st, side, st_out, side_out, rng, 30.0 + 10.0 * history)
                if i_in != i:
                    continue
                turn_id = world.add_path(turn)
                for _ in range(rng.poisson(0.8 * dens)):
                    body = shapes.draw_body(rng, shapes.TRAFFIC)
                    world.road_user(body, turn_id, TURN_IN + float(rng.uniform(-35.0, 25.0)),
                                    float(rng.uniform(3.0, 7.0)), rng, accel=float(rng.uniform(-0.5, 0.8)), v_max=12.0)
            through = st is jn.main or not jn.tee  # a T's arm ends at the main street: no traffic past its line
            streets.traffic(world, path, s_stop - 110.0, s_stop + (110.0 if through else 0.0), rng, 0.35 * dens,
                            (v, 0.0), shapes.TRAFFIC)
        # People on the crossings beside the moving traffic, others waiting at the curbs.
        for st, arms in ((jn.cross, (1,) if jn.tee else (-1, 1)), (jn.main, (-1, 1))):
            walking = (st is jn.cross) == green_main
            centre = 0.0 if st is jn.cross else jn.at
            for arm in arms:
                s = centre + arm * ((jn.a_cross if st is jn.cross else jn.a_main) + 1.6)
                right, left = st.xs.curb_d(-1), st.xs.curb_d(1)
                for _ in range(rng.poisson(2.0 * min(dens, 2.5))):
                    forward = rng.random() < 0.5
                    d_start, d_end = (-right - 0.9, left + 0.9) if forward else (left + 0.9, -right - 0.9)
                    d0 = d_start + float(rng.uniform(0.0, 1.0)) * (d_end - d_start) if walking else d_start
                    x, y, th = st.pose(s + float(rng.uniform(-1.0, 1.0)), d0)
                    heading = th + (np.pi / 2 if forward else -np.pi / 2)
                    p = Path.straight((x, y), heading, abs(d_end - d0) + 0.1, before=abs(d0 - d_start))
                    body = "child" if rng.random() < 0.08 else "pedestrian"
                    world.road_user(body, world.add_path(p), 0.0, float(rng.uniform(0.9, 1.6)) if walking else 0.0, rng)


@SCENES.register("junction", config=JunctionConfig, summary="T and X intersections: cross traffic, turning vehicles, "
                 "queues, crossings; ego stopped, through or turning")
def build_junction(cfg: JunctionConfig) -> JunctionScenes:
    """Scenes of the junction kind."""
    return JunctionScenes(cfg)
