"""Rigid transforms between ego frames (the paper's section 3.5)."""

from __future__ import annotations

import numpy as np


def relative_transform(pose_now: np.ndarray, pose_prev: np.ndarray) -> np.ndarray:
    """T(t-1 -> t) = inv(T_t) @ T_(t-1): maps points in the previous ego frame into the current one."""
    pose_now = np.asarray(pose_now, dtype=np.float64)
    pose_prev = np.asarray(pose_prev, dtype=np.float64)
    if pose_now.shape != (4, 4) or pose_prev.shape != (4, 4):
        raise ValueError(f"poses must be (4, 4), got {pose_now.shape} and {pose_prev.shape}")
    return np.linalg.inv(pose_now) @ pose_prev


def reduce_to_2d(transform: np.ndarray) -> np.ndarray:
    """The six BEV values (r11, r12, r21, r22, tx, ty) of a 4x4 transform, float32."""
    t = np.asarray(transform, dtype=np.float64)
    if t.shape[-2:] != (4, 4):
        raise ValueError(f"transform must be (..., 4, 4), got {t.shape}")
    out = np.stack([t[..., 0, 0], t[..., 0, 1], t[..., 1, 0], t[..., 1, 1], t[..., 0, 3], t[..., 1, 3]], -1)
    return out.astype(np.float32)


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to the xyz columns of (N, D) points; other columns are kept."""
    out = np.array(points, dtype=np.float32, copy=True)
    t = np.asarray(transform, dtype=np.float64)
    xyz = out[:, :3].astype(np.float64)
    # one column at a time rather than `xyz @ R.T`: an (N, 3) x (3, 3) product goes to the BLAS, whose threads
    # fight the trainer's torch threads from inside a DataLoader worker (7x slower on 2 busy cores)
    for i in range(3):
        out[:, i] = xyz[:, 0] * t[i, 0] + xyz[:, 1] * t[i, 1] + xyz[:, 2] * t[i, 2] + t[i, 3]
    return out


def pose_from_xy_yaw(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    """A 4x4 pose with a rotation about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = [x, y, z]
    return pose
