"""Paths in the world frame: tabulated planar curves that road users and the ego move along.

A Path is sampled every STEP metres of its station s (arc length, or the station of the curve it was
offset from): position (x, y) and heading, the direction of increasing s, unwrapped so it can be
interpolated. Headings are the curve's tangent. A point at station s and lateral offset d (left > 0)
is `to_world(s, d)`. Paths are built from straight and circular pieces (`from_pieces`, exact
geometry), offset sideways (`offset`, a lane of a road) or reversed (`reversed`, the other direction
of travel). A PathTable holds many paths in one table, so that every agent's pose at a time is one
vectorized lookup whatever path it follows.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

STEP = 0.25  # metres between tabulated samples

Piece = tuple[float, float]
"""(length in metres, curvature in 1/m; positive turns left, 0 is straight) of one piece of a path."""


@dataclass(frozen=True)
class Path:
    """A curve tabulated at stations `s` (increasing): positions (K, 2) and unwrapped headings (K,)."""

    s: np.ndarray
    xy: np.ndarray
    heading: np.ndarray

    @property
    def s_range(self) -> tuple[float, float]:
        return float(self.s[0]), float(self.s[-1])

    def heading_at(self, s: ArrayLike) -> np.ndarray:
        return np.interp(np.asarray(s, np.float64), self.s, self.heading)

    def to_world(self, s: ArrayLike, d: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) of points at stations s and lateral offsets d, and the path heading there."""
        s = np.asarray(s, dtype=np.float64)
        d = np.asarray(d, dtype=np.float64)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        theta = self.heading_at(s)
        xy = np.stack([x - d * np.sin(theta), y + d * np.cos(theta)], axis=-1)
        return xy, theta

    @cached_property
    def _lists(self) -> tuple[list[float], list[float], list[float], list[float]]:
        """The table as Python lists, for `point` (computed once per path)."""
        return self.s.tolist(), self.xy[:, 0].tolist(), self.xy[:, 1].tolist(), self.heading.tolist()

    def point(self, s: float, d: float = 0.0) -> tuple[float, float, float]:
        """(x, y, heading) at one station and offset: `to_world` for a single point, without array overhead."""
        st, xs, ys, hs = self._lists
        k = min(max(bisect.bisect_right(st, s) - 1, 0), len(st) - 2)
        f = min(max((s - st[k]) / (st[k + 1] - st[k]), 0.0), 1.0)
        h = hs[k] + (hs[k + 1] - hs[k]) * f
        return (xs[k] + (xs[k + 1] - xs[k]) * f - d * math.sin(h),
                ys[k] + (ys[k + 1] - ys[k]) * f + d * math.cos(h), h)

    # -- construction -----------------------------------------------------------------------------
    @classmethod
    def from_pieces(cls, start: ArrayLike, heading: float, pieces: Sequence[Piece], before: float = 0.0) -> Path:
        """A path through `start` (station 0) with `heading` there, then the pieces one after the other.

        It also runs straight back `before` metres from the start (negative stations), so that a road
        user can be followed back in time. Positions are exact (arcs are circles), whatever the table's
        extent: the value at a station does not depend on `before` or on the pieces after it.
        """
        x0, y0 = (float(v) for v in np.asarray(start, np.float64))
        n_before = int(np.ceil(max(before, 0.0) / STEP))
        total = float(sum(length for length, _ in pieces))
        s = np.arange(-n_before, int(np.ceil(total / STEP)) + 1, dtype=np.float64) * STEP
        s = s[s <= total + 1e-9]
        if s[-1] < total - 1e-9:
            s = np.append(s, total)
        xy = np.empty((len(s), 2))
        head = np.empty(len(s))
        back = s < 0
        xy[back, 0] = x0 + s[back] * np.cos(heading)
        xy[back, 1] = y0 + s[back] * np.sin(heading)
        head[back] = heading
        px, py, ph, s_at = x0, y0, float(heading), 0.0
        for length, kappa in pieces:
            on = (s >= s_at - 1e-9) & (s <= s_at + length + 1e-9)
            u = s[on] - s_at
            if abs(kappa) < 1e-12:
                xy[on, 0] = px + u * np.cos(ph)
                xy[on, 1] = py + u * np.sin(ph)
                head[on] = ph
                px, py = px + length * np.cos(ph), py + length * np.sin(ph)
            else:  # a circle of radius 1/kappa about the centre to the left (kappa > 0) of the heading
                cx, cy = px - np.sin(ph) / kappa, py + np.cos(ph) / kappa
                a = ph + u * kappa
                xy[on, 0] = cx + np.sin(a) / kappa
                xy[on, 1] = cy - np.cos(a) / kappa
                head[on] = a
                end = ph + length * kappa
                px, py, ph = cx + np.sin(end) / kappa, cy - np.cos(end) / kappa, end
            s_at += length
        return cls(s, xy, head)

    @classmethod
    def straight(cls, start: ArrayLike, heading: float, length: float, before: float = 0.0) -> Path:
        return cls.from_pieces(start, heading, [(length, 0.0)], before)

    def offset(self, d: float) -> Path:
        """The parallel curve `d` metres to the left (a lane of a road), on the same stations."""
        xy, _ = self.to_world(self.s, np.full(len(self.s), d))
        return Path(self.s.copy(), xy, self.heading.copy())

    def reversed(self) -> Path:
        """The same curve driven the other way: station s' = -s, heading turned by pi."""
        return Path(-self.s[::-1], self.xy[::-1].copy(), self.heading[::-1] + np.pi)

    def transformed(self, yaw: float, shift: ArrayLike) -> Path:
        """The path after a rotation about z by `yaw` then a translation (x, y)."""
        c, s = np.cos(yaw), np.sin(yaw)
        tx, ty = (float(v) for v in np.asarray(shift, np.float64)[:2])
        x, y = self.xy[:, 0], self.xy[:, 1]
        xy = np.stack([c * x - s * y + tx, s * x + c * y + ty], axis=1)
        return Path(self.s, xy, self.heading + yaw)


class PathTable:
    """Many paths in one table: path k's stations are moved by k * SPAN onto one axis u.

    `pose(k, s, d)` looks up every (path, station, offset) at once with one np.interp per coordinate;
    a station beyond a path's ends stays at that end (a road user that reached it stands still). The
    shift of a path depends only on its row, not on how far the paths before it reach, so a lookup
    gives the same bits however long the paths were tabulated (a scene populated for a longer history
    agrees with a shorter one). For a table of one path the lookup is exactly that path's `to_world`.
    """

    SPAN = float(2**17)  # metres of axis u per path: a path's stations lie within +-SPAN / 2

    def __init__(self, paths: Sequence[Path]) -> None:
        self.paths = list(paths)
        self.lo = np.array([p.s[0] for p in paths], np.float64)
        self.hi = np.array([p.s[-1] for p in paths], np.float64)
        if len(paths) and not (np.all(self.lo > -self.SPAN / 2) and np.all(self.hi < self.SPAN / 2)):
            raise ValueError(f"path stations must lie within +-{self.SPAN / 2:g} m")
        self.offset = np.arange(len(paths)) * self.SPAN  # u = offset[k] + s; path 0 keeps u = s bit for bit
        if paths:
            self.u = np.concatenate([p.s + o for p, o in zip(paths, self.offset, strict=True)])
            self.x = np.concatenate([p.xy[:, 0] for p in paths])
            self.y = np.concatenate([p.xy[:, 1] for p in paths])
            self.h = np.concatenate([p.heading for p in paths])
        else:
            self.u = self.x = self.y = self.h = np.zeros(0)

    def __len__(self) -> int:
        return len(self.paths)

    def pose(self, k: ArrayLike, s: ArrayLike, d: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) and heading of points at stations s, offsets d on paths k (arrays of one length)."""
        k = np.asarray(k, np.int64)
        s = np.asarray(s, np.float64)
        d = np.asarray(d, np.float64)
        if not len(k):
            return np.zeros((0, 2)), np.zeros(0)
        u = self.offset[k] + np.clip(s, self.lo[k], self.hi[k])
        x = np.interp(u, self.u, self.x)
        y = np.interp(u, self.u, self.y)
        theta = np.interp(u, self.u, self.h)
        return np.stack([x - d * np.sin(theta), y + d * np.cos(theta)], axis=-1), theta

    def transformed(self, yaw: float, shift: ArrayLike) -> PathTable:
        return PathTable([p.transformed(yaw, shift) for p in self.paths])
