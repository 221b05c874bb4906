"""A weighted mixture of scene kinds: which kind builds scene `scene_id` of world `seed`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from registry import ContractError
from tp_plugin.registries import SCENES

from .base import SceneGenerator, SceneKindConfig

if TYPE_CHECKING:
    from ..scene import Scene

KIND_STREAM = 11  # generator stream of the kind choice: (seed, scene id, KIND_STREAM); kinds use others


class SceneMixture:
    """The scene kinds of a dataset, each built once from its validated config, chosen by weight."""

    def __init__(self, configs: Sequence[SceneKindConfig]) -> None:
        if not configs:
            raise ValueError("a scene mixture needs at least one scene kind")
        self.names = [str(cfg.type_name) for cfg in configs]
        self.generators: list[SceneGenerator] = []
        for cfg in configs:
            gen = SCENES.build(cfg)
            if not isinstance(gen, SceneGenerator):
                raise ContractError(f"scene {cfg.type_name!r} built {type(gen).__name__}, which has no "
                                    "generate(seed, scene_id, history, density, clutter) method")
            self.generators.append(gen)
        weights = np.array([cfg.weight for cfg in configs], np.float64)
        self.weights = weights / weights.sum()

    def kind_of(self, seed: int, scene_id: int) -> int:
        """Index of the kind that builds this scene (a draw of its own generator stream)."""
        if len(self.generators) == 1:
            return 0
        rng = np.random.default_rng([seed, scene_id, KIND_STREAM])
        return int(rng.choice(len(self.generators), p=self.weights))

    def generate(self, seed: int, scene_id: int, history: float, density: float, clutter: float) -> Scene:
        if not history >= 0:
            raise ValueError(f"history must be >= 0 seconds, got {history!r}")
        gen = self.generators[self.kind_of(seed, scene_id)]
        return gen.generate(seed, scene_id, history, density, clutter)

    def __repr__(self) -> str:
        parts = ", ".join(f"{n} {w:.2f}" for n, w in zip(self.names, self.weights, strict=True))
        return f"SceneMixture({parts})"
