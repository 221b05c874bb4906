"""The synthetic world as a map-style dataset of annotated keyframes (ZOD-like) and of sequences.

Each scene is built by one of the config's scene kinds (`scenes`, chosen by weight per scene id) and
seen by its own LiDAR (drawn from `sensors` per scene id, or the one `lidar`), over its own ground.

`ds[i]` is a Frame: the keyframe scan, its `num_past` past scans (newest first) at `scan_period`
spacing and the keyframe's boxes in the keyframe's ego frame. A box is `ignore` when its object has
no point in any of those scans. `ds.sequence(i, n)` gives the n consecutive scans of scene i that end
at its keyframe, oldest first, with boxes for every scan. Timestamps are seconds relative to the
keyframe (0.0; past scans negative), and the world frame is the keyframe's ego frame. Everything is a
pure function of (seed, split, index): no state, no global random generator, so DataLoader workers
agree with the main process, and the keyframe does not depend on num_past.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from registry import to_dict
from tp_plugin.registries import DATASETS

from ..types import Boxes, Frame, Scan, Sequence, centred_in, dataset_index
from .config import PRESETS, SPLIT_OFFSETS, LidarConfig, SyntheticConfig
from .lidar import SpinningLidar
from .scene import Scene
from .scenes.mixture import SceneMixture

NOISE_STREAM = 3  # scan noise: generator (seed, scene id, NOISE_STREAM, scans before the keyframe)
SENSOR_STREAM = 12  # the scene's sensor draw: generator (seed, scene id, SENSOR_STREAM)


@dataclass
class RenderedFrame:
    """A Frame plus, per box, its object's point count in each scan (column 0 the keyframe, then past)."""

    frame: Frame
    point_counts: np.ndarray  # (M, 1 + num_past) int64


class SyntheticDataset:
    """Annotated keyframes of the synthetic LiDAR world; see the module docstring.

    `SyntheticDataset(num_frames, **fields)` validates the fields as a SyntheticConfig (`split`, `seed`,
    `num_past`, `scenes`, `lidar`, ...); `from_config` takes a validated one.
    """

    def __init__(self, num_frames: int = 1000, **fields: Any) -> None:
        self._setup(SyntheticConfig(num_frames=num_frames, **fields))

    @classmethod
    def from_config(cls, cfg: SyntheticConfig) -> SyntheticDataset:
        ds = cls.__new__(cls)
        ds._setup(cfg)
        return ds

    def _setup(self, cfg: SyntheticConfig) -> None:
        self.settings = cfg
        self.config = {"type": "synthetic", **to_dict(cfg)}
        self.scenes = SceneMixture(cfg.scenes)
        self._sensors: dict[LidarConfig, SpinningLidar] = {}

    # -- indexing -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.settings.num_frames

    def _index(self, index: int) -> int:
        return dataset_index(index, len(self))

    def scene_id(self, index: int) -> int:
        """The world-wide scene id of a dataset index: the split's offset plus the index."""
        return SPLIT_OFFSETS[self.settings.split] + self._index(index)

    def frame_id(self, index: int) -> str:
        s = self.settings
        return f"synthetic-{s.split}-s{s.seed}-{self._index(index):06d}"

    def scene(self, index: int, num_scans: int | None = None) -> Scene:
        """Scene `index`, populated for `num_scans` scans up to its keyframe (default: 1 + num_past);
        without its road users when the config says `road_users: false`."""
        s = self.settings
        n = s.num_past + 1 if num_scans is None else num_scans
        scene = self.scenes.generate(s.seed, self.scene_id(index), (n - 1) * s.scan_period, s.density, s.clutter)
        return scene if s.road_users else scene.without_road_users()

    def sensor_config(self, scene_id: int) -> LidarConfig:
        """The LiDAR of scene `scene_id` (a world-wide id, see `scene_id`): drawn from `sensors` with a
        generator of its own (seed, scene id, SENSOR_STREAM), or the one `lidar` when sensors is empty."""
        s = self.settings
        if not s.sensors:
            return s.lidar
        return LidarConfig.sample(np.random.default_rng([s.seed, scene_id, SENSOR_STREAM]), s.sensors)

    def sensor(self, scene_id: int) -> SpinningLidar:
        """The SpinningLidar of scene `scene_id` (the last few are kept)."""
        cfg = self.sensor_config(scene_id)
        lidar = self._sensors.pop(cfg, None) or SpinningLidar(cfg)
        self._sensors[cfg] = lidar  # most recent last
        while len(self._sensors) > 8:
            del self._sensors[next(iter(self._sensors))]
        return lidar

    # -- rendering ------------------------------------------------------------------------------
    def scan(self, scene: Scene, back: int) -> tuple[Scan, np.ndarray]:
        """The scan `back` scans before the keyframe (0: the keyframe), with each point's beam (0 the
        lowest), and each point's agent row (-1: ground or static). Its noise depends only on (seed,
        scene, back)."""
        t = -back * self.settings.scan_period
        prims = scene.ego_primitives(t)
        rng = np.random.default_rng([self.settings.seed, scene.scene_id, NOISE_STREAM, back])
        lidar = self.sensor(scene.scene_id)
        ground = scene.ego_ground(t)
        ret = lidar.cast(prims, rng) if ground is None else lidar.cast(prims, rng, ground=ground)
        owner = np.where(ret.primitive >= 0, prims.instance[np.maximum(ret.primitive, 0)], -1)
        return Scan(ret.points, t, scene.ego_pose(t), ret.ray // lidar.columns), owner

    def _render(self, scene: Scene, num_scans: int) -> tuple[list[Scan], np.ndarray]:
        """The last num_scans scans up to the keyframe, oldest first, and per-agent point counts."""
        scans, counts = [], np.zeros((num_scans, len(scene.agents)), np.int64)
        for k in range(num_scans):
            scan, owner = self.scan(scene, num_scans - 1 - k)
            scans.append(scan)
            counts[k] = np.bincount(owner[owner >= 0], minlength=len(scene.agents))
        return scans, counts

    def _annotated(self, scene: Scene, t: float, radius: float | None = None) -> tuple[Boxes, np.ndarray]:
        """Boxes whose centre lies in the annotated region at time t (x_range x y_range), or with `radius`
        in the disc of that radius about the ego (the render cache's crop), and their agent rows."""
        boxes = scene.ego_boxes(t)
        cx, cy = boxes.center[:, 0], boxes.center[:, 1]
        if radius is not None:
            rows = np.flatnonzero(cx * cx + cy * cy <= float(radius) ** 2)
        else:
            rows = np.flatnonzero(self.in_region(boxes.center))
        return boxes.select(rows), rows

    def in_region(self, center: np.ndarray) -> np.ndarray:
        """Whether each (N, >= 2) centre lies in the annotated region: x in [x0, x1) and y in [y0, y1)."""
        return centred_in(center, self.settings.x_range, self.settings.y_range)

    def render(self, index: int) -> RenderedFrame:
        """Frame `index` with the per-scan point count of every annotated object."""
        s = self.settings
        scene = self.scene(index)
        scans, counts = self._render(scene, s.num_past + 1)  # oldest first
        boxes, rows = self._annotated(scene, 0.0)
        per_box = counts[::-1][:, rows].T  # keyframe first, then newest past first
        boxes.ignore = per_box.sum(axis=1) == 0
        frame = Frame(key=scans[-1], past=scans[-2::-1], boxes=boxes, frame_id=self.frame_id(index))
        return RenderedFrame(frame, per_box)

    def __getitem__(self, index: int) -> Frame:
        return self.render(index).frame

    def sequence(self, index: int, num_scans: int) -> Sequence:
        """`num_scans` consecutive scans of scene `index` ending at its keyframe, oldest first, with
        boxes for every scan (in that scan's ego frame).

        A box is ignored when its object has no point in that scan nor in the up to `num_past` scans
        before it in the sequence. The last scan and boxes equal `self[index]`'s keyframe.
        """
        scans: list[Scan] = []
        boxes: list[Boxes | None] = []
        for scan, b in self.iter_sequence(index, num_scans):
            scans.append(scan)
            boxes.append(b)
        return Sequence(scans, boxes, sequence_id=self.frame_id(index))

    def iter_sequence(self, index: int, num_scans: int) -> Iterator[tuple[Scan, Boxes]]:
        """The scans and boxes of `sequence(index, num_scans)`, rendered one at a time (streaming)."""
        if isinstance(num_scans, bool) or not isinstance(num_scans, (int, np.integer)) or num_scans < 1:
            raise ValueError(f"num_scans must be a positive integer, got {num_scans!r}")
        s = self.settings
        n = int(num_scans)
        scene = self.scene(index, n)
        window: deque[np.ndarray] = deque(maxlen=s.num_past + 1)  # per-agent point counts
        for k in range(n):
            scan, owner = self.scan(scene, n - 1 - k)
            window.append(np.bincount(owner[owner >= 0], minlength=len(scene.agents)))
            boxes, rows = self._annotated(scene, scan.timestamp)
            boxes.ignore = np.sum(window, axis=0)[rows] == 0
            yield scan, boxes

    def __repr__(self) -> str:
        s = self.settings
        return (f"SyntheticDataset({len(self)} frames, split={s.split!r}, seed={s.seed}, "
                f"num_past={s.num_past}, scenes={self.scenes!r})")


@DATASETS.register("synthetic", config=SyntheticConfig, presets=PRESETS,
                   summary="embedded synthetic LiDAR world: moving road users, clutter, ray-cast spinning LiDAR")
def build_synthetic(cfg: SyntheticConfig) -> SyntheticDataset:
    """Build the synthetic dataset from a validated config."""
    return SyntheticDataset.from_config(cfg)
