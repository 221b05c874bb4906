"""Exact bird's-eye-view IoU of rotated rectangles, vectorised over pairs with numpy.

A BEV box is a row ``(x, y, length, width, yaw)``: centre, extent along the heading, extent across
it, heading in radians about +z. Two rectangles intersect in a convex polygon whose vertices are
(a) corners of one rectangle lying inside the other and (b) crossings of their edges. All 4 + 4 + 16
candidates are computed for every pair at once, the valid ones are ordered by angle around their
centroid and the shoelace formula gives the area. The result is exact up to float rounding
(checked against shapely polygons in tests/postprocess).
"""

from __future__ import annotations

import numpy as np

from tp_plugin.data.types import Boxes

_EPS = 1e-9
_CHUNK = 32768  # pairs per vectorised block: bounds the (chunk, 24, 2) scratch arrays to ~10 MB


def bev_boxes(boxes: Boxes) -> np.ndarray:
    """The (M, 5) BEV rows ``x, y, length, width, yaw`` of a Boxes instance."""
    return np.column_stack([boxes.center[:, 0], boxes.center[:, 1], boxes.size[:, 0],
                            boxes.size[:, 1], boxes.yaw]).astype(np.float64)


def box_corners(bev: np.ndarray) -> np.ndarray:
    """Corners (M, 4, 2) of BEV boxes (M, 5), counter-clockwise starting at front-left."""
    bev = _as_bev(bev)
    cos, sin = np.cos(bev[:, 4]), np.sin(bev[:, 4])
    half_l, half_w = bev[:, 2] / 2.0, bev[:, 3] / 2.0
    local = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (4, 2) sign pattern
    lx = local[None, :, 0] * half_l[:, None]
    ly = local[None, :, 1] * half_w[:, None]
    x = bev[:, None, 0] + lx * cos[:, None] - ly * sin[:, None]
    y = bev[:, None, 1] + lx * sin[:, None] + ly * cos[:, None]
    return np.stack([x, y], axis=-1)


def intersection_area_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Area of the intersection of a[k] and b[k] for every k: (K, 5), (K, 5) -> (K,)."""
    a, b = _as_bev(a), _as_bev(b)
    if a.shape != b.shape:
        raise ValueError(f"pairwise IoU needs equal shapes, got {a.shape} and {b.shape}")
    out = np.empty(len(a), dtype=np.float64)
    for start in range(0, len(a), _CHUNK):
        stop = start + _CHUNK
        out[start:stop] = _intersection_block(a[start:stop], b[start:stop])
    return out


def rotated_iou_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """BEV IoU of a[k] with b[k] for every k: (K, 5), (K, 5) -> (K,). Zero where the union is empty."""
    a, b = _as_bev(a), _as_bev(b)
    inter = intersection_area_pairs(a, b)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    iou = np.zeros_like(inter)
    np.divide(inter, union, out=iou, where=union > 0)
    return np.clip(iou, 0.0, 1.0)


def rotated_iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """BEV IoU of every box in a (N, 5) with every box in b (M, 5) -> (N, M).

    Pairs whose circumscribed circles do not touch are skipped (IoU 0) without clipping.
    """
    a, b = _as_bev(a), _as_bev(b)
    iou = np.zeros((len(a), len(b)), dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return iou
    ia, ib = candidate_pairs(a, b)
    if len(ia):
        iou[ia, ib] = rotated_iou_pairs(a[ia], b[ib])
    return iou


def candidate_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) whose circumscribed circles overlap: the only pairs with a non-zero IoU.

    Rows of a are processed in blocks so memory stays bounded for thousands of boxes.
    """
    a, b = _as_bev(a), _as_bev(b)
    ra = 0.5 * np.hypot(a[:, 2], a[:, 3])
    rb = 0.5 * np.hypot(b[:, 2], b[:, 3])
    rows = max(1, _CHUNK // max(1, len(b)))
    found_a, found_b = [], []
    for start in range(0, len(a), rows):
        sl = slice(start, start + rows)
        dx = a[sl, None, 0] - b[None, :, 0]
        dy = a[sl, None, 1] - b[None, :, 1]
        reach = ra[sl, None] + rb[None, :] + _EPS
        ia, ib = np.nonzero(dx * dx + dy * dy <= reach * reach)
        found_a.append(ia + start)
        found_b.append(ib)
    if not found_a:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.concatenate(found_a).astype(np.int64), np.concatenate(found_b).astype(np.int64)


def _as_bev(boxes: np.ndarray) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 5:
        raise ValueError(f"BEV boxes must have shape (N, 5) = x, y, length, width, yaw; got {arr.shape}")
    return arr


def _inside(points: np.ndarray, rect: np.ndarray) -> np.ndarray:
    """Whether points (K, P, 2) lie in (or on the border of) rectangles (K, 5)."""
    dx = points[..., 0] - rect[:, None, 0]
    dy = points[..., 1] - rect[:, None, 1]
    cos, sin = np.cos(rect[:, None, 4]), np.sin(rect[:, None, 4])
    along = dx * cos + dy * sin
    across = -dx * sin + dy * cos
    tol_l = rect[:, None, 2] / 2.0 * (1.0 + _EPS) + _EPS
    tol_w = rect[:, None, 3] / 2.0 * (1.0 + _EPS) + _EPS
    return (np.abs(along) <= tol_l) & (np.abs(across) <= tol_w)


def _edge_crossings(ca: np.ndarray, cb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Crossing points (K, 16, 2) of the 4 edges of ca with the 4 edges of cb, and their validity."""
    p = ca[:, :, None, :]  # edge starts of a, (K, 4, 1, 2)
    r = (np.roll(ca, -1, axis=1) - ca)[:, :, None, :]
    q = cb[:, None, :, :]
    s = (np.roll(cb, -1, axis=1) - cb)[:, None, :, :]
    qp = q - p
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]  # (K, 4, 4)
    t_num = qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]
    u_num = qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]
    scale = np.abs(r[..., 0]) + np.abs(r[..., 1]) + np.abs(s[..., 0]) + np.abs(s[..., 1])
    ok = np.abs(denom) > 1e-12 * scale * scale
    safe = np.where(ok, denom, 1.0)
    t, u = t_num / safe, u_num / safe
    ok &= (t >= -_EPS) & (t <= 1.0 + _EPS) & (u >= -_EPS) & (u <= 1.0 + _EPS)
    pts = p + t[..., None] * r  # (K, 4, 4, 2)
    k = len(ca)
    return pts.reshape(k, 16, 2), ok.reshape(k, 16)


def _intersection_block(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ca, cb = box_corners(a), box_corners(b)
    cross_pts, cross_ok = _edge_crossings(ca, cb)
    pts = np.concatenate([ca, cb, cross_pts], axis=1)  # (K, 24, 2)
    valid = np.concatenate([_inside(ca, b), _inside(cb, a), cross_ok], axis=1)
    count = valid.sum(axis=1)
    weights = valid.astype(np.float64)
    centre = (pts * weights[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    angle = np.arctan2(pts[..., 1] - centre[:, None, 1], pts[..., 0] - centre[:, None, 0])
    angle = np.where(valid, angle, np.inf)  # invalid candidates sort last
    order = np.argsort(angle, axis=1, kind="stable")
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    valid = np.take_along_axis(valid, order, axis=1)
    # Replace invalid tail entries by the first vertex: their shoelace terms then vanish.
    pts = np.where(valid[..., None], pts, pts[:, :1, :])
    nxt = np.roll(pts, -1, axis=1)
    twice_area = (pts[..., 0] * nxt[..., 1] - pts[..., 1] * nxt[..., 0]).sum(axis=1)
    area = 0.5 * np.abs(twice_area)
    return np.where(count >= 3, area, 0.0)
