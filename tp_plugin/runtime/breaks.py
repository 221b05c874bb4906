"""Sequence breaks: when the streaming state must be dropped instead of carried to the next scan.

A recurrent detector's hidden state only means something if the previous scan is the scan just
before this one, in a nearby pose. The stream is broken (and the state reset) when:

- the first scan arrives, or `reset()` was called;
- time does not move forward, or moves by more than `max_time_gap_s`;
- the ego pose moves by more than `max_translation_m` or turns by more than `max_rotation_rad`
  between consecutive scans (a relocalization jump, or a different drive);
- a pose is not a finite rigid transform, or lies further than MAX_POSE_TRANSLATION_M from the
  world origin (no position on Earth; the relative transform would overflow).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from registry import ConfigModel
from tp_plugin.data.drive import MAX_POSE_TRANSLATION_M
from tp_plugin.data.types import Scan


class BreakPolicy(ConfigModel):
    """Thresholds that decide a sequence break between two consecutive scans."""

    max_time_gap_s: float = Field(0.5, gt=0.0, description="largest time step carried over (10 Hz is 0.1 s)")
    max_translation_m: float = Field(
        10.0, gt=0.0, description="largest ego displacement between consecutive scans (40 m/s at 4 Hz)")
    max_rotation_rad: float = Field(0.5, gt=0.0, description="largest heading change between consecutive scans")


def rigid_error(pose: np.ndarray) -> float:
    """How far a 4x4 pose is from a rigid transform: max |R^T R - I| and last-row deviation; inf if not finite."""
    if not np.all(np.isfinite(pose)):
        return math.inf
    rot = pose[:3, :3]
    ortho = np.abs(rot.T @ rot - np.eye(3)).max()
    last_row = np.abs(pose[3] - np.array([0.0, 0.0, 0.0, 1.0])).max()
    return float(max(ortho, last_row))


def pose_problem(pose: np.ndarray) -> str | None:
    """Why a world <- ego pose cannot be used (a short phrase), or None when it can."""
    if rigid_error(pose) > 1e-3:
        return "pose is not a rigid transform"
    far = float(np.abs(pose[:3, 3]).max())
    if far > MAX_POSE_TRANSLATION_M:
        return f"pose translation {far:.3g} m is beyond {MAX_POSE_TRANSLATION_M:.0e} m"
    return None


def sequence_break(prev: Scan | None, scan: Scan, policy: BreakPolicy) -> str | None:
    """Why the state cannot be carried from prev to scan (a short phrase), or None when it can."""
    problem = pose_problem(scan.pose)
    if problem is not None:
        return problem
    if prev is None:
        return "start of stream"
    dt = float(scan.timestamp) - float(prev.timestamp)
    if not math.isfinite(dt) or dt <= 0.0:
        return f"time does not advance ({dt:+.3f} s)"
    if dt > policy.max_time_gap_s:
        return f"time gap {dt:.3f} s > {policy.max_time_gap_s:g} s"
    rel = np.linalg.inv(scan.pose) @ prev.pose
    shift = float(np.linalg.norm(rel[:3, 3]))
    if shift > policy.max_translation_m:
        return f"pose jump {shift:.2f} m > {policy.max_translation_m:g} m"
    cos_angle = np.clip((np.trace(rel[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos_angle))
    if angle > policy.max_rotation_rad:
        return f"pose jump {angle:.3f} rad > {policy.max_rotation_rad:g} rad"
    return None
