"""The motion input of a recurrent dense.onnx, computed on the host from two poses.

T(t-1 -> t) = inv(T_t) @ T_(t-1) is reduced to (r11, r12, r21, r22, tx, ty) and handed to the model
family's own `make_ego_map` (tp_plugin.models.motion), which normalises it and broadcasts it, with
the cell coordinates, over the memory grid (the grid of the hidden state). Computing it here keeps
Expand and Tile out of the DLA graph. A graph that takes ``motion_gates`` (the manifest's
``runtime.motion_gates``) gets the gate maps of its shift warp instead (tp_plugin.models.host_gates),
computed from the same normalised values and cell coordinates.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tp_plugin.data.transforms import reduce_to_2d
from tp_plugin.data.types import BevGrid
from tp_plugin.models.host_gates import HostGates

_MAPS: dict[BevGrid, np.ndarray] = {}  # the first map made on each memory grid (its coordinate channels)
_MOTION_CHANNELS = 6


def _normalised(transform6: np.ndarray) -> np.ndarray:
    """The six normalised transform values (6,) float32 of `normalise_transform6`, as the ego map holds them."""
    from tp_plugin.models.motion import normalise_transform6

    values: Any = normalise_transform6(transform6)
    return np.asarray(values.numpy() if hasattr(values, "numpy") else values, dtype=np.float32)[0]


def _base_map(memory_grid: BevGrid, transform6: np.ndarray) -> np.ndarray:
    """The model family's ego map of `transform6` (1, 6), made once per grid; later calls copy its coordinates."""
    from tp_plugin.models.motion import make_ego_map

    base = _MAPS.get(memory_grid)
    if base is None:
        out: Any = make_ego_map(transform6, memory_grid)
        arr = np.ascontiguousarray(out.numpy() if hasattr(out, "numpy") else out, dtype=np.float32)
        if arr.ndim == 4 and arr.shape[:2] == (1, 8):  # the layout of tp_plugin.models.motion.EGO_CHANNELS
            _MAPS[memory_grid] = arr.copy()
        return arr
    arr = base.copy()
    arr[0, :_MOTION_CHANNELS] = _normalised(transform6)[:, None, None]
    return arr


def ego_map(memory_grid: BevGrid, relative: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """The ego map (1, K, H, W) float32 of the relative transform T(t-1 -> t) (4x4) on the memory grid.

    The same numbers as `make_ego_map`: it is called once per memory grid; later maps copy its cell
    coordinate channels (which do not depend on the motion) and broadcast the six normalised transform
    values of `normalise_transform6` over the first channels, instead of building the whole map in torch.
    """
    arr = _base_map(memory_grid, reduce_to_2d(relative)[None])
    if arr.shape != tuple(shape):
        raise ValueError(f"make_ego_map gave {arr.shape} on the {memory_grid.nx} x {memory_grid.ny} memory grid, "
                         f"dense.onnx expects ego_map {tuple(shape)}")
    return arr


def motion_gates(spec: HostGates, memory_grid: BevGrid, relative: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """The gate maps (1, G, H, W) float32 of T(t-1 -> t) for a dense.onnx that takes ``motion_gates``.

    From the ego map's own values (its six normalised motion values and its coordinate channels, those of
    the map cached per memory grid), so the normalisation and the cell centres are the model family's own;
    no ego map is built per frame.
    """
    from tp_plugin.models.host_gates import gate_maps

    transform6 = reduce_to_2d(relative)[None]
    base = _MAPS.get(memory_grid)
    if base is None:  # the first frame on this grid builds (and caches) the map
        base = ego_map(memory_grid, relative, (1, 8, memory_grid.nx, memory_grid.ny))
    gates = gate_maps(spec, _normalised(transform6), base[0, _MOTION_CHANNELS, :, 0],
                      base[0, _MOTION_CHANNELS + 1, 0, :])
    if gates.shape != tuple(shape):
        raise ValueError(f"the manifest's motion_gates give {gates.shape} on the {memory_grid.nx} x {memory_grid.ny} "
                         f"memory grid, dense.onnx expects motion_gates {tuple(shape)}")
    return gates
