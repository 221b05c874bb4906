"""Plane geometry of the scene builder: oriented rectangles and convex quads, their overlap and containment
tests (vectorized over pairs, or exact one-against-few), and a bucketed index of marked rectangles."""

from __future__ import annotations

import math

import numpy as np


def obb_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Whether oriented rectangles a[i] and b[i] (x, y, yaw, hx, hy) overlap (grown by `margin`), per row:
    the separating-axis test on the four edge normals."""
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    ca, sa, cb, sb = np.cos(a[:, 2]), np.sin(a[:, 2]), np.cos(b[:, 2]), np.sin(b[:, 2])
    ha, wa, hb, wb = a[:, 3] + margin, a[:, 4] + margin, b[:, 3] + margin, b[:, 4] + margin
    cd = np.abs(ca * cb + sa * sb)  # |cos| of the angle between the boxes
    sd = np.abs(sa * cb - ca * sb)  # |sin|
    sep = np.abs(dx * ca + dy * sa) > ha + hb * cd + wb * sd  # along a's x
    sep |= np.abs(-dx * sa + dy * ca) > wa + hb * sd + wb * cd  # a's y
    sep |= np.abs(dx * cb + dy * sb) > hb + ha * cd + wa * sd  # b's x
    sep |= np.abs(-dx * sb + dy * cb) > wb + ha * sd + wa * cd  # b's y
    return ~sep


def circles_meet(a: np.ndarray, b: np.ndarray, slack: float) -> np.ndarray:
    """Whether the circles around rectangles a[i] and b[i] meet: a cheap test before obb_overlap."""
    reach = np.hypot(a[:, 3], a[:, 4]) + np.hypot(b[:, 3], b[:, 4]) + slack
    return np.hypot(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]) < reach


def in_quads_pairs(xy: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Whether point xy[i] lies in the convex quad quads[i] (4, 2), corners counter-clockwise."""
    inside = np.ones(len(xy), bool)
    for k in range(4):
        p, q = quads[:, k], quads[:, (k + 1) % 4]
        inside &= (q[:, 0] - p[:, 0]) * (xy[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (xy[:, 0] - p[:, 0]) >= -1e-9
    return inside


def rect_quad(x: float, y: float, yaw: float, hx: float, hy: float) -> np.ndarray:
    """The corners (4, 2), counter-clockwise, of an oriented rectangle."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], 1)


class BoxIndex:
    """Oriented rectangles (x, y, yaw, hx, hy) with a mark each, bucketed on a BUCKET-metre grid."""

    BUCKET = 16.0

    def __init__(self) -> None:
        self.boxes_list: list[tuple[float, float, float, float, float]] = []
        self.marks_list: list[int] = []
        self.buckets: dict[tuple[int, int], list[int]] = {}

    def _keys(self, box: tuple[float, float, float, float, float], grow: float) -> list[tuple[int, int]]:
        x, y, yaw, hx, hy = box
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        ex, ey = c * hx + s * hy + grow, s * hx + c * hy + grow
        b = self.BUCKET
        return [(i, j) for i in range(math.floor((x - ex) / b), math.floor((x + ex) / b) + 1)
                for j in range(math.floor((y - ey) / b), math.floor((y + ey) / b) + 1)]

    def add(self, box: tuple[float, float, float, float, float], mark: int) -> None:
        n = len(self.boxes_list)
        self.boxes_list.append(tuple(float(v) for v in box))  # type: ignore[arg-type]
        self.marks_list.append(mark)
        for key in self._keys(box, 0.0):
            self.buckets.setdefault(key, []).append(n)

    def hits(self, box: tuple[float, float, float, float, float], marks: int, gap: float) -> bool:
        """Whether the rectangle, grown by `gap`, overlaps an indexed one (grown too) with any of `marks`."""
        ids: set[int] = set()
        for key in self._keys(box, 2 * gap):
            ids.update(self.buckets.get(key, ()))
        if not ids:
            return False
        x, y, yaw, hx, hy = box
        ca, sa = math.cos(yaw), math.sin(yaw)
        ha, wa = hx + gap, hy + gap
        for k in ids:
            if not self.marks_list[k] & marks:
                continue
            bx, by, byaw, bhx, bhy = self.boxes_list[k]
            cb, sb = math.cos(byaw), math.sin(byaw)
            hb, wb = bhx + gap, bhy + gap
            dx, dy = bx - x, by - y
            cd, sd = abs(ca * cb + sa * sb), abs(sa * cb - ca * sb)
            if (abs(dx * ca + dy * sa) <= ha + hb * cd + wb * sd and abs(dy * ca - dx * sa) <= wa + hb * sd + wb * cd
                    and abs(dx * cb + dy * sb) <= hb + ha * cd + wa * sd
                    and abs(dy * cb - dx * sb) <= wb + ha * sd + wa * cd):
                return True
        return False
