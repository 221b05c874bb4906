"""Solid primitives the LiDAR sees, and their ray intersections, vectorized over (ray, primitive) pairs.

Three kinds, all with a yaw about +z: oriented boxes, vertical cylinders and ellipsoids. A table
holds any mix of them in one frame; `half` means box half sizes, (r, r, half height) for a
cylinder, or the three radii of an ellipsoid.

A solid may also be a *medium* the beam enters (`mean_free_path` > 0, metres): foliage, whose returns
come from anywhere inside the crown or hedge and through which some beams pass, and the inside of a
building seen through its windows (`windows`: a grid on the box's vertical faces, as (period along
the face, window width, floor period, window height), all > 0; zeros: no windows). On a real
sensor these are what a box-shaped surface is not: points scattered in depth, and points behind a
facade. `media_depths` draws where each beam that enters stops (tp_plugin.data.synthetic.lidar).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BOX, CYLINDER, ELLIPSOID = 0, 1, 2


_FIELDS = ("kind", "center", "half", "yaw", "reflectivity", "instance", "mean_free_path", "windows")


@dataclass
class Primitives:
    """P primitives: kind, centre (P, 3), half extents (P, 3), yaw, reflectivity, owning instance id, and
    the medium of each (module docstring; None: every one solid)."""

    kind: np.ndarray  # (P,) int8
    center: np.ndarray  # (P, 3) float64
    half: np.ndarray  # (P, 3) float64
    yaw: np.ndarray  # (P,) float64
    reflectivity: np.ndarray  # (P,) float64 in (0, 1]
    instance: np.ndarray  # (P,) int64: track id of the road user, or -1 for static clutter
    mean_free_path: np.ndarray = field(default=None)  # type: ignore[arg-type]  # (P,) m; 0: solid
    windows: np.ndarray = field(default=None)  # type: ignore[arg-type]  # (P, 4); zeros: no windows

    def __post_init__(self) -> None:
        n = len(self.kind)
        if self.mean_free_path is None:
            self.mean_free_path = np.zeros(n)
        if self.windows is None:
            self.windows = np.zeros((n, 4))
        if self.mean_free_path.shape != (n,) or self.windows.shape != (n, 4):
            raise ValueError(f"Primitives: mean_free_path must be ({n},) and windows ({n}, 4), got "
                             f"{self.mean_free_path.shape} and {self.windows.shape}")

    def __len__(self) -> int:
        return len(self.kind)

    @property
    def is_medium(self) -> np.ndarray:
        """(P,) bool: the beam can enter this solid (foliage, or a building through its windows)."""
        return self.mean_free_path > 0

    @classmethod
    def empty(cls) -> Primitives:
        return cls(np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0),
                   np.zeros(0, np.int64))

    @classmethod
    def concat(cls, parts: list[Primitives]) -> Primitives:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))

    def take(self, index: np.ndarray) -> Primitives:
        return Primitives(*(getattr(self, f)[index] for f in _FIELDS))

    def placed(self, center: np.ndarray, yaw: np.ndarray, instance: np.ndarray | None = None) -> Primitives:
        """The same solids (sizes, materials, media) at new centres (P, 3) and yaws (P,), optionally owned by
        other instances."""
        return Primitives(self.kind, center, self.half, yaw, self.reflectivity,
                          self.instance if instance is None else np.asarray(instance, np.int64),
                          self.mean_free_path, self.windows)

    def transformed(self, rotation_yaw: float, translation: np.ndarray) -> Primitives:
        """The same solids after a rotation about z by `rotation_yaw` then a translation (x, y, z)."""
        c, s = np.cos(rotation_yaw), np.sin(rotation_yaw)
        center = self.center @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) + translation
        return self.placed(center, self.yaw + rotation_yaw)


def make(kind: int, center, half, yaw=0.0, reflectivity=0.5, instance=-1) -> Primitives:
    """Primitives from broadcastable per-primitive values."""
    center = np.atleast_2d(np.asarray(center, dtype=np.float64))
    n = len(center)
    return Primitives(
        np.full(n, kind, np.int8), center, np.broadcast_to(np.asarray(half, np.float64), (n, 3)).copy(),
        np.broadcast_to(np.asarray(yaw, np.float64), (n,)).copy(),
        np.broadcast_to(np.asarray(reflectivity, np.float64), (n,)).copy(),
        np.broadcast_to(np.asarray(instance, np.int64), (n,)).copy(),
    )


def intersect(prims: Primitives, pid: np.ndarray, origin: np.ndarray, direction: np.ndarray,
              t_min: float) -> np.ndarray:
    """Distance to the first surface hit beyond t_min for each (primitive pid[k], ray direction[k]).

    `origin` (3,) is shared by all rays; `direction` (K, 3) unit vectors. Misses give +inf. A ray that
    starts inside a solid does not see it. (The LiDAR uses the same kernels through `intersect_local`.)
    """
    return _first(*_spans(prims, pid, *_local_rays(prims, pid, origin, direction)), t_min)


def _local_rays(prims: Primitives, pid: np.ndarray, origin: np.ndarray,
                direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rays (origin (3,), direction (K, 3)) in the frame of their solid pid (K,): origins and directions (K, 3)."""
    rel = origin[None, :] - prims.center[pid]
    c, s = np.cos(prims.yaw[pid]), np.sin(prims.yaw[pid])
    o = np.stack([c * rel[:, 0] + s * rel[:, 1], c * rel[:, 1] - s * rel[:, 0], rel[:, 2]], 1)
    d = np.stack([c * direction[:, 0] + s * direction[:, 1], c * direction[:, 1] - s * direction[:, 0],
                  direction[:, 2]], 1)
    return o, d


def _spans(prims: Primitives, pid: np.ndarray, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t_near, t_far) of local rays o, d (K, 3) through their solids pid (K,), whatever their kinds."""
    t_near, t_far = np.full(len(pid), np.inf), np.full(len(pid), -np.inf)
    half = prims.half[pid]
    for kind in (BOX, CYLINDER, ELLIPSOID):
        k = np.flatnonzero(prims.kind[pid] == kind)
        if len(k):
            t_near[k], t_far[k] = span_local(kind, *o[k].T, *d[k].T, *half[k].T)
    return t_near, t_far


def intersect_local(kind: int, ox, oy, oz, dx, dy, dz, hx, hy, hz, t_min: float) -> np.ndarray:
    """Ray-solid distances with rays (o + t d) already in each solid's frame; 1-D arrays per pair."""
    fn = {BOX: _box, CYLINDER: _cylinder, ELLIPSOID: _ellipsoid}[kind]
    return fn(ox, oy, oz, dx, dy, dz, hx, hy, hz, t_min)


WINDOW_NO_RETURN = 0.5
"""Share of the beams through a window that give no return at all (mirrored away by the glass, or a dark room):
real facades show windows as holes with a few returns from the inside."""


def span_local(kind: int, ox, oy, oz, dx, dy, dz, hx, hy, hz) -> tuple[np.ndarray, np.ndarray]:
    """(t_near, t_far) of each ray through its solid (local frame as `intersect_local`); empty: near > far."""
    fn = {BOX: _box_span, CYLINDER: _cylinder_span, ELLIPSOID: _ellipsoid_span}[kind]
    return fn(ox, oy, oz, dx, dy, dz, hx, hy, hz)


def media_depths(prims: Primitives, pid: np.ndarray, t: np.ndarray, origin: np.ndarray, direction: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
    """Where beams that meet media stop: t (K,) are the entry distances on media pid (K,) of rays `direction`
    (K, 3) from `origin`; returns the distance of each return, +inf for a beam that passes through.

    A beam that enters travels an exponential depth of mean `mean_free_path`. Foliage (no windows): it
    stops there or, beyond the far side, passes through. A building: only a beam that meets a window
    enters (the rest return from the facade at t); a share WINDOW_NO_RETURN of those gives no return
    (glass mirrors it away, or the room is dark), the others stop at the latest on the far wall.
    """
    out = np.array(t, dtype=np.float64)
    live = np.flatnonzero(np.isfinite(out))
    if not len(live):
        return out
    p = pid[live]
    o_l, d_l = _local_rays(prims, p, origin, direction[live])
    t_far = _spans(prims, p, o_l, d_l)[1]
    half = prims.half[p]
    t_in = out[live]
    win = prims.windows[p]
    glazed = win[:, 0] > 0
    enters = ~glazed
    if glazed.any():
        g = np.flatnonzero(glazed)
        enters[g] = _through_window(o_l[g] + t_in[g, None] * d_l[g], half[g], win[g])
    e = np.flatnonzero(enters)
    stop = t_in[e] + rng.exponential(prims.mean_free_path[p[e]])
    far = t_far[e]
    lost = rng.random(len(e)) < WINDOW_NO_RETURN  # drawn for every entering beam; only glazed ones use it
    inside = np.where(glazed[e], ~lost, stop <= far)
    out[live[e]] = np.where(inside, np.where(glazed[e], np.minimum(stop, far - 1e-3), stop), np.inf)
    return out


def _through_window(point: np.ndarray, half: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """Whether entry points (K, 3) on boxes (local frame, half sizes (K, 3)) lie in a window of their grid."""
    q = np.abs(point / half)
    on_x = (q[:, 0] >= q[:, 1]) & (q[:, 0] >= q[:, 2])  # the faces across x, else the faces across y
    side = (q[:, 2] < np.maximum(q[:, 0], q[:, 1]))  # not the roof
    along = np.where(on_x, point[:, 1] + half[:, 1], point[:, 0] + half[:, 0])
    height = point[:, 2] + half[:, 2]
    period, width, floor, tall = windows.T
    sill = (floor - tall) / 2
    in_column = np.mod(along, period) < width
    in_row = (np.mod(height, floor) >= sill) & (np.mod(height, floor) < sill + tall) & (height > 0.5)
    return side & in_column & in_row


def _first(t_near: np.ndarray, t_far: np.ndarray, t_min: float) -> np.ndarray:
    """Entry distance where the segment [t_near, t_far] is non-empty and starts beyond t_min."""
    return np.where((t_near <= t_far) & (t_near > t_min), t_near, np.inf)


def _box(ox, oy, oz, dx, dy, dz, hx, hy, hz, t_min):
    return _first(*_box_span(ox, oy, oz, dx, dy, dz, hx, hy, hz), t_min)


def _box_span(ox, oy, oz, dx, dy, dz, hx, hy, hz):
    t_near = np.full(len(ox), -np.inf)
    t_far = np.full(len(ox), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for o, d, h in ((ox, dx, hx), (oy, dy, hy), (oz, dz, hz)):
            inv = 1.0 / d  # +-inf for rays parallel to the slab; fmin/fmax skip the 0 * inf NaNs
            t1 = (-h - o) * inv
            t2 = (h - o) * inv
            np.fmax(t_near, np.fmin(t1, t2), out=t_near)
            np.fmin(t_far, np.fmax(t1, t2), out=t_far)
    return t_near, t_far


def _cylinder(ox, oy, oz, dx, dy, dz, hx, hy, hz, t_min):
    return _first(*_cylinder_span(ox, oy, oz, dx, dy, dz, hx, hy, hz), t_min)


def _cylinder_span(ox, oy, oz, dx, dy, dz, hx, hy, hz):
    r = hx
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.sqrt(np.maximum(disc, 0.0))
        # Slab of the infinite cylinder along the ray, then of the z extent: their overlap is the solid.
        t1 = np.where((disc >= 0) & (a > 1e-18), (-b - root) / a, np.where(c <= 0, -np.inf, np.inf))
        t2 = np.where((disc >= 0) & (a > 1e-18), (-b + root) / a, np.where(c <= 0, np.inf, -np.inf))
        dzs = np.where(np.abs(dz) < 1e-12, 1e-12, dz)
        z1 = (-hz - oz) / dzs
        z2 = (hz - oz) / dzs
    t_near = np.maximum(t1, np.minimum(z1, z2))
    t_far = np.minimum(t2, np.maximum(z1, z2))
    return t_near, t_far


def _ellipsoid(ox, oy, oz, dx, dy, dz, hx, hy, hz, t_min):
    return _first(*_ellipsoid_span(ox, oy, oz, dx, dy, dz, hx, hy, hz), t_min)


def _ellipsoid_span(ox, oy, oz, dx, dy, dz, hx, hy, hz):
    ox, oy, oz = ox / hx, oy / hy, oz / hz
    dx, dy, dz = dx / hx, dy / hy, dz / hz
    a = dx * dx + dy * dy + dz * dz
    b = ox * dx + oy * dy + oz * dz
    c = ox * ox + oy * oy + oz * oz - 1.0
    disc = b * b - a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    t_near = np.where(disc >= 0, (-b - root) / a, np.inf)
    t_far = np.where(disc >= 0, (-b + root) / a, -np.inf)
    return t_near, t_far


def surface_normals(prims: Primitives, pid: np.ndarray, px, py, pz) -> tuple[np.ndarray, ...]:
    """Outward unit normals (nx, ny, nz) at hit points (px, py, pz) on primitives pid."""
    yaw = prims.yaw[pid]
    c, s = np.cos(yaw), np.sin(yaw)
    rx = px - prims.center[:, 0][pid]
    ry = py - prims.center[:, 1][pid]
    lz = pz - prims.center[:, 2][pid]
    lx = c * rx + s * ry
    ly = c * ry - s * rx
    hx, hy, hz = prims.half[:, 0][pid], prims.half[:, 1][pid], prims.half[:, 2][pid]
    kind = prims.kind[pid]
    # Boxes: the face whose normalized coordinate is largest.
    qx, qy, qz = lx / hx, ly / hy, lz / hz
    ax, ay, az = np.abs(qx), np.abs(qy), np.abs(qz)
    on_x = (ax >= ay) & (ax >= az)
    on_y = ~on_x & (ay >= az)
    on_z = ~on_x & ~on_y
    nx, ny, nz = np.sign(qx) * on_x, np.sign(qy) * on_y, np.sign(qz) * on_z
    cyl = kind == CYLINDER
    if cyl.any():  # the cap where the hit is on it, otherwise radial
        cap = az >= 1 - 1e-6
        nx = np.where(cyl, np.where(cap, 0.0, lx), nx)
        ny = np.where(cyl, np.where(cap, 0.0, ly), ny)
        nz = np.where(cyl, np.where(cap, np.sign(lz), 0.0), nz)
    ell = kind == ELLIPSOID
    if ell.any():  # gradient of the implicit surface
        nx = np.where(ell, qx / hx, nx)
        ny = np.where(ell, qy / hy, ny)
        nz = np.where(ell, qz / hz, nz)
    norm = np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
    nx, ny, nz = nx / norm, ny / norm, nz / norm
    return c * nx - s * ny, s * nx + c * ny, nz
