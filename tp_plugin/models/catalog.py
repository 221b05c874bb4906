"""The built-in models and components as lazy entries: their builders, configs and presets named, no import.

Importing this module (tp_plugin.models does, and the registries of tp_plugin.registries import that
on their first lookup) registers every built-in with a `registry.LazyBuilder` and its config and
presets named by "module:qualname" (`Registry.register_lazy`), with the summary and preset names
`tp list` shows: listing imports no config module, so no pydantic, numpy or torch. `tp show` and
config validation import the torch-free `*_config` modules (an entry's first `get`); the first build
of an entry imports its torch module, whose own registration of the real builder takes the entry's
place. The preset names here are checked against the config modules' PRESETS on that first `get`
(and by tests/cli/test_torch_free_listing.py). It also installs the MODELS contract checks, which
import tp_plugin.models.protocol (torch) only when a real builder or a built object is checked.
"""

from __future__ import annotations

from typing import Any

from registry import Entry, LazyBuilder
from tp_plugin.registries import BACKBONES, ENCODERS, HEADS, MEMORY, MODELS, MOTION

M = "tp_plugin.models"
DETECTOR_PRESETS = ("lite-120m", "tiny", "zod-120m")
TIMEPILLARS_PRESETS = ("lite-120m", "lite-120m-skip", "tiny", "zod-120m")
"""The preset names of every built-in detector (the PRESETS of its `*_config` module)."""


def check_detector_entry(entry: Entry) -> None:
    """tp_plugin.models.protocol.check_detector_entry, on a real builder (a lazy one has no annotations)."""
    if isinstance(entry.builder, LazyBuilder):
        return
    from .protocol import check_detector_entry as check

    check(entry)


def check_detector(obj: Any, name: str) -> None:
    """tp_plugin.models.protocol.check_detector (a built model: its torch module is imported)."""
    from .protocol import check_detector as check

    check(obj, name)


MODELS.set_checks(check_entry=check_detector_entry, check_built=check_detector)

ENCODERS.register_lazy(
    "dynamic_pillars", f"{M}.encoder:build_dynamic_pillars", config=f"{M}.encoder_config:DynamicPillarsConfig",
    summary="dynamic-voxelization pillars: per-point Linear+BN+ReLU, scatter-max to (C, L, W)")
BACKBONES.register_lazy(
    "pointpillars_backbone", f"{M}.backbone:build_pointpillars_backbone",
    config=f"{M}.backbone_config:PointPillarsBackboneConfig",
    summary="PointPillars 2D CNN: 3 strided Conv-BN-ReLU blocks + ConvTranspose upsampling, concat")
HEADS.register_lazy(
    "anchor_free_head", f"{M}.head:build_anchor_free_head", config=f"{M}.head_config:AnchorFreeHeadConfig",
    summary="anchor-free 1x1-conv head: background + 3 class logits, dx dy z, ReLU l w h, sin cos")
MEMORY.register_lazy(
    "convgru", f"{M}.memory:build_convgru", config=f"{M}.memory_config:ConvGRUConfig",
    summary="ConvGRU (Eqs. 1-3): one conv for [r, z], one for the candidate, h = (1-z)h + z cand")
MOTION.register_lazy(
    "conv", f"{M}.motion:build_conv_motion", config=f"{M}.motion_config:ConvMotionConfig",
    summary="learned gated multi-tap shift on [T, x, y] (DLA ops), with an auxiliary occupancy head")
MOTION.register_lazy(
    "interpolation", f"{M}.motion:build_interpolation_motion",
    config=f"{M}.motion_config:InterpolationMotionConfig",
    summary="bilinear warp of h by the relative transform (grid_sample: GPU fallback, not DLA)")
MOTION.register_lazy(
    "preprocessing", f"{M}.motion:build_preprocessing_motion",
    config=f"{M}.motion_config:PreprocessingMotionConfig",
    summary="no feature warp: past clouds are moved into the current frame before pillarization")
MODELS.register_lazy(
    "pointpillars", f"{M}.detectors.pointpillars:build_pointpillars",
    config=f"{M}.detectors.pointpillars_config:PointPillarsConfig",
    presets=f"{M}.detectors.pointpillars_config:PRESETS",
    preset_names=DETECTOR_PRESETS,
    summary="PointPillars with dynamic pillars and an anchor-free head, one scan")
MODELS.register_lazy(
    "mf_pointpillars", f"{M}.detectors.mf_pointpillars:build_mf_pointpillars",
    config=f"{M}.detectors.mf_pointpillars_config:MFPointPillarsConfig",
    presets=f"{M}.detectors.mf_pointpillars_config:PRESETS",
    preset_names=DETECTOR_PRESETS,
    summary="multi-frame PointPillars: 3 motion-compensated scans with a time-lag channel")
MODELS.register_lazy(
    "timepillars", f"{M}.detectors.timepillars:build_timepillars",
    config=f"{M}.detectors.timepillars_config:TimePillarsConfig",
    presets=f"{M}.detectors.timepillars_config:PRESETS",
    preset_names=TIMEPILLARS_PRESETS,
    summary="TimePillars: pillars, backbone, ConvGRU memory with an ego-motion-compensated state, anchor-free head")
