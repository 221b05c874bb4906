"""The `anchor_free_head` config (torch-free: `tp list` and `tp show` read it)."""

from __future__ import annotations

import math
from collections.abc import Sequence

from pydantic import model_validator

from registry import ConfigModel
from tp_plugin.data.grid import CLASS_NAMES

DEFAULT_CLASS_PRIOR = (0.99, 0.007, 0.001, 0.002)


def check_class_prior(prior: Sequence[float], num_classes: int) -> None:
    """ValueError unless `prior` has 1 + num_classes positive values summing to 1."""
    if len(prior) != 1 + num_classes:
        raise ValueError(f"class_prior needs {1 + num_classes} values (background + {num_classes} classes), "
                         f"got {len(prior)}")
    if min(prior) <= 0 or not math.isclose(sum(prior), 1.0, abs_tol=1e-6):
        raise ValueError(f"class_prior must be positive and sum to 1, got {tuple(prior)}")


class AnchorFreeHeadConfig(ConfigModel):
    """Input width and the class-imbalance prior of the anchor-free head."""

    in_channels: int = 384
    num_classes: int = len(CLASS_NAMES)
    class_prior: tuple[float, ...] = DEFAULT_CLASS_PRIOR
    size_bias: float = 1.0

    @model_validator(mode="after")
    def _check(self) -> AnchorFreeHeadConfig:
        if self.in_channels < 1:
            raise ValueError(f"in_channels must be >= 1, got {self.in_channels}")
        if self.num_classes != len(CLASS_NAMES):
            raise ValueError(f"num_classes must be {len(CLASS_NAMES)} ({', '.join(CLASS_NAMES)}), "
                             f"got {self.num_classes}")
        check_class_prior(self.class_prior, self.num_classes)
        return self
