"""The embedded synthetic LiDAR world: the default data source for demos, tests, training and benchmarks."""

from .config import PRESETS, SPLIT_OFFSETS, LidarConfig, SyntheticConfig
from .dataset import RenderedFrame, SyntheticDataset, build_synthetic
from .lidar import LidarReturn, SpinningLidar
from .scene import Agents, EgoTrack, Scene
from .scenes import SceneGenerator, SceneKindConfig, SceneMixture
from .scenes.corridor import generate_scene

__all__ = [
    "PRESETS",
    "SPLIT_OFFSETS",
    "Agents",
    "EgoTrack",
    "LidarConfig",
    "LidarReturn",
    "RenderedFrame",
    "Scene",
    "SceneGenerator",
    "SceneKindConfig",
    "SceneMixture",
    "SpinningLidar",
    "SyntheticConfig",
    "SyntheticDataset",
    "build_synthetic",
    "generate_scene",
]
