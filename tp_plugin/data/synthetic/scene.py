"""A scene of the synthetic world: the ego's trajectory, road users on their own paths, static solids
and the ground, all in one world frame; what the dataset renders at any time t.

Time t = 0 is the keyframe, where the world frame is the ego frame (the ego at the origin, heading
along +x); past scans have t < 0. Every road user follows a path of the scene's PathTable: its
station is s(t) = s0 + travelled(v0, accel, v_max, t) (a speed profile: constant, braking to a stop,
starting from standstill, or standing), its lateral offset d(t) = clip(d0 + vd t, d_lo, d_hi), and
its yaw is the path's tangent plus `heading` (0 for every road user of the generated kinds; the v1
corridor's oncoming traffic drives its road backwards with heading pi). Boxes stand on the surface
under their centre: the ground (flat, or sloped beyond a hinge line) plus a raised slab (a sidewalk).

Scene kinds (`tp_plugin.data.synthetic.scenes`, registry SCENES) build Scenes; this module knows
none of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from ..transforms import pose_from_xy_yaw
from ..types import Boxes
from .paths import Path, PathTable
from .primitives import Primitives
from .road import SpeedProfile, speed_at, travelled

if TYPE_CHECKING:
    from .ground import Ground


def slab_top(slabs: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Per point (N, 2): the top of the highest slab (S, 6: x, y, yaw, hx, hy, top) it lies on, else 0."""
    if not len(slabs) or not len(xy):
        return np.zeros(len(xy))
    sx, sy, yaw, hx, hy, top = (slabs[:, k][None, :] for k in range(6))
    rx, ry = xy[:, 0:1] - sx, xy[:, 1:2] - sy
    c, s = np.cos(yaw), np.sin(yaw)
    inside = (np.abs(c * rx + s * ry) <= hx) & (np.abs(-s * rx + c * ry) <= hy)
    return np.where(inside, top, 0.0).max(axis=1, initial=0.0)


@dataclass
class Agents:
    """Road users: class, size, body template and motion along their paths (see the module docstring)."""

    track_id: np.ndarray  # (A,) int64, unique in the scene
    label: np.ndarray  # (A,) int64 class id
    size: np.ndarray  # (A, 3) length, width, height
    path: np.ndarray  # (A,) int64 row of the scene's PathTable
    s0: np.ndarray  # station at t = 0
    v0: np.ndarray  # speed at t = 0 (m/s; negative only with accel 0: driving the path backwards)
    accel: np.ndarray  # m/s^2; the speed stays in [0, v_max] when non-zero
    v_max: np.ndarray
    d0: np.ndarray  # lateral offset from the path at t = 0 (left > 0)
    vd: np.ndarray  # lateral speed
    d_lo: np.ndarray
    d_hi: np.ndarray
    heading: np.ndarray  # yaw relative to the path tangent
    shape: Primitives  # in each agent's object frame; instance = row in these arrays
    body: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype="<U16"))  # (A,) template name

    def __len__(self) -> int:
        return len(self.track_id)

    @classmethod
    def empty(cls) -> Agents:
        z = np.zeros(0)
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64),
                   z, z, z, z, z, z, z, z, z, Primitives.empty(), np.zeros(0, dtype="<U16"))

    def station(self, t: float) -> np.ndarray:
        return self.s0 + travelled(self.v0, self.accel, self.v_max, t)

    def speed(self, t: float) -> np.ndarray:
        """Speed along the path at t (signed; lateral motion not included)."""
        return speed_at(self.v0, self.accel, self.v_max, t)


@dataclass(frozen=True)
class EgoTrack:
    """The ego's drive: its path (its origin on the path, heading along it) and speed profile."""

    path: Path
    speed: SpeedProfile

    def pose(self, t: float) -> np.ndarray:
        """4x4 world <- ego at time t (ego origin on the ground, z = 0)."""
        xy, theta = self.path.to_world(self.speed.distance(t), 0.0)
        return pose_from_xy_yaw(float(xy[0]), float(xy[1]), float(theta))


@dataclass
class Scene:
    """One scene of a kind; see the module docstring. `static` is in the world frame with instance -1."""

    scene_id: int
    kind: str  # the scene kind that built it (a SCENES name)
    environment: str  # a finer label of the kind ("urban", "x-junction", "angled lot", ...)
    paths: PathTable
    ego: EgoTrack
    agents: Agents
    static: Primitives
    ground: Ground | None = None  # None: the v1 world's infinite flat plane
    slabs: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))  # (S, 6) x, y, yaw, hx, hy, top
    static_group: np.ndarray | None = None  # (len(static),) the prop each static solid belongs to, -1 none
    walkable: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))  # (W, 4, 2) convex quads where
    # people may walk (sidewalks, crossings, plazas, lots, shoulders), corners counter-clockwise
    roads: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))  # (R, 4, 2) road surface quads
    prop_names: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype="<U16"))  # (G,) what prop g is

    def without_road_users(self) -> Scene:
        """The same static world, ground and ego drive with every road user removed."""
        return replace(self, agents=Agents.empty())

    def ego_pose(self, t: float) -> np.ndarray:
        """4x4 world <- ego at time t (ego origin on the ground, z = 0)."""
        return self.ego.pose(t)

    def agent_states(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) of each agent's box centre and its yaw at time t."""
        a = self.agents
        d = np.clip(a.d0 + a.vd * t, a.d_lo, a.d_hi)
        xy, theta = self.paths.pose(a.path, a.station(t), d)
        return xy, theta + a.heading

    def surface_height(self, xy: np.ndarray) -> np.ndarray:
        """Height of what stands at world (x, y): the ground plus the top of a slab there, (N,)."""
        z = slab_top(self.slabs, xy)
        if self.ground is not None:
            z = z + self.ground.height(xy[:, 0], xy[:, 1])
        return z

    def world_primitives(self, t: float) -> Primitives:
        """Static solids then every road user's solids, in the world frame at time t."""
        xy, yaw = self.agent_states(t)
        shape = self.agents.shape
        owner = shape.instance
        c, s = np.cos(yaw[owner]), np.sin(yaw[owner])
        local = shape.center
        z = local[:, 2]
        if self.ground is not None or len(self.slabs):
            z = z + self.surface_height(xy)[owner]
        center = np.stack([xy[owner, 0] + c * local[:, 0] - s * local[:, 1],
                           xy[owner, 1] + s * local[:, 0] + c * local[:, 1], z], axis=1)
        moved = shape.placed(center, shape.yaw + yaw[owner], owner)
        return Primitives.concat([self.static, moved])

    def _ego_frame(self, t: float) -> tuple[float, np.ndarray]:
        """(yaw, shift) that move world coordinates into the ego frame at t."""
        pose = self.ego_pose(t)
        yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
        c, s = np.cos(-yaw), np.sin(-yaw)
        shift = -np.array([c * pose[0, 3] - s * pose[1, 3], s * pose[0, 3] + c * pose[1, 3], 0.0])
        return -yaw, shift

    def ego_primitives(self, t: float) -> Primitives:
        """world_primitives(t) expressed in the ego frame at t."""
        yaw, shift = self._ego_frame(t)
        return self.world_primitives(t).transformed(yaw, shift)

    def ego_ground(self, t: float) -> Ground | None:
        """The ground in the ego frame at t (None: the flat plane z = 0 of the v1 world)."""
        if self.ground is None:
            return None
        yaw, shift = self._ego_frame(t)
        return self.ground.transformed(yaw, shift)

    def ego_boxes(self, t: float) -> Boxes:
        """Every road user's box in the ego frame at t (track ids set, nothing ignored yet)."""
        xy, yaw = self.agent_states(t)
        pose = self.ego_pose(t)
        ego_yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
        rel = xy - pose[:2, 3]
        c, s = np.cos(ego_yaw), np.sin(ego_yaw)
        a = self.agents
        z = a.size[:, 2] / 2
        if self.ground is not None or len(self.slabs):
            z = z + self.surface_height(xy)
        center = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], z], 1)
        rel_yaw = np.angle(np.exp(1j * (yaw - ego_yaw)))
        return Boxes(center, a.size, rel_yaw, a.label, track_id=a.track_id)
