"""Exact bird's-eye-view IoU of rotated rectangles, vectorised over pairs with numpy.

A BEV box is a row ``(x, y, length, width, yaw)``: centre, extent along the heading, extent across
it, heading in radians about +z. Two rectangles intersect in a convex polygon whose vertices are
(a) corners of one rectangle lying inside the other and (b) crossings of their edges. All 4 + 4 + 16
candidates are computed for every pair at once, the valid ones are ordered by angle around their
centroid and the shoelace formula gives the area. The result is exact up to float rounding
(checked against shapely polygons in tests/postprocess).

Around the clipping: iou_bounds brackets the IoU of a pair without clipping, and BoxGrid (behind
candidate_pairs) finds the pairs that can overlap at all, through a uniform grid.
"""

from __future__ import annotations

import numpy as np

from tp_plugin.data.types import Boxes

_EPS = 1e-9
_CHUNK = 32768  # pairs per vectorised block: bounds the (chunk, 24) scratch arrays to ~6 MB each
_CANDIDATES = 24  # vertex candidates of a pair's intersection: 4 + 4 corners, 16 edge crossings
_SIGN_L = np.array([1.0, -1.0, -1.0, 1.0])  # corner k = centre + SIGN_L[k] l/2 (heading) + SIGN_W[k] w/2 (across)
_SIGN_W = np.array([1.0, 1.0, -1.0, -1.0])
_NEXT = np.array([1, 2, 3, 0])  # the corner after each, counter-clockwise
_NEXT24 = np.r_[1:_CANDIDATES, 0]


def bev_boxes(boxes: Boxes) -> np.ndarray:
    """The (M, 5) BEV rows ``x, y, length, width, yaw`` of a Boxes instance."""
    return np.column_stack([boxes.center[:, 0], boxes.center[:, 1], boxes.size[:, 0],
                            boxes.size[:, 1], boxes.yaw]).astype(np.float64)


def box_corners(bev: np.ndarray) -> np.ndarray:
    """Corners (M, 4, 2) of BEV boxes (M, 5), counter-clockwise starting at front-left."""
    x, y, _, _ = _corners_xy(_as_bev(bev))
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


def iou_bounds(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cheap lower and upper bounds on rotated_iou_pairs(a, b) (no clipping): (K, 5) x 2 -> (K,) x 2.

    In the frame of either box, the intersection lies in the rectangle spanned by the overlaps of
    both boxes' extents along that box's axes (upper bound; 0 where they are separated along one of
    the 4 axes, the boxes then do not intersect), and it contains the intersection of that box
    with the largest scaled copy of the other box that is aligned with it and fits inside the
    other box (lower bound). The IoU grows with the intersection I: I / (area_a + area_b - I).
    """
    a, b = _as_bev(a), _as_bev(b)
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    turn = b[:, 4] - a[:, 4]
    c, s = np.abs(np.cos(turn)), np.abs(np.sin(turn))
    area_a, area_b = a[:, 2] * a[:, 3], b[:, 2] * b[:, 3]
    upper = np.minimum(area_a, area_b)
    lower = np.zeros_like(upper)
    for own, other, sign in ((a, b, 1.0), (b, a, -1.0)):
        cos, sin = np.cos(own[:, 4]), np.sin(own[:, 4])
        along = sign * (dx * cos + dy * sin)  # the other box's centre in this box's frame
        across = sign * (-dx * sin + dy * cos)
        half_l, half_w = own[:, 2] / 2, own[:, 3] / 2
        p, q = other[:, 2] / 2, other[:, 3] / 2
        reach_l, reach_w = p * c + q * s, p * s + q * c  # the other box's half projections
        upper = np.minimum(upper, _overlap(half_l, along, reach_l) * _overlap(half_w, across, reach_w))
        # (lam p, lam q) aligned with this box fits in the other box: its corners project inside.
        lam = np.minimum(_ratio(p, reach_l), _ratio(q, reach_w)) * (1.0 - 1e-9)
        inner = _overlap(half_l, along, lam * p) * _overlap(half_w, across, lam * q)
        lower = np.maximum(lower, inner)
    return _iou_of(lower, area_a, area_b), _iou_of(upper, area_a, area_b)


def _overlap(half: np.ndarray, centre: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """Length of [-half, half] intersected with [centre - reach, centre + reach] (0 if disjoint)."""
    return np.maximum(0.0, np.minimum(half, centre + reach) - np.maximum(-half, centre - reach))


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    out = np.zeros_like(num)
    np.divide(num, den, out=out, where=den > 0)
    return out


def _iou_of(inter: np.ndarray, area_a: np.ndarray, area_b: np.ndarray) -> np.ndarray:
    union = area_a + area_b - inter
    iou = np.zeros_like(inter)
    np.divide(inter, union, out=iou, where=union > 0)
    return iou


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

    Sorted by i, then j. Found through a BoxGrid over b, so the cost grows with the number of near
    neighbours, not with N * M.
    """
    a, b = _as_bev(a), _as_bev(b)
    ia, ib = BoxGrid(b, queries=a).near(np.arange(len(a)))
    sort = np.argsort(ia * len(b) + ib, kind="stable")
    return ia[sort], ib[sort]


def candidate_pairs_within(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """candidate_pairs(boxes, boxes) restricted to i < j (each unordered pair once), sorted by i, j."""
    boxes = _as_bev(boxes)
    ia, ib = BoxGrid(boxes).near(np.arange(len(boxes)))
    later = ia < ib
    ia, ib = ia[later], ib[later]
    sort = np.argsort(ia * len(boxes) + ib, kind="stable")
    return ia[sort], ib[sort]


class BoxGrid:
    """BEV boxes bucketed in square cells at least as wide as the largest reach, queried by box.

    Two boxes whose circumscribed circles touch (centre distance <= sum of radii + 1e-9) lie in the
    same or neighbouring cells, so a query only meets the boxes of its 3 x 3 cells. Cell keys are
    ``kx * span + ky`` with kx, ky >= 1: the 3 cells ky - 1 .. ky + 1 of a column have consecutive
    keys, one range of the key-sorted boxes. queries (default: the boxes themselves) are the boxes
    near() is asked about. Non-finite centres or sizes, or keys that would overflow, put every box
    in one cell: near() then tests all pairs, which gives the same pairs.
    """

    def __init__(self, boxes: np.ndarray, queries: np.ndarray | None = None) -> None:
        self.boxes = _as_bev(boxes)
        self.queries = self.boxes if queries is None else _as_bev(queries)
        self.radius, self.query_radius = circle_radius(self.boxes), circle_radius(self.queries)
        centres = np.concatenate([self.boxes[:, :2], self.queries[:, :2]])
        reach = self.radius.max(initial=0.0) + self.query_radius.max(initial=0.0)
        cell = (reach + _EPS) * (1.0 + 1e-6) + 1e-9  # the margin covers rounding in centre / cell
        if (np.isfinite(cell) and np.isfinite(centres).all()
                and np.abs(centres).max(initial=0.0) / cell < 2.0**28):  # keys fit in int64
            k = np.floor(centres / cell).astype(np.int64)
            k -= k.min(axis=0, initial=0) - 1
            self.span = int(k[:, 1].max(initial=0)) + 2
            keys = k[:, 0] * self.span + k[:, 1]
        else:
            self.span, keys = 3, np.zeros(len(centres), np.int64)
        # Contiguous copies of the columns the circle test reads: (x, y, radius) of queries and boxes.
        self._q = [np.ascontiguousarray(v) for v in (self.queries[:, 0], self.queries[:, 1], self.query_radius)]
        self._b = [np.ascontiguousarray(v) for v in (self.boxes[:, 0], self.boxes[:, 1], self.radius)]
        self._query_keys = keys[len(self.boxes):]
        self._order = np.argsort(keys[:len(self.boxes)], kind="stable")
        self._sorted = keys[:len(self.boxes)][self._order]
        # For near(later_alive=...): (key, index) as one ascending int64, where it cannot overflow.
        n = max(1, len(self.boxes))
        top = (int(self._sorted[-1]) if n > 1 else 0) + self.span + 2  # the largest cell key near() asks for
        self._composite = self._sorted * n + self._order if queries is None and top < 2**62 // n else None

    def near(self, rows: np.ndarray, later_alive: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Touching pairs (q, j) of queries[rows] and boxes, grouped by q in the order of rows.

        later_alive (bool, one per box) keeps only the pairs with j > q and later_alive[j], tested
        before the circle test (the pairs greedy NMS over the boxes themselves still needs).
        """
        rows = np.asarray(rows, dtype=np.int64)
        if later_alive is not None and self._composite is not None:
            # Cells one by one: within a cell the boxes are in index order, so j > q is one range.
            n = len(self.boxes)
            cells = self._query_keys[rows, None] + (self.span * np.array([-1, 0, 1])[:, None]
                                                    + np.array([-1, 0, 1])).ravel()  # (K, 9)
            starts = np.searchsorted(self._composite, cells * n + rows[:, None], "right").ravel()
            count = np.maximum(np.searchsorted(self._composite, (cells + 1) * n, "left").ravel() - starts, 0)
            owners = np.repeat(rows, 9)
            packed = True
        else:
            columns = self._query_keys[rows, None] + self.span * np.array([-1, 0, 1])  # (K, 3)
            starts = np.searchsorted(self._sorted, columns - 1, "left").ravel()
            count = np.searchsorted(self._sorted, columns + 1, "right").ravel() - starts
            owners = np.repeat(rows, 3)
            packed = False
        ends = np.cumsum(count)
        cuts = np.searchsorted(ends, np.arange(_CHUNK, ends[-1] if len(ends) else 0, _CHUNK), "right")
        found_q, found_j = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
        for k0, k1 in zip(np.r_[0, cuts], np.r_[cuts, len(count)], strict=True):  # bounded blocks
            cnt = count[k0:k1]
            q = np.repeat(owners[k0:k1], cnt)
            j = self._order[np.arange(len(q)) + np.repeat(starts[k0:k1] - (np.cumsum(cnt) - cnt), cnt)]
            if later_alive is not None:
                wanted = later_alive[j] if packed else (j > q) & later_alive[j]  # packed: j > q already
                q, j = q[wanted], j[wanted]
            hit = touching(*(v[q] for v in self._q), *(v[j] for v in self._b))
            found_q.append(q[hit])
            found_j.append(j[hit])
        return np.concatenate(found_q), np.concatenate(found_j)


def circle_radius(bev: np.ndarray) -> np.ndarray:
    return 0.5 * np.hypot(bev[:, 2], bev[:, 3])


def touching(xa: np.ndarray, ya: np.ndarray, ra: np.ndarray, xb: np.ndarray, yb: np.ndarray,
             rb: np.ndarray) -> np.ndarray:
    """The circle test of candidate_pairs; the same numbers whichever box comes first."""
    dx = xa - xb
    dy = ya - yb
    reach = ra + rb + _EPS
    return dx * dx + dy * dy <= reach * reach


def _as_bev(boxes: np.ndarray) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 5:
        raise ValueError(f"BEV boxes must have shape (N, 5) = x, y, length, width, yaw; got {arr.shape}")
    return arr


def _corners_xy(bev: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """box_corners as two (K, 4) coordinate planes, with the boxes' cos and sin (K,) for reuse."""
    cos, sin = np.cos(bev[:, 4]), np.sin(bev[:, 4])
    lx = (bev[:, 2] / 2.0)[:, None] * _SIGN_L
    ly = (bev[:, 3] / 2.0)[:, None] * _SIGN_W
    x = bev[:, None, 0] + lx * cos[:, None] - ly * sin[:, None]
    y = bev[:, None, 1] + lx * sin[:, None] + ly * cos[:, None]
    return x, y, cos, sin


def _inside(px: np.ndarray, py: np.ndarray, rect: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """Whether points (K, P) x 2 lie in (or on the border of) rectangles (K, 5) with headings' cos, sin (K,)."""
    dx = px - rect[:, None, 0]
    dy = py - rect[:, None, 1]
    c, s = cos[:, None], sin[:, None]
    along = dx * c + dy * s
    across = -dx * s + dy * c
    tol_l = rect[:, None, 2] / 2.0 * (1.0 + _EPS) + _EPS
    tol_w = rect[:, None, 3] / 2.0 * (1.0 + _EPS) + _EPS
    return (np.abs(along) <= tol_l) & (np.abs(across) <= tol_w)


def _edge_crossings(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray,
                    by: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crossing points (K, 16) x 2 of the 4 edges of a with the 4 edges of b (corners (K, 4) x 2), and their
    validity (K, 16): edge i of a from corner i to corner i + 1 (p + t r), edge j of b (q + u s)."""
    rx, ry = (ax[:, _NEXT] - ax)[:, :, None], (ay[:, _NEXT] - ay)[:, :, None]  # (K, 4, 1)
    sx, sy = (bx[:, _NEXT] - bx)[:, None, :], (by[:, _NEXT] - by)[:, None, :]  # (K, 1, 4)
    px, py = ax[:, :, None], ay[:, :, None]
    qpx, qpy = bx[:, None, :] - px, by[:, None, :] - py  # (K, 4, 4)
    denom = rx * sy - ry * sx
    t_num = qpx * sy - qpy * sx
    u_num = qpx * ry - qpy * rx
    scale = (np.abs(rx) + np.abs(ry)) + np.abs(sx) + np.abs(sy)
    ok = np.abs(denom) > 1e-12 * scale * scale
    safe = np.where(ok, denom, 1.0)
    t, u = t_num / safe, u_num / safe
    ok &= (t >= -_EPS) & (t <= 1.0 + _EPS) & (u >= -_EPS) & (u <= 1.0 + _EPS)
    k = len(ax)
    return (px + t * rx).reshape(k, 16), (py + t * ry).reshape(k, 16), ok.reshape(k, 16)


def _intersection_block(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Area of a[k] intersected with b[k]: the candidates (4 + 4 corners, 16 crossings) in coordinate planes of
    (K, 24), sorted by angle around the valid ones' centroid through flat gathers, then the shoelace formula."""
    ax, ay, a_cos, a_sin = _corners_xy(a)
    bx, by, b_cos, b_sin = _corners_xy(b)
    cross_x, cross_y, cross_ok = _edge_crossings(ax, ay, bx, by)
    px = np.concatenate([ax, bx, cross_x], axis=1)  # (K, 24)
    py = np.concatenate([ay, by, cross_y], axis=1)
    valid = np.concatenate([_inside(ax, ay, b, b_cos, b_sin), _inside(bx, by, a, a_cos, a_sin), cross_ok], axis=1)
    count = valid.sum(axis=1)
    n = np.maximum(count, 1)
    centre_x = np.where(valid, px, 0.0).sum(axis=1) / n
    centre_y = np.where(valid, py, 0.0).sum(axis=1) / n
    angle = np.arctan2(py - centre_y[:, None], px - centre_x[:, None])
    angle[~valid] = np.inf  # invalid candidates sort last
    order = np.argsort(angle, axis=1, kind="stable")
    order += np.arange(0, order.size, _CANDIDATES)[:, None]  # flat indices: take is far cheaper per row
    px, py, valid = px.take(order), py.take(order), valid.take(order)
    # Replace invalid tail entries by the first vertex: their shoelace terms then vanish.
    px = np.where(valid, px, px[:, :1])
    py = np.where(valid, py, py[:, :1])
    nx, ny = px[:, _NEXT24], py[:, _NEXT24]
    twice_area = (px * ny - py * nx).sum(axis=1)
    area = 0.5 * np.abs(twice_area)
    return np.where(count >= 3, area, 0.0)
