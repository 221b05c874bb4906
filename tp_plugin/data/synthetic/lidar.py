"""A vectorized ray-cast spinning LiDAR: beams x azimuth columns against primitives and the ground.

Each primitive is tested only against the rays inside its angular bounding box (a range of
columns times a range of beams, from its footprint and height), so a scan costs about the number of
rays that can hit something, with no per-ray Python loop. The nearest hit wins (occlusion); rays
that hit nothing (the sky) return nothing.

The beams are the preset's elevation table (sensors.py) or the generated v1 pattern; the ground is
the plane z = 0 of the first world (`ground=None`) or a `Ground` (a hinge with a grade, material
patches). Which hits become points, their range noise and intensity is the config's return model
(returns.py): `v1` (the first world's fading) or `physical` (received power against a threshold).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import LidarConfig
from .ground import Ground
from .primitives import BOX, CYLINDER, ELLIPSOID, Primitives, intersect_local, media_depths, surface_normals
from .returns import RETURN_MODELS

GROUND_REFLECTIVITY = 0.22  # the first world's asphalt (ground=None), in the sensor's near-infrared

GROUND = -1  # primitive index of ground returns
NO_HIT = -2


def beam_elevations(cfg: LidarConfig) -> np.ndarray:
    """Sorted beam elevations in radians: the preset's table, or the generated v1 pattern (a uniform
    spread plus a denser band around the horizon)."""
    table = cfg.sensor.elevations
    if table is not None:
        return np.deg2rad(np.asarray(table, np.float64))
    assert cfg.beams is not None and cfg.focus_fraction is not None  # LidarConfig checks the v1 pattern
    assert cfg.vertical_fov is not None and cfg.focus_fov is not None
    n_focus = round(cfg.beams * cfg.focus_fraction)
    n_wide = cfg.beams - n_focus
    lo, hi = cfg.vertical_fov
    wide = np.linspace(lo, hi, n_wide) if n_wide > 1 else np.array([0.5 * (lo + hi)] * n_wide)
    flo, fhi = cfg.focus_fov
    step = (fhi - flo) / max(n_focus, 1)
    focus = flo + (np.arange(n_focus) + 0.5) * step
    return np.deg2rad(np.sort(np.concatenate([wide, focus])))


@dataclass
class LidarReturn:
    """One sweep: points (N, 4) x, y, z, intensity in the ego frame; the primitive and ray of each."""

    points: np.ndarray  # float32
    primitive: np.ndarray  # (N,) int64 index into the primitive table, GROUND for the ground
    ray: np.ndarray  # (N,) int64 ray index beam * columns + column
    beam: np.ndarray  # (N,) int64 beam index (ray // columns), 0 the lowest beam


class SpinningLidar:
    """The beam pattern of a LidarConfig, mounted at (0, 0, sensor_height) in the ego frame."""

    def __init__(self, cfg: LidarConfig) -> None:
        self.cfg = cfg
        self.elevation = beam_elevations(cfg)
        self.columns = cfg.columns
        self.az_step = 2.0 * np.pi / self.columns
        self.origin = np.array([0.0, 0.0, cfg.sensor_height])
        self.returns = RETURN_MODELS[cfg.returns]
        self.range_limit = self.returns.range_limit(cfg)  # no return from beyond (culling too)

    @property
    def num_rays(self) -> int:
        return len(self.elevation) * self.columns

    def directions(self, az_offset: float) -> np.ndarray:
        """Unit ray directions (beams * columns, 3), ray index = beam * columns + column."""
        az = az_offset + np.arange(self.columns) * self.az_step
        ce, se = np.cos(self.elevation), np.sin(self.elevation)
        d = np.empty((len(self.elevation), self.columns, 3))
        d[..., 0] = ce[:, None] * np.cos(az)[None, :]
        d[..., 1] = ce[:, None] * np.sin(az)[None, :]
        d[..., 2] = se[:, None]
        return d.reshape(-1, 3)

    # -- culling --------------------------------------------------------------------------------
    def _angular_boxes(self, prims: Primitives, az_offset: float) -> tuple[np.ndarray, ...]:
        """Per primitive: first column, column count, first beam, beam count (0 counts: culled)."""
        rel = prims.center - self.origin
        dist_xy = np.hypot(rel[:, 0], rel[:, 1])
        az_c = np.arctan2(rel[:, 1], rel[:, 0])
        is_box = prims.kind == BOX
        # Footprint radius (circle) for cylinders and ellipsoids; exact corners for boxes.
        radius = np.where(is_box, np.hypot(prims.half[:, 0], prims.half[:, 1]),
                          np.maximum(prims.half[:, 0], prims.half[:, 1]))
        with np.errstate(invalid="ignore", divide="ignore"):
            half_w = np.where(dist_xy > radius, np.arcsin(np.clip(radius / dist_xy, 0, 1)), np.pi)
        d_min = np.maximum(dist_xy - radius, 0.0)
        d_max = dist_xy + radius
        if is_box.any():
            b = np.flatnonzero(is_box)
            c, s = np.cos(prims.yaw[b]), np.sin(prims.yaw[b])
            hx, hy = prims.half[b, 0], prims.half[b, 1]
            sx = np.array([1, 1, -1, -1])[None, :]
            sy = np.array([1, -1, 1, -1])[None, :]
            cx = rel[b, 0:1] + c[:, None] * hx[:, None] * sx - s[:, None] * hy[:, None] * sy
            cy = rel[b, 1:2] + s[:, None] * hx[:, None] * sx + c[:, None] * hy[:, None] * sy
            ang = np.angle(np.exp(1j * (np.arctan2(cy, cx) - az_c[b, None])))
            # Origin inside the footprint: every azimuth. Otherwise the corners bound the interval.
            lx = c * (-rel[b, 0]) + s * (-rel[b, 1])
            ly = -s * (-rel[b, 0]) + c * (-rel[b, 1])
            inside = (np.abs(lx) <= hx) & (np.abs(ly) <= hy)
            lo = np.where(inside, -np.pi, ang.min(1))
            hi = np.where(inside, np.pi, ang.max(1))
            az_c[b] = az_c[b] + 0.5 * (lo + hi)
            half_w[b] = 0.5 * (hi - lo)
            ex = np.maximum(np.abs(lx) - hx, 0.0)
            ey = np.maximum(np.abs(ly) - hy, 0.0)
            d_min[b] = np.hypot(ex, ey)
            d_max[b] = np.hypot(cx, cy).max(1)
        z_lo = rel[:, 2] - prims.half[:, 2]
        z_hi = rel[:, 2] + prims.half[:, 2]
        d_min_safe = np.maximum(d_min, 1e-6)
        e_lo = np.where(z_lo < 0, np.arctan2(z_lo, d_min_safe), np.arctan2(z_lo, d_max))
        e_hi = np.where(z_hi > 0, np.arctan2(z_hi, d_min_safe), np.arctan2(z_hi, d_max))
        b_lo = np.searchsorted(self.elevation, e_lo, side="left")
        b_cnt = np.searchsorted(self.elevation, e_hi, side="right") - b_lo
        # Columns whose azimuth (az_offset + k * step) falls in [az_c - half_w, az_c + half_w].
        full = half_w >= np.pi - 1e-9
        k_lo = np.ceil((az_c - half_w - az_offset) / self.az_step - 1e-9).astype(np.int64)
        k_hi = np.floor((az_c + half_w - az_offset) / self.az_step + 1e-9).astype(np.int64)
        c_cnt = np.where(full, self.columns, np.clip(k_hi - k_lo + 1, 0, self.columns))
        k_lo = np.where(full, 0, k_lo)
        reach = d_min <= self.range_limit
        c_cnt = np.where(reach, c_cnt, 0)
        return k_lo, c_cnt, b_lo, np.maximum(b_cnt, 0)

    def pairs(self, prims: Primitives, az_offset: float) -> tuple[np.ndarray, np.ndarray]:
        """(primitive index, ray index) of every candidate pair, columns varying fastest."""
        pid, beam, col, _ = self._pairs(prims, az_offset)
        return pid, beam * self.columns + col

    def _pairs(self, prims: Primitives, az_offset: float):
        k_lo, c_cnt, b_lo, b_cnt = self._angular_boxes(prims, az_offset)
        counts = c_cnt * b_cnt
        total = int(counts.sum())
        pid = np.repeat(np.arange(len(prims)), counts)
        local = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        nc = np.repeat(c_cnt, counts)
        col = (np.repeat(k_lo, counts) + local % nc) % self.columns
        beam = np.repeat(b_lo, counts) + local // nc
        return pid, beam, col, counts

    # -- casting ----------------------------------------------------------------------------------
    def cast(self, prims: Primitives, rng: np.random.Generator, ideal: bool = False,
             ground: Ground | None = None) -> LidarReturn:
        """One sweep against primitives given in the ego frame, over `ground` (None: the first world's
        plane z = 0, reflectivity GROUND_REFLECTIVITY, exactly as before grounds existed).

        `ideal` returns every geometric hit within range, with no noise, dropout or fading.
        """
        cfg = self.cfg
        n_cols = self.columns
        az_offset = float(rng.uniform(0.0, self.az_step))
        order = np.argsort(prims.kind, kind="stable")  # pairs of one kind form one slice
        prims = prims.take(order)
        ce, se = np.cos(self.elevation), np.sin(self.elevation)
        az = az_offset + np.arange(n_cols) * self.az_step
        ca, sa = np.cos(az), np.sin(az)
        h = self.origin[2]
        t_best = self._ground_distances(ground, ce, se, ca, sa)
        hit = np.where(np.isfinite(t_best), GROUND, NO_HIT)
        pid, beam, col, counts = self._pairs(prims, az_offset)
        if len(pid):
            t = self._intersect_pairs(prims, pid, beam, col, counts, ce, se, ca, sa)
            ray = beam * n_cols + col
            media = np.flatnonzero(prims.is_medium[pid] & (t < t_best[ray]))
            if len(media):  # foliage and windows: where the beams that enter stop (no draw without media)
                b_m, c_m = beam[media], col[media]
                rays_m = np.stack([ce[b_m] * ca[c_m], ce[b_m] * sa[c_m], se[b_m]], 1)
                t[media] = media_depths(prims, pid[media], t[media], self.origin, rays_m, rng)
            keep = t < t_best[ray]
            pid, ray, t = pid[keep], ray[keep], t[keep]
            np.minimum.at(t_best, ray, t)
            win = t == t_best[ray]
            hit[ray[win]] = pid[win]
        valid = (hit != NO_HIT) & (t_best >= cfg.min_range) & (t_best <= self.range_limit)
        rays = np.flatnonzero(valid)
        r = t_best[rays]
        src = hit[rays]
        b, c = rays // n_cols, rays % n_cols
        dx, dy, dz = ce[b] * ca[c], ce[b] * sa[c], se[b]
        cos_inc, rho = self._surfaces(prims, src, r, dx, dy, dz, ground)
        kept, r, intensity = self.returns.apply(cfg, r, cos_inc, rho, rng, ideal, cfg.sensor.intensity_scale)
        out = np.empty((int(kept.sum()), 4), np.float32)
        rk = r[kept]
        out[:, 0] = rk * dx[kept]
        out[:, 1] = rk * dy[kept]
        out[:, 2] = h + rk * dz[kept]
        out[:, 3] = intensity[kept]
        src = src[kept]
        if len(order):  # back to the caller's primitive order
            src = np.where(src >= 0, order[np.maximum(src, 0)], src)
        return LidarReturn(out, src, rays[kept], b[kept])

    def _ground_distances(self, ground: Ground | None, ce: np.ndarray, se: np.ndarray, ca: np.ndarray,
                          sa: np.ndarray) -> np.ndarray:
        """Distance to the ground along every ray (inf where it is never met), ray = beam * columns + col."""
        if ground is None:  # the first world's plane z = 0: one distance per beam
            with np.errstate(divide="ignore"):
                t_ground = np.where(se < -1e-9, self.origin[2] / -se, np.inf)
            return np.repeat(t_ground, self.columns)
        if ground.is_flat:  # one plane: one distance per beam as well
            with np.errstate(divide="ignore"):
                t_ground = np.where(se < -1e-9, (self.origin[2] - ground.base) / -se, np.inf)
            return np.repeat(np.where(t_ground > 0.0, t_ground, np.inf), self.columns)
        dx = (ce[:, None] * ca[None, :]).ravel()
        dy = (ce[:, None] * sa[None, :]).ravel()
        dz = np.repeat(se, self.columns)
        return ground.intersect(self.origin, dx, dy, dz, 1e-9)

    def _surfaces(self, prims: Primitives, src: np.ndarray, r: np.ndarray, dx: np.ndarray, dy: np.ndarray,
                  dz: np.ndarray, ground: Ground | None) -> tuple[np.ndarray, np.ndarray]:
        """Cosine of the incidence angle and reflectivity of the surface each ray hit."""
        h = self.origin[2]
        cos_inc = -dz
        if ground is None:
            rho = np.full(len(src), GROUND_REFLECTIVITY)
        else:
            rho = np.empty(len(src))
            g = np.flatnonzero(src == GROUND)
            px, py = r[g] * dx[g], r[g] * dy[g]
            nx, ny, nz = ground.normal(px, py)
            cos_inc[g] = np.abs(nx * dx[g] + ny * dy[g] + nz * dz[g])
            rho[g] = ground.reflectivity_at(px, py)
        o = np.flatnonzero(src != GROUND)
        if len(o):
            ro = r[o]
            nx, ny, nz = surface_normals(prims, src[o], ro * dx[o], ro * dy[o], h + ro * dz[o])
            cos_inc[o] = np.abs(nx * dx[o] + ny * dy[o] + nz * dz[o])
            rho[o] = prims.reflectivity[src[o]]
        return cos_inc, rho

    def _intersect_pairs(self, prims, pid, beam, col, counts, ce, se, ca, sa) -> np.ndarray:
        """Ray distances per pair; pid is sorted by kind, so each kind is one slice of the pairs."""
        rel = self.origin[None, :] - prims.center
        cos, sin = np.cos(prims.yaw), np.sin(prims.yaw)
        ox = cos * rel[:, 0] + sin * rel[:, 1]  # the sensor origin in each solid's frame
        oy = cos * rel[:, 1] - sin * rel[:, 0]
        bounds = np.searchsorted(prims.kind, [BOX, CYLINDER, ELLIPSOID, ELLIPSOID + 1])
        pair_bounds = np.concatenate([[0], np.cumsum(counts)])[bounds]
        out = np.empty(len(pid))
        for k, kind in enumerate((BOX, CYLINDER, ELLIPSOID)):
            p0, p1 = bounds[k], bounds[k + 1]
            q0, q1 = pair_bounds[k], pair_bounds[k + 1]
            if q1 == q0:
                continue
            n = counts[p0:p1]

            def rep(v: np.ndarray, p0: int = p0, p1: int = p1, n: np.ndarray = n) -> np.ndarray:
                return np.repeat(v[p0:p1], n)  # a per-primitive value for each of its pairs

            c, s = rep(cos), rep(sin)
            b, col_k = beam[q0:q1], col[q0:q1]
            e_c = ce[b]
            dxw, dyw = e_c * ca[col_k], e_c * sa[col_k]
            out[q0:q1] = intersect_local(
                kind, rep(ox), rep(oy), rep(rel[:, 2]), c * dxw + s * dyw, c * dyw - s * dxw, se[b],
                rep(prims.half[:, 0]), rep(prims.half[:, 1]), rep(prims.half[:, 2]), self.cfg.min_range)
        return out
