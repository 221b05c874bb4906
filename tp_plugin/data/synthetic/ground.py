"""The ground surface of a scene: a plane that bends at a hinge line into a grade, with material patches.

Near the origin the ground is the plane z = `base`. Beyond the hinge line (the points p with
(p - hinge) . direction > 0) it rises (grade > 0) or falls (grade < 0) along `direction`:

    height(x, y) = base + grade * max(0, (p - hinge) . direction)

so the surface is continuous and piecewise planar: two planes, each valid on its side of the line.
Its reflectivity in the sensor's near infrared is `reflectivity` (asphalt) except inside material
patches: oriented rectangles (centre, half sizes, yaw) with their own reflectivity (concrete, grass,
markings), later patches painted over earlier ones. Raised sidewalks and curbs are not part of the
ground: they are thin boxes among the scene's primitives.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ASPHALT, CONCRETE, GRASS = 0.14, 0.3, 0.45  # near-infrared reflectivity; asphalt fitted on the Ouster drive
MAX_GRADE = 0.15


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class Ground:
    """A hinged ground plane with material patches, in one frame (see the module docstring)."""

    base: float = 0.0  # height of the flat part, metres
    hinge: tuple[float, float] = (0.0, 0.0)  # a point on the hinge line
    direction: tuple[float, float] = (1.0, 0.0)  # unit vector across the line, into the graded side
    grade: float = 0.0  # rise per metre beyond the line (|grade| <= MAX_GRADE)
    reflectivity: float = ASPHALT
    patch_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (P, 2)
    patch_half: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (P, 2) half length, width
    patch_yaw: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (P,)
    patch_reflectivity: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (P,)

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, np.float64)
        if d.shape != (2,) or not np.isfinite(d).all() or abs(np.hypot(*d) - 1.0) > 1e-6:
            raise ValueError(f"Ground.direction must be a unit 2-vector, got {self.direction}")
        if not abs(self.grade) <= MAX_GRADE:
            raise ValueError(f"Ground.grade must lie within +-{MAX_GRADE} (a road grade), got {self.grade}")
        if not 0.0 < self.reflectivity <= 1.0:
            raise ValueError(f"Ground.reflectivity must lie in (0, 1], got {self.reflectivity}")
        n = len(self.patch_yaw)
        shapes = (np.shape(self.patch_center), np.shape(self.patch_half), np.shape(self.patch_reflectivity))
        if shapes != ((n, 2), (n, 2), (n,)):
            raise ValueError(f"Ground patches: centre (P, 2), half (P, 2), yaw (P,), reflectivity (P,); got "
                             f"{shapes[0]}, {shapes[1]}, ({n},), {shapes[2]}")
        r = np.asarray(self.patch_reflectivity)
        if n and not ((r > 0) & (r <= 1)).all():
            raise ValueError("Ground patch reflectivities must lie in (0, 1]")

    @classmethod
    def with_patches(cls, patches: list[tuple[float, float, float, float, float, float]], **kw: object) -> Ground:
        """A ground from patch rows (cx, cy, half_length, half_width, yaw, reflectivity)."""
        a = np.asarray(patches, np.float64).reshape(-1, 6)
        return cls(patch_center=a[:, 0:2].copy(), patch_half=a[:, 2:4].copy(), patch_yaw=a[:, 4].copy(),
                   patch_reflectivity=a[:, 5].copy(), **kw)  # type: ignore[arg-type]

    @property
    def is_flat(self) -> bool:
        return self.grade == 0.0

    # -- frames ---------------------------------------------------------------------------------
    def transformed(self, rotation_yaw: float, translation: np.ndarray) -> Ground:
        """The same ground after a rotation about z by `rotation_yaw` then a translation (x, y, z):
        the convention of Primitives.transformed, so scene and ground move together."""
        t = np.asarray(translation, np.float64)
        rot = _rot(rotation_yaw)
        hinge = rot @ np.asarray(self.hinge, np.float64) + t[:2]
        direction = rot @ np.asarray(self.direction, np.float64)
        direction /= np.hypot(*direction)
        return Ground(float(self.base + t[2]), (float(hinge[0]), float(hinge[1])),
                      (float(direction[0]), float(direction[1])), self.grade, self.reflectivity,
                      self.patch_center @ rot.T + t[:2], self.patch_half.copy(),
                      self.patch_yaw + rotation_yaw, self.patch_reflectivity.copy())

    # -- queries --------------------------------------------------------------------------------
    def _across(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Signed distance past the hinge line (> 0 on the graded side)."""
        return np.asarray((x - self.hinge[0]) * self.direction[0] + (y - self.hinge[1]) * self.direction[1])

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height at (x, y)."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        return self.base + self.grade * np.maximum(self._across(x, y), 0.0)

    def normal(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Upward unit normal (nx, ny, nz) at (x, y): +z before the hinge, tilted by the grade beyond."""
        graded = self._across(np.asarray(x, np.float64), np.asarray(y, np.float64)) > 0.0
        k = 1.0 / np.sqrt(1.0 + self.grade * self.grade)
        nx = np.where(graded, -self.grade * self.direction[0] * k, 0.0)
        ny = np.where(graded, -self.grade * self.direction[1] * k, 0.0)
        return nx, ny, np.where(graded, k, 1.0)

    def reflectivity_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Near-infrared reflectivity at (x, y): the top-most patch containing the point, else the base."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        shape = x.shape
        x, y = x.ravel(), y.ravel()
        out = np.full(len(x), self.reflectivity)
        if not len(self.patch_yaw) or not len(x):
            return out.reshape(shape)
        order = np.argsort(x, kind="stable")
        xs = x[order]
        reach = np.hypot(self.patch_half[:, 0], self.patch_half[:, 1])
        lo = np.searchsorted(xs, self.patch_center[:, 0] - reach, side="left")
        hi = np.searchsorted(xs, self.patch_center[:, 0] + reach, side="right")
        for k in range(len(self.patch_yaw)):  # in paint order: later patches over earlier ones
            idx = order[lo[k]:hi[k]]  # the points within the patch's reach along x
            c, s = np.cos(self.patch_yaw[k]), np.sin(self.patch_yaw[k])
            dx, dy = x[idx] - self.patch_center[k, 0], y[idx] - self.patch_center[k, 1]
            inside = (np.abs(c * dx + s * dy) <= self.patch_half[k, 0]) & \
                     (np.abs(c * dy - s * dx) <= self.patch_half[k, 1])
            out[idx[inside]] = self.patch_reflectivity[k]
        return out.reshape(shape)

    def intersect(self, origin: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray,
                  t_min: float = 0.0) -> np.ndarray:
        """Distance along each ray origin + t (dx, dy, dz) to the ground, +inf where it never meets it.

        Each of the two planes is intersected and kept where the hit lies on its side of the hinge;
        the surface is continuous, so the nearest kept hit beyond t_min is the first crossing.
        """
        ox, oy, oz = (float(v) for v in origin)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_flat = np.where(dz < 0.0, (self.base - oz) / dz, np.inf)
            if self.grade == 0.0:  # one plane everywhere
                t = t_flat
            else:
                t_flat = np.where(self._across(ox + t_flat * dx, oy + t_flat * dy) <= 0.0, t_flat, np.inf)
                # The graded plane: z = base + grade * across(p); along the ray z - grade * across falls at
                # rate dz - grade * (d . direction) from oz - grade * across(origin).
                rate = dz - self.grade * (dx * self.direction[0] + dy * self.direction[1])
                t_up = np.where(rate < 0.0, (self.base + self.grade * self._across(ox, oy) - oz) / rate, np.inf)
                t_up = np.where(self._across(ox + t_up * dx, oy + t_up * dy) >= 0.0, t_up, np.inf)
                t = np.minimum(t_flat, t_up)
        return np.where(t > t_min, t, np.inf)


FLAT = Ground()
"""The plane z = 0 of asphalt: the ground of the first world (which `cast(ground=None)` keeps exactly)."""
