"""Data layer: typed scans, boxes and frames; transforms; data sources (the synthetic world, recorded drives).

Importing this package registers the built-in datasets (`synthetic`, `zod`) in tp_plugin.registries.DATASETS
and the synthetic world's scene kinds in tp_plugin.registries.SCENES, lazily: their builders, configs and
presets are named (`Registry.register_lazy`), so listing them imports no numpy or pydantic; the first lookup
of one (showing, validating, building it) imports its package, whose own registration of the real builder
takes the lazy entry's place. The names below are imported from
their submodules on first access (`tp_plugin.data.types` for `BevGrid`, say), not by this package.
"""

from typing import TYPE_CHECKING

from tp_plugin._lazy import lazy_exports
from tp_plugin.registries import DATASETS, SCENES

if TYPE_CHECKING:  # the names for type checkers; at run time __getattr__ imports them
    from .drive import DriveError, DriveIssue, DriveScan, RecordedDrive, ScanFileError, estimate_ground_z  # noqa: F401
    from .synthetic import LidarConfig, SyntheticConfig, SyntheticDataset, build_synthetic  # noqa: F401
    from .transforms import pose_from_xy_yaw, reduce_to_2d, relative_transform, transform_points  # noqa: F401
    from .types import CLASS_NAMES, BevGrid, Boxes, Frame, FrameError, Scan, Sequence, class_id  # noqa: F401
    from .zod import ZodConfig, ZodDataset, ZodError, ZodFrameError  # noqa: F401

_EXPORTS = {
    **dict.fromkeys(("DriveError", "DriveIssue", "DriveScan", "RecordedDrive", "ScanFileError", "estimate_ground_z"),
                    "drive"),
    **dict.fromkeys(("LidarConfig", "SyntheticConfig", "SyntheticDataset", "build_synthetic"), "synthetic"),
    **dict.fromkeys(("pose_from_xy_yaw", "reduce_to_2d", "relative_transform", "transform_points"), "transforms"),
    **dict.fromkeys(("CLASS_NAMES", "BevGrid", "Boxes", "Frame", "FrameError", "Scan", "Sequence", "class_id"),
                    "types"),
    **dict.fromkeys(("ZodConfig", "ZodDataset", "ZodError", "ZodFrameError"), "zod"),
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)

DATASETS.register_lazy(
    "synthetic", "tp_plugin.data.synthetic.dataset:build_synthetic",
    config="tp_plugin.data.synthetic.config:SyntheticConfig", presets="tp_plugin.data.synthetic.config:PRESETS",
    preset_names=("fast", "paper", "v1"),
    summary="embedded synthetic LiDAR world: moving road users, clutter, ray-cast spinning LiDAR")
DATASETS.register_lazy(
    "zod", "tp_plugin.data.zod.dataset:build_zod",
    config="tp_plugin.data.zod.config:ZodConfig", presets="tp_plugin.data.zod.config:PRESETS",
    preset_names=("full", "mini"),
    summary="Zenseact Open Dataset (ZOD Frames) through the official devkit: keyframe + 10 past sweeps")

_SCENE_KINDS = (  # name, module under tp_plugin.data.synthetic.scenes, builder, config, summary
    ("corridor", "corridor", "build_corridor", "CorridorConfig",
     "the v1 world: one road, the ego on its centre line, urban or suburban cross-section"),
    ("street", "street", "build_street", "StreetConfig",
     "a street: 1-3 lanes a way or a narrow one-way, bike lanes, parking, raised sidewalks; ego in any lane"),
    ("junction", "junction", "build_junction", "JunctionConfig",
     "T and X intersections: cross traffic, turning vehicles, queues, crossings; ego stopped, through or turning"),
    ("parking_lot", "parking_lot", "build_parking_lot", "ParkingLotConfig",
     "a parking lot with perpendicular or angled stalls, aisles, people between the cars; ego in the lot"),
    ("open_area", "open_area", "build_open_area", "OpenAreaConfig",
     "open land: a country road, fields, trees, hedges and slopes, no buildings; sparse traffic"),
    ("plaza", "plaza", "build_plaza", "PlazaConfig",
     "a pedestrian plaza beside a slow street: many people, cyclists, benches, kiosks, bollards"),
    ("yard", "yard", "build_yard", "YardConfig",
     "an unmarked yard: vehicles stand and creep at any heading, things stand about, people walk; ego in the yard"),
)
for _name, _module, _builder, _config, _summary in _SCENE_KINDS:
    SCENES.register_lazy(_name, f"tp_plugin.data.synthetic.scenes.{_module}:{_builder}",
                         config=f"tp_plugin.data.synthetic.scenes.{_module}:{_config}", summary=_summary)
