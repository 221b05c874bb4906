"""The `ego_map` input of a recurrent dense.onnx, computed on the host from two poses.

T(t-1 -> t) = inv(T_t) @ T_(t-1) is reduced to (r11, r12, r21, r22, tx, ty) and handed to the model
family's own `make_ego_map` (tp_plugin.models.motion), which normalises it and broadcasts it, with
the cell coordinates, over the memory grid (the grid of the hidden state). Computing it here keeps
Expand and Tile out of the DLA graph.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tp_plugin.data.transforms import reduce_to_2d
from tp_plugin.data.types import BevGrid

_MAPS: dict[BevGrid, np.ndarray] = {}  # the first map made on each memory grid (its coordinate channels)
_MOTION_CHANNELS = 6


def ego_map(memory_grid: BevGrid, relative: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """The ego map (1, K, H, W) float32 of the relative transform T(t-1 -> t) (4x4) on the memory grid.

    The same numbers as `make_ego_map`: it is called once per memory grid; later maps copy its cell
    coordinate channels (which do not depend on the motion) and broadcast the six normalised transform
    values of `normalise_transform6` over the first channels, instead of building the whole map in torch.
    """
    from tp_plugin.models.motion import make_ego_map, normalise_transform6

    transform6 = reduce_to_2d(relative)[None]
    base = _MAPS.get(memory_grid)
    if base is None:
        out: Any = make_ego_map(transform6, memory_grid)
        arr = np.ascontiguousarray(out.numpy() if hasattr(out, "numpy") else out, dtype=np.float32)
        if arr.ndim == 4 and arr.shape[:2] == (1, 8):  # the layout of tp_plugin.models.motion.EGO_CHANNELS
            _MAPS[memory_grid] = arr.copy()
    else:
        arr = base.copy()
        values: Any = normalise_transform6(transform6)
        arr[0, :_MOTION_CHANNELS] = np.asarray(values.numpy() if hasattr(values, "numpy") else values,
                                               dtype=np.float32)[0, :, None, None]
    if arr.shape != tuple(shape):
        raise ValueError(f"make_ego_map gave {arr.shape} on the {memory_grid.nx} x {memory_grid.ny} memory grid, "
                         f"dense.onnx expects ego_map {tuple(shape)}")
    return arr
