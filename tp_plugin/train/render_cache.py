"""An on-disk cache of ray-cast synthetic scans, so that training never waits on the ray caster.

Each scan is rendered once and written atomically (temp file + rename) under

    root/<key[:16]>/world.json                          the world config, for humans
    root/<key[:16]>/<split>/<index:07d>/frame.npz       keyframe boxes and their agent rows
    root/<key[:16]>/<split>/<index:07d>/scan_<back:02d>.npz
                                                        points, timestamp, pose, per-box point counts

`key` is the sha256 of the canonical JSON of the dataset config without `num_frames` (the length
does not change any scene), the crop margin and CACHE_FORMAT, so a cache is shared by every run
and every epoch over the same world, whatever its length.

Points are cropped at write time to the disc about the ego that holds the annotated region (x_range,
y_range) turned by any angle, grown by `margin` metres, each scan in its own ego frame: the models only
read the annotated region, a global rotation of the sample in training (augment.py) may bring any
azimuth into it, and the margin keeps what past scans of a moving ego, or a translated sample, show
there. Each scan keeps the beam (ring) index of its points, for beam subsampling. The per-box point
counts are taken before the crop, so they equal `SyntheticDataset.render`'s.

Boxes are stored for every road user whose centre lies in the crop disc, so a sample turned by any
angle, or shifted, has a box for every object its grid shows. `frame(..., boxes="region")` (the
default) returns those of the annotated region, as `SyntheticDataset.render` does; training asks for
`boxes="crop"`, augments, and keeps what then lies in the grid (batches.py).

Two DataLoader workers rendering the same scan both write the same bytes and the last rename wins;
a truncated or corrupt file is re-rendered with a warning.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import time
import warnings
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal, NamedTuple, TypeVar

import numpy as np

from tp_plugin.atomic import write_bytes_atomic, write_text_atomic
from tp_plugin.data.synthetic import Scene, SyntheticDataset
from tp_plugin.data.types import Boxes, Frame, Scan, dataset_index

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

CACHE_FORMAT = 4
"""Bumped whenever the file layout or content changes; part of the key, so old caches are not read.
2: the rotation-ready disc crop and the per-point beam index (the v2 world).
3: boxes annotated over the whole crop disc, not only the annotated region.
4: foliage the beam enters and buildings with windows (the generated scene kinds' props)."""

_BOX_FIELDS = ("center", "size", "yaw", "label", "track_id", "rows")
_SCAN_FIELDS = ("points", "timestamp", "pose", "counts", "beam")
_LOAD_ERRORS = (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile)
_T = TypeVar("_T")


class CachedFrame(NamedTuple):
    """A keyframe with its newest past scans, and per box its point count in each returned scan."""

    frame: Frame
    point_counts: np.ndarray | None  # (M, num_scans) int64: column 0 the keyframe, then newest past first;
    # None where the source does not count (a dataset read from disk)
    skipped: tuple[str, ...] = ()  # frames that could not be read and were replaced by this one


@dataclass
class CacheStats:
    """What the cache did in this process (each DataLoader worker keeps its own)."""

    hits: int = 0  # scans loaded from disk
    renders: int = 0  # scans ray-cast and written
    render_seconds: float = 0.0  # scene generation, ray-casting and writing
    load_seconds: float = 0.0  # reading cached files
    repaired: int = 0  # corrupt or truncated files that were re-rendered

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def world_config(dataset: SyntheticDataset) -> dict:
    """The dataset config that determines its scenes: everything but `num_frames`."""
    return {k: v for k, v in dataset.config.items() if k != "num_frames"}


def cache_key(dataset: SyntheticDataset, margin: float) -> str:
    """sha256 hex of the canonical JSON of the world config, the crop margin and CACHE_FORMAT."""
    payload = {"format": CACHE_FORMAT, "margin": float(margin), "world": world_config(dataset)}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def crop_radius(x_range: tuple[float, float], y_range: tuple[float, float], margin: float) -> float:
    """Radius of the disc about the ego that holds the x_range x y_range rectangle at any rotation, plus margin."""
    far_x = max(abs(x_range[0]), abs(x_range[1]))
    far_y = max(abs(y_range[0]), abs(y_range[1]))
    return float(math.hypot(far_x, far_y) + margin)


def _npz_bytes(**arrays: ArrayLike) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, allow_pickle=True, **arrays)  # numpy's default, named so no array can be taken for it
    return buf.getvalue()


def _read_npz(path: Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """All `names` from an npz file, fully read (a truncated member raises here, not later)."""
    with np.load(path, allow_pickle=False) as data:
        return {name: np.asarray(data[name]) for name in names}


class RenderCache:
    """Rendered scans of one synthetic world on disk; see the module docstring."""

    def __init__(self, dataset: SyntheticDataset, root: str | Path, margin: float = 40.0) -> None:
        if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a finite number of metres >= 0, got {margin!r}")
        self.dataset = dataset
        self.margin = float(margin)
        self.key = cache_key(dataset, self.margin)
        self.folder = Path(root) / self.key[:16]
        self.stats = CacheStats()
        self.radius = crop_radius(dataset.settings.x_range, dataset.settings.y_range, self.margin)
        self._write_world()

    def _write_world(self) -> None:
        path = self.folder / "world.json"
        if path.exists():
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        info = {"format": CACHE_FORMAT, "key": self.key, "margin": self.margin,
                "world": world_config(self.dataset)}
        write_text_atomic(path, json.dumps(info, indent=2, sort_keys=True) + "\n")

    # -- paths ----------------------------------------------------------------------------------
    def _checked_index(self, index: int) -> int:
        """The dataset's own index rules (negative counts from the end), so cache and dataset agree."""
        return dataset_index(index, len(self.dataset))

    def frame_dir(self, index: int) -> Path:
        """The folder of frame `index`."""
        return self.folder / self.dataset.settings.split / f"{self._checked_index(index):07d}"

    def scan_path(self, index: int, back: int) -> Path:
        """The file of the scan `back` scans before keyframe `index`."""
        return self.frame_dir(index) / f"scan_{back:02d}.npz"

    def _num_scans(self, num_scans: int) -> int:
        if isinstance(num_scans, bool) or not isinstance(num_scans, (int, np.integer)) or num_scans < 1:
            raise ValueError(f"num_scans must be a positive integer, got {num_scans!r}")
        return min(int(num_scans), self.dataset.settings.num_past + 1)

    # -- public API -----------------------------------------------------------------------------
    def frame(self, index: int, num_scans: int, boxes: Literal["region", "crop"] = "region") -> CachedFrame:
        """Keyframe `index` and its newest `num_scans - 1` past scans (capped at num_past), with the boxes
        of the annotated region (`boxes="region"`) or of the whole crop disc (`"crop"`).

        Renders and writes only what is missing. A box is ignored when it has no point in any of
        the returned scans, so with all 1 + num_past scans and the region's boxes this equals
        `dataset.render(index)` apart from the crop.
        """
        if boxes not in ("region", "crop"):
            raise ValueError(f"boxes must be 'region' or 'crop', got {boxes!r}")
        index = self._checked_index(index)
        n = self._num_scans(num_scans)
        loader = _FrameLoader(self, index)
        stored, rows = loader.boxes()
        scans, counts = [], np.zeros((len(rows), n), np.int64)
        for back in range(n):
            scan, counts[:, back] = loader.scan(back, rows)
            scans.append(scan)
        if boxes == "region":
            keep = np.flatnonzero(self.dataset.in_region(stored.center))
            stored, counts = stored.select(keep), counts[keep]
        stored.ignore = counts.sum(axis=1) == 0
        frame = Frame(key=scans[0], past=scans[1:], boxes=stored, frame_id=self.dataset.frame_id(index))
        return CachedFrame(frame, counts)

    def warm(self, indices: Iterable[int], num_scans: int,
             progress: Callable[[int, int], None] | None = None, workers: int = 0) -> None:
        """Render and write whatever is missing for `indices`; progress(done, total) after each frame.

        workers > 0 renders the frames in that many DataLoader worker processes (progress still comes
        from this process); 0 renders them here, one after the other.
        """
        todo = [self._checked_index(i) for i in indices]
        n = self._num_scans(num_scans)
        done_frames: Iterable[int]
        if workers > 0 and todo:
            from torch.utils.data import DataLoader

            # a map-style dataset (len and getitem), which DataLoader takes; torch annotates it as a Dataset
            done_frames = DataLoader(_WarmFrames(self, todo, n), batch_size=None,  # type: ignore[arg-type]
                                     num_workers=workers, collate_fn=_identity)
        else:
            done_frames = (self._warm_frame(index, n) for index in todo)
        for done, _ in enumerate(done_frames, start=1):
            if progress is not None:
                progress(done, len(todo))

    def _warm_frame(self, index: int, num_scans: int) -> int:
        """Render and write the missing files of one frame (its boxes and its first `num_scans` scans)."""
        loader = _FrameLoader(self, index)
        missing = [back for back in range(num_scans) if not loader.scan_path(back).exists()]
        if missing or not loader.frame_path.exists():
            _, rows = loader.boxes()
            for back in missing:
                loader.scan(back, rows)
        return index

    # -- rendering ------------------------------------------------------------------------------
    def _crop(self, scan: Scan) -> Scan:
        x, y = scan.points[:, 0].astype(np.float64), scan.points[:, 1].astype(np.float64)
        keep = np.flatnonzero(x * x + y * y <= self.radius**2)
        beam = None if scan.beam is None else scan.beam[keep]
        return Scan(np.ascontiguousarray(scan.points[keep]), scan.timestamp, scan.pose, beam)

    def _render_scan(self, scene: Scene, back: int, rows: np.ndarray) -> tuple[Scan, np.ndarray]:
        scan, owner = self.dataset.scan(scene, back)
        per_agent = np.bincount(owner[owner >= 0], minlength=len(scene.agents))
        return self._crop(scan), per_agent[rows].astype(np.int64)

    def __repr__(self) -> str:
        return f"RenderCache({self.folder}, margin={self.margin:g})"


class _WarmFrames:
    """Map-style dataset whose item i renders frame todo[i] into the cache (for `RenderCache.warm` workers)."""

    def __init__(self, cache: RenderCache, todo: list[int], num_scans: int) -> None:
        self.cache, self.todo, self.num_scans = cache, todo, num_scans

    def __len__(self) -> int:
        return len(self.todo)

    def __getitem__(self, i: int) -> int:
        return self.cache._warm_frame(self.todo[i], self.num_scans)


def _identity(item: _T) -> _T:
    return item


class _FrameLoader:
    """Reads or renders the files of one frame, generating its scene at most once."""

    def __init__(self, cache: RenderCache, index: int) -> None:
        self.cache = cache
        self.index = index
        self.dir = cache.frame_dir(index)
        self.frame_path = self.dir / "frame.npz"
        self._scene: Scene | None = None

    def scan_path(self, back: int) -> Path:
        return self.dir / f"scan_{back:02d}.npz"

    def scene(self) -> Scene:
        if self._scene is None:
            self._scene = self.cache.dataset.scene(self.index)
        return self._scene

    def _load(self, path: Path, names: tuple[str, ...],
              valid: Callable[[dict[str, np.ndarray]], bool]) -> dict[str, np.ndarray] | None:
        """The arrays of `path`; None when it is missing, or (with a warning) unreadable or malformed."""
        if not path.exists():
            return None
        start = time.perf_counter()
        try:
            data = _read_npz(path, names)
            problem = None if valid(data) else "arrays of the wrong shape"
        except _LOAD_ERRORS as err:
            problem = f"{type(err).__name__}: {err}"
        self.cache.stats.load_seconds += time.perf_counter() - start
        if problem is None:
            return data
        warnings.warn(f"render cache: re-rendering unreadable {path} ({problem})", RuntimeWarning, stacklevel=2)
        self.cache.stats.repaired += 1
        return None

    def _write(self, path: Path, **arrays: ArrayLike) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(path, _npz_bytes(**arrays))

    def boxes(self) -> tuple[Boxes, np.ndarray]:
        """The keyframe boxes (ignore flags not set) and their agent rows, from frame.npz or rendered."""
        data = self._load(self.frame_path, _BOX_FIELDS, _valid_boxes)
        if data is not None:
            boxes = Boxes(data["center"], data["size"], data["yaw"], data["label"], track_id=data["track_id"])
            return boxes, data["rows"].astype(np.int64)
        start = time.perf_counter()
        boxes, rows = self.cache.dataset._annotated(self.scene(), 0.0, radius=self.cache.radius)
        rows = rows.astype(np.int64)
        self._write(self.frame_path, center=boxes.center, size=boxes.size, yaw=boxes.yaw, label=boxes.label,
                    track_id=boxes.track_id, rows=rows)
        self.cache.stats.render_seconds += time.perf_counter() - start
        return boxes, rows

    def scan(self, back: int, rows: np.ndarray) -> tuple[Scan, np.ndarray]:
        """The scan `back` scans before the keyframe and its per-box point counts, from disk or rendered."""
        path = self.scan_path(back)
        data = self._load(path, _SCAN_FIELDS, lambda d: _valid_scan(d, len(rows)))
        if data is not None:
            self.cache.stats.hits += 1
            beam = data["beam"] if len(data["beam"]) == len(data["points"]) else None  # (0,): not known
            scan = Scan(data["points"], float(data["timestamp"]), data["pose"], beam)
            return scan, data["counts"].astype(np.int64)
        start = time.perf_counter()
        scan, counts = self.cache._render_scan(self.scene(), back, rows)
        beam = np.zeros(0, np.int16) if scan.beam is None else scan.beam
        self._write(path, points=scan.points, timestamp=np.float64(scan.timestamp), pose=scan.pose,
                    counts=counts, beam=beam)
        self.cache.stats.renders += 1
        self.cache.stats.render_seconds += time.perf_counter() - start
        return scan, counts


def _valid_boxes(data: dict[str, np.ndarray]) -> bool:
    """Whether loaded box arrays describe M boxes consistently."""
    m = len(data["rows"])
    return (data["center"].shape == (m, 3) and data["size"].shape == (m, 3) and data["rows"].ndim == 1
            and all(data[k].shape == (m,) for k in ("yaw", "label", "track_id")))


def _valid_scan(data: dict[str, np.ndarray], num_boxes: int) -> bool:
    """Whether loaded scan arrays have the shapes a scan of a frame with `num_boxes` boxes must have."""
    points = data["points"]
    return (points.ndim == 2 and points.shape[1] >= 4 and data["pose"].shape == (4, 4)
            and data["timestamp"].shape == () and data["counts"].shape == (num_boxes,)
            and data["beam"].shape in ((0,), (len(points),)))
