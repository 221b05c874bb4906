"""Ground-truth sampling: objects of the small classes, with their points, pasted into other samples.

The bank holds objects of the training split with the points their keyframe scan shows of them (the
points inside the box, above its ground contact), in the ego frame of that keyframe. Pasting one turns
it about the sensor's vertical axis to a new azimuth at the same range: a spinning LiDAR's rays are
symmetric in azimuth, so the pasted points are what the sensor would see of the object there (the
density, the self-occlusion and the beam pattern at that range are kept, so objects are pasted only into
scans of a sensor with as many lasers as the one that saw them). The object is placed static
in the world: every scan of the sample (key and past) gets the same object at the same world position,
moved into that scan's ego frame with the sample's poses, so the scans of a sequence agree.

A placement is refused when the footprint, grown by `clearance`, comes near any box of the sample
(ignored ones included) or an earlier pasted object, or holds a point of the keyframe above the
object's ground contact (a wall, a car, a bush: occupied space), or leaves the annotated region. The
sample's points inside a pasted box are removed from every scan before its points are added.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from pydantic import Field, field_validator

from registry import ConfigModel
from tp_plugin.data.grid import CLASS_NAMES, class_id
from tp_plugin.data.transforms import relative_transform, transform_points
from tp_plugin.data.types import Boxes, Frame, Scan

GROUND_SKIP = 0.08  # metres above a box's bottom below which points count as ground, not object


class GtSamplingConfig(ConfigModel):
    """Ground-truth sampling (see tp_plugin.train.gt_sampling); off by default."""

    enabled: bool = Field(False, description="paste bank objects into training samples")
    classes: dict[str, int] = Field({"VulnerableVehicle": 3, "Pedestrian": 4},
                                    description="class name -> most objects pasted per sample (drawn in [0, n])")
    min_points: int = Field(10, ge=1, description="an object enters the bank with at least this many points")
    bank_frames: int = Field(300, ge=1, description="training keyframes the bank is collected from")
    attempts: int = Field(12, ge=1, le=100, description="placements tried for each object")
    clearance: float = Field(0.5, ge=0.0, le=5.0, description="metres kept free around a pasted footprint")

    @field_validator("classes")
    @classmethod
    def _classes(cls, value: dict[str, int]) -> dict[str, int]:
        for name, count in value.items():
            class_id(name)  # unknown names: the valid ones in the error
            if not 0 <= count <= 50:
                raise ValueError(f"classes[{name!r}] must be in [0, 50], got {count}")
        return value


@dataclass(frozen=True)
class BankObject:
    """One object: its keyframe box (ego frame) and the points of it that scan shows."""

    label: int
    center: np.ndarray  # (3,)
    size: np.ndarray  # (3,)
    yaw: float
    points: np.ndarray  # (K, C) float32, ego frame of its keyframe
    beam: np.ndarray | None  # (K,) int16
    beams: int = 0  # lasers of the sensor that saw it (0: not known); pasted only into scans of as many


def points_in_box(points: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: float,
                  grow: float = 0.0, z_skip: float = 0.0) -> np.ndarray:
    """Bool mask of the points inside the box grown by `grow` in x and y, from `z_skip` above its bottom."""
    d = points[:, :3].astype(np.float64) - center
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    half = size / 2
    return ((np.abs(lx) <= half[0] + grow) & (np.abs(ly) <= half[1] + grow)
            & (d[:, 2] >= -half[2] + z_skip) & (d[:, 2] <= half[2]))


class PointGrid:
    """The xy of a cloud binned into square cells, to find the points near a place without a full pass."""

    CELL = 2.0

    def __init__(self, points: np.ndarray) -> None:
        xy = points[:, :2].astype(np.float64)
        ij = np.floor(xy / self.CELL).astype(np.int64)
        self.key = ij[:, 0] * 1_000_003 + ij[:, 1]
        self.order = np.argsort(self.key, kind="stable")
        self.sorted = self.key[self.order]

    def near(self, center: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the points whose cell touches the square of half side `radius` about `center`."""
        lo = np.floor((np.asarray(center[:2], np.float64) - radius) / self.CELL).astype(np.int64)
        hi = np.floor((np.asarray(center[:2], np.float64) + radius) / self.CELL).astype(np.int64)
        parts = []
        for i in range(lo[0], hi[0] + 1):
            first = np.searchsorted(self.sorted, i * 1_000_003 + lo[1], side="left")
            last = np.searchsorted(self.sorted, i * 1_000_003 + hi[1], side="right")
            parts.append(self.order[first:last])
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def inside_near(grid: PointGrid, points: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: float,
                 grow: float = 0.0, z_skip: float = 0.0) -> np.ndarray:
    """Indices of the points inside the box (points_in_box), looked up through `grid`."""
    near = grid.near(center, 0.5 * float(np.hypot(size[0], size[1])) + grow)
    return near[points_in_box(points[near], center, size, yaw, grow=grow, z_skip=z_skip)]


class ObjectBank:
    """Objects of chosen classes collected from keyframes, by class id."""

    def __init__(self, objects: Iterable[BankObject]) -> None:
        self.by_label: dict[int, list[BankObject]] = {}
        for obj in objects:
            self.by_label.setdefault(obj.label, []).append(obj)

    def __len__(self) -> int:
        return sum(len(v) for v in self.by_label.values())

    def counts(self) -> dict[str, int]:
        return {CLASS_NAMES[k]: len(v) for k, v in sorted(self.by_label.items())}

    @classmethod
    def collect(cls, frames: Iterable[Frame], cfg: GtSamplingConfig) -> ObjectBank:
        """The objects of `cfg.classes` with at least `cfg.min_points` points in their keyframe."""
        labels = {class_id(name) for name, n in cfg.classes.items() if n > 0}
        found: list[BankObject] = []
        for frame in frames:
            b, pts = frame.boxes, frame.key.points
            wanted = np.flatnonzero(np.isin(b.label, list(labels)) & ~b.ignore)
            if not len(wanted):
                continue
            beams = beam_count(frame.key)
            grid = PointGrid(pts)
            for m in wanted:
                inside = np.sort(inside_near(grid, pts, b.center[m], b.size[m], float(b.yaw[m]),
                                             grow=0.05, z_skip=GROUND_SKIP))  # in scan order, as a full pass
                if len(inside) >= cfg.min_points:
                    beam = None if frame.key.beam is None else frame.key.beam[inside].copy()
                    found.append(BankObject(int(b.label[m]), b.center[m].copy(), b.size[m].copy(), float(b.yaw[m]),
                                            pts[inside].copy(), beam, beams))
        return cls(found)


def beam_count(scan: Scan) -> int:
    """The lasers of the sensor that made `scan` (its highest beam index + 1), 0 when it does not say."""
    return 0 if scan.beam is None or not len(scan.beam) else int(scan.beam.max()) + 1


def _turn(xy: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def paste_objects(frame: Frame, bank: ObjectBank, cfg: GtSamplingConfig, rng: np.random.Generator,
                  x_range: tuple[float, float], y_range: tuple[float, float]) -> Frame:
    """`frame` with bank objects pasted where they fit (a new Frame; see the module docstring)."""
    placed: list[BankObject] = []
    b = frame.boxes
    taken = [(b.center[m, :2], 0.5 * float(np.hypot(*b.size[m, :2]))) for m in range(len(b))]
    key_pts = frame.key.points
    key_grid: PointGrid | None = None  # built when the first placement gets as far as the occupancy check
    beams = beam_count(frame.key)
    for name, most in cfg.classes.items():
        # objects seen by a sensor of as many lasers: the same density and beam pattern at that range
        pool = [o for o in bank.by_label.get(class_id(name), []) if o.beams == beams]
        for _ in range(int(rng.integers(0, most + 1)) if pool else 0):
            obj = pool[int(rng.integers(len(pool)))]
            radius = 0.5 * float(np.hypot(*obj.size[:2]))
            for _ in range(cfg.attempts):
                angle = float(rng.uniform(-np.pi, np.pi))
                xy = _turn(obj.center[:2], angle)
                if not (x_range[0] <= xy[0] < x_range[1] and y_range[0] <= xy[1] < y_range[1]):
                    continue
                if any(np.hypot(*(xy - c)) < radius + r + cfg.clearance for c, r in taken):
                    continue
                center = np.array([xy[0], xy[1], obj.center[2]])
                yaw = float(np.angle(np.exp(1j * (obj.yaw + angle))))
                key_grid = key_grid or PointGrid(key_pts)
                if len(inside_near(key_grid, key_pts, center, obj.size, yaw, grow=cfg.clearance, z_skip=0.25)):
                    continue
                moved = obj.points.copy()
                moved[:, :2] = _turn(obj.points[:, :2].astype(np.float64), angle)
                placed.append(BankObject(obj.label, center, obj.size, yaw, moved, obj.beam, obj.beams))
                taken.append((xy, radius))
                break
    if not placed:
        return frame
    scans = [_paste_into(s, frame.key.pose, placed) for s in (frame.key, *frame.past)]
    boxes = Boxes(np.concatenate([b.center, [o.center for o in placed]]),
                  np.concatenate([b.size, [o.size for o in placed]]),
                  np.concatenate([b.yaw, [o.yaw for o in placed]]),
                  np.concatenate([b.label, [o.label for o in placed]]),
                  np.concatenate([b.ignore, np.zeros(len(placed), bool)]),
                  np.concatenate([b.track_id, -2 - np.arange(len(placed))]))
    return Frame(key=scans[0], past=scans[1:], boxes=boxes, frame_id=frame.frame_id)


def _paste_into(scan: Scan, key_pose: np.ndarray, placed: list[BankObject]) -> Scan:
    """`scan` with the placed objects (keyframe ego frame) moved into its own ego frame and pasted."""
    to_scan = relative_transform(scan.pose, key_pose)  # scan ego <- key ego
    yaw_shift = float(np.arctan2(to_scan[1, 0], to_scan[0, 0]))
    keep = np.ones(len(scan.points), bool)
    parts, beams = [scan.points], [scan.beam]
    grid = PointGrid(scan.points)
    for obj in placed:
        center = to_scan[:3, :3] @ obj.center + to_scan[:3, 3]
        # the object's own points start GROUND_SKIP above its bottom: the ground under it stays
        keep[inside_near(grid, scan.points, center, obj.size, obj.yaw + yaw_shift, grow=0.05,
                          z_skip=GROUND_SKIP)] = False
        parts.append(transform_points(obj.points, to_scan))
        beams.append(obj.beam)
    parts[0] = scan.points[keep]
    beam = None
    if all(x is not None for x in beams):
        beams[0] = scan.beam[keep] if scan.beam is not None else None
        beam = np.concatenate([x for x in beams if x is not None])
    return Scan(np.concatenate(parts).astype(np.float32), scan.timestamp, scan.pose, beam)
