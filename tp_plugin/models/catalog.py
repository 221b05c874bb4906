"""The built-in models and components as lazy entries: their configs, presets and summaries, no torch.

Importing this module (tp_plugin.models does, and the registries of tp_plugin.registries import that
on their first lookup) registers every built-in with a `registry.LazyBuilder`: `tp list`, `tp show`
and config validation read only the torch-free `*_config` modules; the first build of an entry
imports its torch module, whose own registration of the real builder takes the entry's place. It
also installs the MODELS contract checks, which import tp_plugin.models.protocol (torch) only when a
real builder or a built object is checked.
"""

from __future__ import annotations

from typing import Any

from registry import Entry, LazyBuilder
from tp_plugin.registries import BACKBONES, ENCODERS, HEADS, MEMORY, MODELS, MOTION

from .backbone_config import PointPillarsBackboneConfig
from .detectors import mf_pointpillars_config, pointpillars_config, timepillars_config
from .encoder_config import DynamicPillarsConfig
from .head_config import AnchorFreeHeadConfig
from .memory_config import ConvGRUConfig
from .motion_config import ConvMotionConfig, InterpolationMotionConfig, PreprocessingMotionConfig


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
    "dynamic_pillars", "tp_plugin.models.encoder:build_dynamic_pillars", config=DynamicPillarsConfig,
    summary="dynamic-voxelization pillars: per-point Linear+BN+ReLU, scatter-max to (C, L, W)")
BACKBONES.register_lazy(
    "pointpillars_backbone", "tp_plugin.models.backbone:build_pointpillars_backbone",
    config=PointPillarsBackboneConfig,
    summary="PointPillars 2D CNN: 3 strided Conv-BN-ReLU blocks + ConvTranspose upsampling, concat")
HEADS.register_lazy(
    "anchor_free_head", "tp_plugin.models.head:build_anchor_free_head", config=AnchorFreeHeadConfig,
    summary="anchor-free 1x1-conv head: background + 3 class logits, dx dy z, ReLU l w h, sin cos")
MEMORY.register_lazy(
    "convgru", "tp_plugin.models.memory:build_convgru", config=ConvGRUConfig,
    summary="ConvGRU (Eqs. 1-3): one conv for [r, z], one for the candidate, h = (1-z)h + z cand")
MOTION.register_lazy(
    "conv", "tp_plugin.models.motion:build_conv_motion", config=ConvMotionConfig,
    summary="learned gated multi-tap shift on [T, x, y] (DLA ops), with an auxiliary occupancy head")
MOTION.register_lazy(
    "interpolation", "tp_plugin.models.motion:build_interpolation_motion", config=InterpolationMotionConfig,
    summary="bilinear warp of h by the relative transform (grid_sample: GPU fallback, not DLA)")
MOTION.register_lazy(
    "preprocessing", "tp_plugin.models.motion:build_preprocessing_motion", config=PreprocessingMotionConfig,
    summary="no feature warp: past clouds are moved into the current frame before pillarization")
MODELS.register_lazy(
    "pointpillars", "tp_plugin.models.detectors.pointpillars:build_pointpillars",
    config=pointpillars_config.PointPillarsConfig, presets=pointpillars_config.PRESETS,
    summary="PointPillars with dynamic pillars and an anchor-free head, one scan")
MODELS.register_lazy(
    "mf_pointpillars", "tp_plugin.models.detectors.mf_pointpillars:build_mf_pointpillars",
    config=mf_pointpillars_config.MFPointPillarsConfig, presets=mf_pointpillars_config.PRESETS,
    summary="multi-frame PointPillars: 3 motion-compensated scans with a time-lag channel")
MODELS.register_lazy(
    "timepillars", "tp_plugin.models.detectors.timepillars:build_timepillars",
    config=timepillars_config.TimePillarsConfig, presets=timepillars_config.PRESETS,
    summary="TimePillars: pillars, backbone, ConvGRU memory with an ego-motion-compensated state, anchor-free head")
