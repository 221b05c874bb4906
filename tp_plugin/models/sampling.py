"""How a cloud above N_t is thinned and how many features a point gets (torch-free: the detector configs use them)."""

from __future__ import annotations

from typing import Literal

SubsampleMode = Literal["random", "range_aware"]
"""How a cloud above N_t is thinned: uniformly, or near points first (see `range_aware_keep`)."""


def decorated_feature_count(point_dims: int, center_z: bool) -> int:
    """Raw columns + offsets to the pillar centre (x, y[, z]) + offsets to the pillar mean (x, y, z)."""
    return point_dims + (3 if center_z else 2) + 3
