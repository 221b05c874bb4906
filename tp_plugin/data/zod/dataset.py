"""ZOD Frames as a map-style dataset of annotated keyframes, read through the official devkit.

`ds[i]` is the same `Frame` the synthetic world yields: the keyframe sweep and up to `num_past`
sweeps before it, chosen by timestamp (newest first); points in the ego frame (x forward, y left,
z up; moved from the LiDAR frame with the frame's calibration), intensity in [0, 1]; each scan's
pose is world <- ego from the frame's `ego_motion.json` at the sweep's time, so the relative
transforms between scans are the devkit's scan-wise motion compensation; timestamps are seconds
relative to the keyframe. Boxes are the keyframe's object annotations in the ego frame (see
ZodConfig for classes and ignore flags). Frames are the devkit's train or val split, sorted by id.

A frame that cannot be read raises `ZodFrameError` (a `FrameError`) naming the frame id and the
file; training skips it and counts it, `tp eval` skips it with a note.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from registry import to_dict
from tp_plugin.registries import DATASETS

from ..types import Boxes, Frame, FrameError, Scan, dataset_index
from .config import PRESETS, ZodConfig
from .convert import ObjectCounts, convert_objects, key_and_past, lidar_points_to_ego

_READ_ERRORS = (OSError, EOFError, ValueError, KeyError, IndexError, TypeError, AssertionError)


class ZodError(ValueError):
    """The dataset as a whole cannot be opened (no root, no index of that version, no devkit)."""


class ZodFrameError(FrameError):
    """One ZOD frame cannot be read (a missing sweep, a corrupt file, poses that do not cover a sweep)."""


def _open_devkit(root: Path, version: str) -> Any:
    """The devkit's ZodFrames over `root`, with one-line errors for the usual mistakes."""
    if not root.is_dir():
        raise ZodError(f"ZOD root {root}: no such folder (set root to the folder holding "
                       "trainval-frames-<version>.json and single_frames/)")
    try:
        from zod import ZodFrames
        from zod.constants import FRAMES, TRAINVAL_FILES
    except ImportError as exc:
        raise ZodError(f"the ZOD devkit is not installed or does not import ({exc}); "
                       "pip install 'tp-plugin[zod]' (it pins dataclass-wizard<1)") from None
    index = root / TRAINVAL_FILES[FRAMES][version]
    if not index.is_file():
        found = sorted(p.name for p in root.glob("trainval-frames-*.json"))
        hint = f"; found {', '.join(found)}: set version accordingly" if found else ""
        raise ZodError(f"ZOD root {root}: no {index.name} for version {version!r}{hint}")
    try:
        return ZodFrames(str(root), version=version, mp=version == "full")
    except _READ_ERRORS as exc:
        raise ZodError(f"{index}: cannot read the ZOD index ({type(exc).__name__}: {exc})") from None


class ZodDataset:
    """Annotated keyframes of ZOD Frames; see the module docstring."""

    def __init__(self, cfg: ZodConfig) -> None:
        self.settings = cfg
        self.config = {"type": "zod", **to_dict(cfg)}
        self.root = Path(cfg.root).expanduser()
        self._zod = _open_devkit(self.root, cfg.version)
        ids = sorted(self._zod.get_split(cfg.split))
        if not ids:
            raise ZodError(f"ZOD root {self.root} ({cfg.version}): the {cfg.split} split has no frame")
        self.ids = ids[: cfg.num_frames] if cfg.num_frames is not None else ids
        self.stats = ObjectCounts()

    @classmethod
    def from_config(cls, cfg: ZodConfig) -> ZodDataset:
        return cls(cfg)

    # -- indexing -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.ids)

    def _index(self, index: int) -> int:
        return dataset_index(index, len(self))

    def frame_id(self, index: int) -> str:
        """The ZOD frame id (six digits) of a dataset index."""
        return str(self.ids[self._index(index)])

    def __getitem__(self, index: int) -> Frame:
        return self.frame(index)

    # -- reading ----------------------------------------------------------------------------------
    def frame(self, index: int, num_scans: int | None = None) -> Frame:
        """Frame `index` with its keyframe and the newest `num_scans - 1` past sweeps (at most num_past)."""
        fid = self.frame_id(index)
        n_past = self.settings.num_past if num_scans is None else max(0, min(int(num_scans) - 1,
                                                                                self.settings.num_past))
        zframe = self._zod[fid]
        calibration = self._read(fid, "calibration", lambda: zframe.calibration, zframe.info.calibration_path)
        ego_motion = self._read(fid, "ego motion", lambda: zframe.ego_motion, zframe.info.ego_motion_path)
        ego_from_lidar = np.asarray(self._lidar_extrinsics(fid, calibration, zframe), np.float64)
        sweeps = self._read(fid, "LiDAR sweep list", lambda: zframe.info.get_lidar_frames(),
                            str(self.root / "trainval-frames-*.json"))
        if not sweeps:
            raise ZodFrameError(fid, "the frame lists no LiDAR sweep")
        key = zframe.info.get_key_lidar_frame()
        chosen = key_and_past(sweeps, key, n_past)
        data = [self._read(fid, "sweep", lambda s=s: s.read(remove_ego_lidar_returns=self.settings.remove_ego_returns),
                           s.filepath) for s in chosen]
        times = np.array([d.core_timestamp for d in data], np.float64)
        poses = self._poses(fid, ego_motion, times, zframe.info.ego_motion_path)
        scans = [Scan(lidar_points_to_ego(d.points, d.intensity, ego_from_lidar), float(t - times[0]), pose)
                 for d, t, pose in zip(data, times, poses, strict=True)]
        boxes = self._boxes(fid, zframe, calibration)
        return Frame(key=scans[0], past=scans[1:], boxes=boxes, frame_id=fid)

    def _read(self, fid: str, what: str, read: Any, path: str) -> Any:
        try:
            return read()
        except FileNotFoundError:
            raise ZodFrameError(fid, f"{what} file is missing", path) from None
        except _READ_ERRORS as exc:
            reason = f"{type(exc).__name__}: {_short(exc)}"
            if "allow_pickle" in str(exc):  # numpy's words for a file that is no plain array
                reason = "not a plain .npy array (pickled or object data)"
            raise ZodFrameError(fid, f"cannot read the {what} ({reason})", path) from None

    def _lidar_extrinsics(self, fid: str, calibration: Any, zframe: Any) -> np.ndarray:
        from zod.constants import Lidar

        matrix = np.asarray(calibration.lidars[Lidar.VELODYNE].extrinsics.transform, np.float64)
        if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
            raise ZodFrameError(fid, "the LiDAR extrinsics are not a finite 4x4 matrix", zframe.info.calibration_path)
        return matrix

    def _poses(self, fid: str, ego_motion: Any, times: np.ndarray, path: str) -> np.ndarray:
        stamps = np.asarray(ego_motion.timestamps, np.float64)
        if stamps.size == 0 or times.min() < stamps.min() or times.max() > stamps.max():
            span = f"[{stamps.min():.3f}, {stamps.max():.3f}]" if stamps.size else "nothing"
            raise ZodFrameError(fid, f"the ego motion covers {span}, not every sweep time in "
                                f"[{times.min():.3f}, {times.max():.3f}]", path)
        poses = np.asarray(ego_motion.get_poses(times), np.float64).reshape(len(times), 4, 4)
        if not np.isfinite(poses).all():
            raise ZodFrameError(fid, "the ego motion has non-finite poses", path)
        return poses

    def _boxes(self, fid: str, zframe: Any, calibration: Any) -> Boxes:
        from zod.constants import AnnotationProject

        project = AnnotationProject.OBJECT_DETECTION
        if project not in zframe.info.annotations:
            raise ZodFrameError(fid, "the frame has no object_detection annotation")
        path = zframe.info.annotations[project].filepath
        objects = self._read(fid, "object annotation", lambda: zframe.get_annotation(project), path)
        try:
            boxes, counts = convert_objects(objects, calibration, self.settings)
        except ValueError as exc:
            raise ZodFrameError(fid, str(exc), path) from None
        self.stats.add(counts)
        return boxes

    def __repr__(self) -> str:
        s = self.settings
        return f"ZodDataset({len(self)} frames, {s.version} {s.split}, num_past={s.num_past}, root={str(self.root)!r})"


def _short(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 160 else text[:157] + "..."


@DATASETS.register("zod", config=ZodConfig, presets=PRESETS,
                   summary="Zenseact Open Dataset (ZOD Frames) through the official devkit: keyframe + 10 past sweeps")
def build_zod(cfg: ZodConfig) -> ZodDataset:
    """Build the ZOD dataset from a validated config (opens the devkit's index)."""
    return ZodDataset.from_config(cfg)


__all__ = ["ZodDataset", "ZodError", "ZodFrameError", "build_zod"]
