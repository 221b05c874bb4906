"""The seam of scene kinds: what a kind's config must have and what its built object must do.

A scene kind is an entry of `tp_plugin.registries.SCENES`: a builder taking its validated config (a
`SceneKindConfig`, so it has a mixture `weight`) and returning a `SceneGenerator`, whose `generate`
is a pure function of its arguments (all randomness from generators seeded by (seed, scene id, ...)).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

from pydantic import Field, model_validator

from registry import ConfigModel

if TYPE_CHECKING:
    from ..scene import Scene


class SceneKindConfig(ConfigModel):
    """The fields every scene kind's config has."""

    weight: float = Field(1.0, gt=0.0, le=1e6, description="relative share of this kind among the dataset's scenes")


class PopulatedConfig(SceneKindConfig):
    """Scene kinds whose number of road users varies per scene, from empty to dense."""

    density: tuple[float, float] = Field(
        (0.15, 2.0), description="per-scene multiplier of the road-user rates, drawn log-uniformly in [low, high]")
    empty: float = Field(0.04, ge=0.0, le=1.0, description="share of scenes with no road user besides the ego")

    @model_validator(mode="after")
    def _check_density(self) -> PopulatedConfig:
        lo, hi = self.density
        if not 0.0 < lo <= hi <= 10.0:
            raise ValueError(f"density must be (low, high) with 0 < low <= high <= 10, got {self.density}")
        return self


@runtime_checkable
class SceneGenerator(Protocol):
    """What SCENES builds: scenes of one kind."""

    def generate(self, seed: int, scene_id: int, history: float, density: float, clutter: float) -> Scene:
        """Scene `scene_id` of world `seed`, populated for `history` seconds before the keyframe.

        `density` and `clutter` are the dataset's global scales of road users and of static clutter.
        """
        ...
