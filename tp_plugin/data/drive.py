"""A recorded drive in the simplest format there is: a folder of .npy scans plus poses.jsonl.

    FOLDER/000123.npy   float32 (N, 4): x, y, z, intensity (N, >4 allowed: the first 4 columns are used)
    FOLDER/poses.jsonl  one line per scan, in time order:
                        {"file": "000123.npy", "timestamp": seconds, "pose": 4x4 world from ego}

Scans recorded in a sensor frame are moved into the ego frame with an extrinsic (ego <- sensor):
a mount height (a roof LiDAR's ground sits near z = -2 m) or a full 4x4. With an extrinsic the poses
are read as world <- sensor (what LiDAR odometry gives) and turned into world <- ego, unless
`pose_frame="ego"` says they already are. Problems are collected as DriveIssue(name, message) and
never stop the rest of the drive: a bad line or file is skipped, a time gap is flagged, and the scan
after a dropped scan (a bad or missing pose line, an unusable file) starts a new sequence.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .types import Scan

POSES_FILE = "poses.jsonl"
NPY_MAGIC = b"\x93NUMPY"
# 100,000 km: no pose of a vehicle on Earth is further from its origin (UTM and ECEF stay below 1e7 m).
MAX_POSE_TRANSLATION_M = 1e8
_FILE_FIELD = re.compile(r'"file"\s*:\s*"([^"\\/]+\.npy)"')  # a scan's name in a line that is not JSON


class DriveError(ValueError):
    """The drive as a whole cannot be read (no folder, no poses.jsonl, no usable scan line)."""


class ScanFileError(ValueError):
    """One scan file cannot be used; `name` is the file, `reason` what is wrong."""

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason


@dataclass(frozen=True)
class DriveIssue:
    """One problem, named by the file (or poses.jsonl:LINE) it concerns."""

    name: str
    message: str

    def __str__(self) -> str:
        return f"{self.name}: {self.message}"


@dataclass(frozen=True)
class DriveEntry:
    """A usable pose line: the scan file, its timestamp and its world <- ego pose."""

    name: str
    path: Path
    timestamp: float
    pose: np.ndarray
    after_gap: bool  # a time gap before it, or a dropped scan (a bad or missing pose line) just before it


@dataclass(frozen=True)
class DriveScan:
    """A loaded scan of the drive, with its file name (the frame id is its stem)."""

    index: int
    name: str
    scan: Scan
    after_gap: bool

    @property
    def frame_id(self) -> str:
        return Path(self.name).stem


def sensor_extrinsic(height: float) -> np.ndarray:
    """ego <- sensor for a sensor mounted `height` metres above the ego origin (on the ground)."""
    if not math.isfinite(height):
        raise ValueError(f"sensor height must be a finite number of metres, got {height!r}")
    if height < 0:
        raise ValueError(f"sensor height is the mount height above the ground and cannot be negative, "
                         f"got {height:g} (a roof LiDAR sits at about 1.8 m)")
    e = np.eye(4)
    e[2, 3] = float(height)
    return e


def check_rigid(matrix: object, what: str, tol: float = 1e-3) -> np.ndarray:
    """A 4x4 rigid transform as float64, or ValueError saying what is wrong with it."""
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a 4x4 matrix of numbers") from None
    if m.shape != (4, 4):
        raise ValueError(f"{what} must be 4x4, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError(f"{what} has non-finite entries")
    far = float(np.abs(m[:3, 3]).max())
    if far > MAX_POSE_TRANSLATION_M:
        raise ValueError(f"{what} has a translation of {far:.3g} m, beyond {MAX_POSE_TRANSLATION_M:.0e} m "
                         "(no position on Earth)")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise ValueError(f"{what} must have a last row of 0 0 0 1, got {m[3].tolist()}")
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=tol) or np.linalg.det(r) < 0:
        raise ValueError(f"{what} does not have a rotation in its upper-left 3x3")
    return m


def load_extrinsic(path: str | os.PathLike[str]) -> np.ndarray:
    """An ego <- sensor 4x4 from a JSON file: a nested list, or {"extrinsic": nested list}."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if isinstance(data, dict):
        data = data.get("extrinsic")
    return check_rigid(data, f"{path}: extrinsic")


def estimate_ground_z(points: np.ndarray, near: float = 3.0, far: float = 30.0, bin_size: float = 0.05) -> float:
    """Height of the dominant horizontal surface below the sensor near the vehicle (the road).

    The lowest dense peak of z among points between `near` and `far` metres (horizontal range).
    """
    pts = np.asarray(points)
    r = np.hypot(pts[:, 0], pts[:, 1])
    z = pts[(r > near) & (r < far), 2]
    z = z[np.isfinite(z)]
    if len(z) < 100:
        raise ValueError(f"too few points ({len(z)}) between {near} and {far} m to find the ground")
    lo, hi = np.percentile(z, 0.5), np.percentile(z, 60)
    bins = np.arange(lo, hi + bin_size, bin_size)
    if len(bins) < 2:
        return float(np.median(z))
    hist, edges = np.histogram(z, bins=bins)
    k = int(np.argmax(hist))
    sel = z[(z >= edges[k] - bin_size) & (z < edges[k + 1] + bin_size)]
    return float(np.median(sel))


def read_npy(path: Path, name: str) -> np.ndarray:
    """The array in a .npy file; ScanFileError (in plain words) for anything else. Never unpickles."""
    try:
        with path.open("rb") as fh:
            head = fh.read(len(NPY_MAGIC))
            if head != NPY_MAGIC:
                raise ScanFileError(name, f"not a readable .npy array: {_not_npy(head)}")
            fh.seek(0)
            version = np.lib.format.read_magic(fh)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, _, dtype = read_header(fh)
    except ScanFileError:
        raise
    except FileNotFoundError:
        raise ScanFileError(name, "file is missing") from None
    except OSError as exc:
        raise ScanFileError(name, f"cannot read it ({exc.strerror or exc})") from None
    except Exception:  # numpy's header parser raises ValueError, SyntaxError or tokenize's TokenError on junk
        raise ScanFileError(name, "not a readable .npy array: its .npy header is damaged") from None
    if dtype.hasobject:
        raise ScanFileError(name, "not a readable .npy array: it holds Python objects, which are never loaded "
                                  "(save the points as a float32 (N, 4) array)")
    try:
        return np.asarray(np.load(path, allow_pickle=False))
    except (OSError, ValueError, EOFError):
        raise ScanFileError(name, f"not a readable .npy array: the file is cut short or damaged (its header "
                                  f"promises {dtype} {shape})") from None


def _not_npy(head: bytes) -> str:
    """What a file that lacks the .npy header is instead, from its first bytes."""
    if not head:
        return "the file is empty"
    if head.startswith(b"PK"):
        return "a zip archive (.npz?), not a single .npy array"
    if head.startswith(b"\x80"):
        return "a Python pickle, which is never loaded"
    return "it does not start with the .npy header (write scans with numpy.save)"


class RecordedDrive:
    """Index of a drive folder; scans load lazily, in time order, skipping and reporting bad ones."""

    def __init__(
        self,
        folder: str | os.PathLike[str],
        *,
        sensor_height: float | None = None,
        extrinsic: np.ndarray | None = None,
        pose_frame: Literal["sensor", "ego"] = "sensor",
        gap_factor: float = 1.5,
    ) -> None:
        self.folder = Path(folder)
        if sensor_height is not None and extrinsic is not None:
            raise ValueError("give a sensor height or an extrinsic, not both")
        if pose_frame not in ("sensor", "ego"):
            raise ValueError(f"pose_frame must be 'sensor' or 'ego', got {pose_frame!r}")
        if not gap_factor > 1.0:
            raise ValueError(f"gap_factor must be > 1, got {gap_factor!r}")
        if sensor_height is not None:
            extrinsic = sensor_extrinsic(sensor_height)
        self.extrinsic = None if extrinsic is None else check_rigid(extrinsic, "extrinsic")
        self.pose_frame = pose_frame
        self.issues: list[DriveIssue] = []
        self._skipped: set[str] = set()  # scans named by a skipped line: that line's report is the one message
        if not self.folder.is_dir():
            raise DriveError(f"{self.folder}: not a folder")
        poses = self.folder / POSES_FILE
        if not poses.is_file():
            raise DriveError(f"{self.folder}: no {POSES_FILE} (one line per scan: file, timestamp, pose)")
        self.entries = self._index(poses, gap_factor)
        self.index_issues = list(self.issues)
        if not self.entries:
            detail = f"; first problem: {self.issues[0]}" if self.issues else ""
            raise DriveError(f"{poses}: no usable scan line{detail}")

    def __len__(self) -> int:
        return len(self.entries)

    def _report(self, name: str, message: str) -> None:
        self.issues.append(DriveIssue(name, message))

    # -- poses.jsonl ------------------------------------------------------------------------------
    def _index(self, poses: Path, gap_factor: float) -> list[DriveEntry]:
        rows: list[tuple[str, float, np.ndarray, bool]] = []  # name, stamp, pose, a scan dropped just before
        seen: set[str] = set()
        dropped = False
        try:
            lines = poses.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise DriveError(f"{poses}: cannot read ({exc})") from None
        for number, line in enumerate(lines, start=1):
            where = f"{POSES_FILE}:{number}"
            if not line.strip():
                continue
            row = self._parse(line, where)
            if row is None:
                dropped = True
                continue
            name, stamp, pose = row
            if name in seen:
                self._report(where, f"{name} is listed twice; the later line is skipped")
                continue
            if rows and not stamp > rows[-1][1]:
                self._report(where, f"timestamp {stamp} of {name} is not after {rows[-1][1]} "
                                    f"({rows[-1][0]}); line skipped")
                self._skipped.add(name)
                dropped = True
                continue
            seen.add(name)
            rows.append((name, stamp, pose, dropped))
            dropped = False
        self._unlisted(rows, seen)
        stamps = np.array([r[1] for r in rows])
        period = float(np.median(np.diff(stamps))) if len(rows) > 1 else math.inf
        entries = []
        for k, (name, stamp, pose, after_drop) in enumerate(rows):
            gap = k > 0 and stamp - rows[k - 1][1] > gap_factor * period
            if gap:
                self._report(name, f"time gap of {stamp - rows[k - 1][1]:.3f} s after {rows[k - 1][0]} "
                                   f"(scan period {period:.3f} s)")
            entries.append(DriveEntry(name, self.folder / name, stamp, self._ego_pose(pose),
                                      gap or (k > 0 and after_drop)))
        return entries

    def _unlisted(self, rows: list[tuple[str, float, np.ndarray, bool]], seen: set[str]) -> None:
        """Report the .npy files no line names; where the names sort in time order, mark the scan after one."""
        names = [r[0] for r in rows]
        in_order = names == sorted(names)
        for path in sorted(self.folder.glob("*.npy")):
            if path.name in seen or path.name in self._skipped:
                continue
            self._report(path.name, f"has no line in {POSES_FILE}; not used")
            after = next((k for k, n in enumerate(names) if n > path.name), None) if in_order else None
            if after is not None:
                rows[after] = (*rows[after][:3], True)

    def _parse(self, line: str, where: str) -> tuple[str, float, np.ndarray] | None:
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            named = _FILE_FIELD.search(line)
            scan = ""
            if named is not None:
                self._skipped.add(named.group(1))
                scan = f" ({named.group(1)} not used)"
            self._report(where, f"not valid JSON ({exc.msg} at column {exc.colno}); line skipped{scan}")
            return None
        if not isinstance(obj, dict):
            self._report(where, f"expected a JSON object, got {type(obj).__name__}; line skipped")
            return None
        if isinstance(obj.get("file"), str):
            self._skipped.add(obj["file"])  # if this line is skipped, it is the one report of that scan
        missing = [k for k in ("file", "timestamp", "pose") if k not in obj]
        if missing:
            scan = f" ({obj['file']} not used)" if isinstance(obj.get("file"), str) else ""
            self._report(where, f"missing key(s) {', '.join(missing)}; line skipped{scan}")
            return None
        name = obj["file"]
        if not isinstance(name, str) or not name.endswith(".npy") or Path(name).name != name:
            self._report(where, f"'file' must be a .npy file name in the folder, got {name!r}; line skipped")
            return None
        stamp = obj["timestamp"]
        if isinstance(stamp, bool) or not isinstance(stamp, (int, float)) or not math.isfinite(stamp):
            self._report(name, f"timestamp must be a finite number of seconds, got {stamp!r}; skipped")
            return None
        try:
            pose = check_rigid(obj["pose"], "pose")
        except ValueError as exc:
            self._report(name, f"{exc}; skipped")
            return None
        return name, float(stamp), pose

    def _ego_pose(self, pose: np.ndarray) -> np.ndarray:
        if self.extrinsic is None or self.pose_frame == "ego":
            return pose
        return pose @ np.linalg.inv(self.extrinsic)  # world <- sensor <- ego

    # -- scans --------------------------------------------------------------------------------------
    def load(self, index: int) -> Scan:
        """Scan `index` in the ego frame; ScanFileError naming the file when it cannot be used."""
        entry = self.entries[index]
        arr = read_npy(entry.path, entry.name)
        if arr.ndim != 2 or arr.shape[1] < 4:
            raise ScanFileError(entry.name, f"expected an (N, 4) array of x, y, z, intensity, got shape {arr.shape}")
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise ScanFileError(entry.name, f"expected numbers, got dtype {arr.dtype}")
        if len(arr) == 0:
            raise ScanFileError(entry.name, "holds no points")
        pts = np.asarray(arr[:, :4], dtype=np.float32)
        values_finite = np.isfinite(pts)
        if not values_finite.all():  # one flat test first: the row test (a reduction over 4 columns) is 20x it
            finite = values_finite.all(axis=1)
            if not finite.any():
                raise ScanFileError(entry.name, f"all {len(pts)} points have NaN or inf coordinates")
            self._report(entry.name, f"{int((~finite).sum())} points with NaN or inf dropped")
            pts = pts[finite]
        if self.extrinsic is not None:
            e = self.extrinsic
            xyz = pts[:, :3].astype(np.float64) @ e[:3, :3].T + e[:3, 3]
            pts = np.concatenate([xyz.astype(np.float32), pts[:, 3:4]], axis=1)
        return Scan(pts, entry.timestamp, entry.pose)

    def scans(self, on_issue: Callable[[DriveIssue], None] | None = None) -> Iterator[DriveScan]:
        """Every usable scan in time order. Bad files are reported (issues, on_issue) and skipped;
        a scan after a skipped one or a time gap has after_gap set. on_issue first gets the problems
        found while indexing, then each new one as it happens."""
        if on_issue is not None:
            for issue in self.index_issues:
                on_issue(issue)
        gap = False
        for k, entry in enumerate(self.entries):
            before = len(self.issues)
            try:
                scan = self.load(k)
            except ScanFileError as exc:
                self._report(exc.name, exc.reason + "; skipped")
                gap = True
            else:
                yield DriveScan(k, entry.name, scan, gap or entry.after_gap)
                gap = False
            if on_issue is not None:
                for issue in self.issues[before:]:
                    on_issue(issue)
