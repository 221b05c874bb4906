"""The synthetic long-range study: the paper's Tables 1-4 in miniature, trained with `tp train`'s code.

    python benchmarks/study.py run [--only NAME ...] [--seeds 0 1] [--root runs/study-v2]
    python benchmarks/study.py report [--root runs/study-v2] [--write-docs docs/study.md]
    python benchmarks/study.py list
    python benchmarks/study.py ship [--to tp_plugin/pretrained]

`run` trains every variant (tp_plugin.train.train, the code behind `tp train`) into ROOT/NAME[-sS],
then evaluates its best-val weights on the **test** split (scene ids disjoint from train and val),
each TimePillars keyframe streamed warm over its past scans, and on two out-of-distribution splits
(the test scenes seen by a sensor preset left out of training, and the first world's test split), and
writes ROOT/NAME[-sS]/test.json.
A rerun skips what is done: a variant with test.json is done, one with last.safetensors only
needs its test evaluation, one with a checkpoint resumes from it. Stop it at any point.

The variants, their budgets and why are in docs/study.md ("Budget"); `list` prints them. This is the
study of the second world (the `paper` preset, issue 22); the first world's runs lived in runs/study and
its tables stay in docs/study.md ("The first world").
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from study_archive import archive_run  # noqa: E402  (benchmarks/study_archive.py)

from tp_plugin.atomic import write_text_atomic  # noqa: E402
from tp_plugin.train.calibrate import CALIBRATED  # noqa: E402

TEST_FRAMES = 100
"""Test keyframes (split "test", world seed 0): scene ids disjoint from train and val."""

SCANS = 3
"""Scans each temporal model sees per test keyframe (the paper's Table 3): MF PointPillars aggregates them,
TimePillars streams them from a reset. TimePillars trains on warm-ups of k in [1, 10] (its shipped config)."""

HELDOUT_SENSOR = "vlp32c"
"""The sensor preset the shipped training configs leave out: the held-out-sensor split is seen by it alone."""
STUDY_THREADS = 1  # torch threads per training process (see train_config)

FREEZE = ("encoder", "dense.backbone.blocks")
"""Frozen in TimePillars variants (from the PointPillars weights), as the paper does; timepillars_c3 trains the
backbone blocks too (Variant.freeze)."""


@dataclass(frozen=True)
class Variant:
    """One trained model of the study."""

    name: str
    model: str  # pointpillars | mf_pointpillars | timepillars
    label: str
    tables: tuple[str, ...]
    steps: int
    max_minutes: float
    motion: str = "conv"
    placement: str = "after_backbone"
    aux: bool = True
    start: str = "analytic"  # conv motion: "analytic" (exact warp) or "nowarp" (learned from zero)
    seeds: tuple[int, ...] = (0,)
    overrides: dict[str, Any] = field(default_factory=dict)
    init: str | None = None  # a variant whose best weights (same seed) this one starts from, nothing frozen
    init_weights: str | None = None  # or shipped weights (a SHIPPED name): runs of the study lost with a machine
    freeze: tuple[str, ...] = FREEZE  # TimePillars: the modules kept as its start left them
    data: dict[str, Any] = field(default_factory=dict)  # merged into the config's "data" section
    world: dict[str, Any] = field(default_factory=dict)  # merged into "train_data" only: val and test keep the world
    head_skip: bool = False  # TimePillars: the head reads the backbone's output beside the hidden state
    widen: tuple[str, ...] = ()  # transfer.widen entries besides head_skip's (e.g. MF's time lag column)
    memory: int | None = None  # TimePillars: memory.hidden_channels (the warped state's width); None: the preset's

    def run_name(self, seed: int) -> str:
        return self.name if seed == 0 else f"{self.name}-s{seed}"


MF_STEPS = 3000  # see docs/study.md "Budget": sized to the measured step of the second world
PP_MORE_STEPS = 6000
"""PointPillars' second cosine, from the first one's best weights: 6,000 steps (the shipped config) left the
second world's detector far from done (val mAP 0.19 and Vehicle AOE 1.21 rad at step 3,000; 190 boxes a frame
on the Ouster drive at step 4,500): headings from the points alone need more samples than the first world's
0-or-pi ones. 6,000 more steps (about 2 hours on 1 thread: one session gives a finished, measured cosine), at
half the first cosine's peak rate (a continuation, not a fresh start: the first cosine's batch-2 losses swing
2x from step to step at 0.002). It resumes; its time cap only bounds one process."""
PP_MORE_OPTIM = {"lr": 0.001, "weight_decay": 0.01, "betas": [0.9, 0.999], "grad_clip": 10.0}
PP_MEDIA_STEPS = 4000
"""PointPillars' third cosine, from the second's best weights, on the world with media (foliage and windows the
beam enters: CACHE_FORMAT 4). The first two trained on solid props only (CACHE_FORMAT 3); their runs
(`pointpillars_base`, `pointpillars_c2`) are kept as they were trained, and a study run from scratch trains
all three on the current world."""
MAIN_TP_STEPS = 3000
TP_MAIN_CYCLE = {"k_min": 0, "k_max": 10, "grad_steps": 1}
"""The main TimePillars' second cosine also starts keyframes on a cold state (k = 0): `tp run` resets the memory
at every sequence break, and the first scan after one must be sane too (the shipped configs' cycle since)."""
TP_FIRST_CYCLE = {"k_min": 1, "k_max": 10, "grad_steps": 1}
"""The cycle TimePillars' first cosine trained with: the paper's k in [1, 10], the shipped configs' before k_min 0."""
TP_C3_OPTIM = {**PP_MORE_OPTIM, "lr": 0.0005}
"""The third cosine trains the backbone's blocks too: half the second's peak rate, so that the PointPillars
features the head was fitted to move slowly."""
ABLATION_STEPS = 1200  # every ablation row, its own conv reference included
SKIP_STEPS = 5000
"""TimePillars with head_skip: one cosine that one session fits (0.6-1.3 s a step on 1 thread beside another run)."""
NEG_STEPS = 2000
PP_THIN_STEPS = 3000  # 0.5 s a step alone on 1 thread (pointpillars_long's median)
MF_PP3_STEPS = 4000  # about 0.7 s a step on 1 thread (mf_pointpillars_neg's median): one session's training
LONG_STEPS = 6000
PP_BG_LONG_STEPS = 8000  # about 0.6 s a step beside one other training: 80 minutes
NEG_WORLD = {"clutter": 1.5, "scenes": [{"type": k, "weight": w, "empty": 0.15} for k, w in
                                        (("street", 0.3), ("junction", 0.3), ("parking_lot", 0.15),
                                         ("open_area", 0.13), ("plaza", 0.12))]}
"""The training world of the negatives cosine: the default scene kinds and shares, 1.5x the static clutter and
15% of scenes with no road user (the default 4%). The shipped PointPillars v2 gave 3.3 boxes a frame at score
>= 0.3 on 12 test scenes rendered without road users, 26 of 40 Pedestrian boxes on bollards, bins, poles and
trees, Vehicle boxes on trailers and bushes: props the detector had met too seldom without a road user
beside them. Val and test stay on the default world."""
V3_COSINE = {"optim": {**PP_MORE_OPTIM, "lr": 0.0005}, "eval": {"every": 1500, "frames": 60},
             "schedule": {"type": "cosine", "warmup_steps": 100, "min_lr_ratio": 0.01},
             "checkpoint": {"every": 250, "keep_last": 3}}
"""The cosine that continues the shipped PointPillars v3 (pointpillars_thin, _mp6, _bg): half the long cosine's
peak rate, on the long cosine's world (NEG_WORLD over 8,000 scenes)."""

VARIANTS: tuple[Variant, ...] = (
    # the three main models: `tp train`'s shipped lite-120m configs (PointPillars' unchanged)
    Variant("pointpillars_base", "pointpillars", "PointPillars, first cosine (the shipped config)", (), 6000, 150),
    # the second cosine also turns boxes with fewer than min_points points into background (the first one
    # masked them, so nothing taught it that no points is no object: on the Ouster drive its boxes sit in empty,
    # dark-ground space beyond 25 m and grew from ~190 to ~250 a frame over its last 1,500 steps)
    Variant("pointpillars_c2", "pointpillars", "PointPillars, second cosine", (), PP_MORE_STEPS, 600,
            init="pointpillars_base", data={"sparse_boxes": "background"}, overrides={"optim": PP_MORE_OPTIM}),
    # the third on the world with media: the second's Ouster boxes went from 135 to 208 a frame between its
    # steps 2,000 and 3,000, two thirds of them at or behind tall structures, where the real scan has returns
    # from inside buildings and crowns that the solid props never gave
    Variant("pointpillars", "pointpillars", "PointPillars", ("3", "4"), PP_MEDIA_STEPS, 600,
            init="pointpillars_c2", data={"sparse_boxes": "background"}, overrides={"optim": PP_MORE_OPTIM}),
    # MF starts from the main PointPillars' best weights too, as TimePillars does (its encoder's first layer reads
    # 5 point features, not 4, and starts afresh): a fair third model, not one with a sixth of the others' steps
    Variant("mf_pointpillars", "mf_pointpillars", "MF PointPillars (3 scans)", ("3", "4"), MF_STEPS, 150,
            init="pointpillars", data={"sparse_boxes": "background"}, overrides={"optim": PP_MORE_OPTIM}),
    # TimePillars' first cosine: the shipped cycle (k in [1, 10] past scans, then the keyframe); the memory never
    # met a keyframe on a cold state, and on the Ouster drive the first scan after a reset drew 61 boxes (27
    # unsupported) where the next two drew 13 and 15 (3 each); test mAP 0.273, below PointPillars' 0.324
    Variant("timepillars_c1", "timepillars", "TimePillars, first cosine (k in [1, 10])", (), MAIN_TP_STEPS, 150,
            overrides={"cycle": TP_FIRST_CYCLE}),
    # the second from its best weights, with cold starts in the cycle (k in [0, 10]) and half the peak rate
    Variant("timepillars_conv", "timepillars", "TimePillars, conv motion", ("3", "4"), MAIN_TP_STEPS, 150,
            init="timepillars_c1", overrides={"optim": PP_MORE_OPTIM, "cycle": TP_MAIN_CYCLE}),
    # a third cosine that also trains the backbone's blocks (the encoder stays frozen): the second one ended at
    # test mAP 0.316 against PointPillars' 0.324, its val mAP flat over its second half (0.342 at 1,500 and
    # 3,000), with only the projection, memory, upsampling and head to adapt to the 16-channel state
    # (its first run, from timepillars_conv's run folder, was lost with the machine at step ~1,800: it starts from
    # the shipped file of the same weights)
    Variant("timepillars_c3", "timepillars", "TimePillars, third cosine, backbone trained", (), MAIN_TP_STEPS, 300,
            init_weights="timepillars-lite-120m-synth-v2", freeze=("encoder",),
            overrides={"optim": TP_C3_OPTIM, "cycle": TP_MAIN_CYCLE}),
    # the study's runs before this one were lost with a machine (their records are docs/study.md and the
    # weights index): it starts from the shipped PointPillars v2 file, trained as `pointpillars` above
    Variant("pointpillars_neg", "pointpillars", "PointPillars, negatives cosine (more clutter, empty scenes)", (),
            NEG_STEPS, 120, init_weights="pointpillars-lite-120m-synth-v2", world=NEG_WORLD,
            data={"sparse_boxes": "background"},
            overrides={"optim": {**PP_MORE_OPTIM, "lr": 0.0005}, "eval": {"every": 1000, "frames": 60},
                       "schedule": {"type": "cosine", "warmup_steps": 100, "min_lr_ratio": 0.01},
                       "checkpoint": {"every": 200, "keep_last": 3}}),
    # a longer cosine from it on the same world, over twice the scenes (6,000 steps: at 0.5 s a step beside two
    # other trainings, 12,000 would not end within a session): the negatives cosine moved val and test mAP
    # by +0.01 in 2,000 steps (7 minutes at 0.2 s a step on a quiet machine) and the boxes on empty scenes not at
    # all: at the display threshold its calibrated val boxes are 52% (Pedestrian) and 71% (Vehicle) true, so
    # the empty scenes' boxes are its ordinary false positives, and fewer of them takes a better detector
    Variant("pointpillars_long", "pointpillars", "PointPillars, long cosine (negatives world)", (), LONG_STEPS, 180,
            init="pointpillars_neg", world={**NEG_WORLD, "num_frames": 8000}, data={"sparse_boxes": "background"},
            overrides={"optim": PP_MORE_OPTIM, "eval": {"every": 3000, "frames": 60},
                       "schedule": {"type": "cosine", "warmup_steps": 200, "min_lr_ratio": 0.01},
                       "checkpoint": {"every": 500, "keep_last": 3}}),
    # a cosine from PointPillars v3 with the sparse-box rule applied after point augmentation too (boxes that beam
    # subsampling or dropout thinned below 3 points are background): v3 trained with 6% of its Pedestrian
    # positives on 1-2 keyframe points, and 25 of its 63 Pedestrian boxes on 30 test scenes rendered without road
    # users had fewer than 3 points inside (3.0 boxes a frame at score >= 0.3)
    Variant("pointpillars_thin", "pointpillars", "PointPillars, sparse rule after thinning (from v3)", (),
            PP_THIN_STEPS, 120, init_weights="pointpillars-lite-120m-synth-v3", world={**NEG_WORLD, "num_frames": 8000},
            data={"sparse_boxes": "background"}, overrides=V3_COSINE),
    # the same cosine with a sparse rule of 6 points: of PointPillars v3's boxes on 20 test scenes rendered without
    # road users, 41 of 60 are Pedestrians on trees, bins, bollards, poles and cabinets at a median 44 m with a
    # median 4 points inside (pointpillars_thin: 37 with 6; benchmarks/bench_empty_boxes.py): blobs the training
    # still called pedestrians, since min_points 3 kept 3-5 point boxes positive
    Variant("pointpillars_mp6", "pointpillars", "PointPillars, sparse rule at 6 points (from v3)", (),
            PP_THIN_STEPS, 120, init_weights="pointpillars-lite-120m-synth-v3", world={**NEG_WORLD, "num_frames": 8000},
            data={"sparse_boxes": "background", "min_points": 6}, overrides=V3_COSINE),
    # the same cosine with the focal loss weighing background cells more (alpha 0.25, RetinaNet's, against 0.5):
    # the false boxes on empty scenes are props beside which a few points look like a pedestrian
    # (pointpillars_thin and _mp6 moved them little), so the background they sit on gets more of the loss
    Variant("pointpillars_bg", "pointpillars", "PointPillars, focal alpha 0.25 (from v3)", (),
            PP_THIN_STEPS, 120, init_weights="pointpillars-lite-120m-synth-v3", world={**NEG_WORLD, "num_frames": 8000},
            data={"sparse_boxes": "background"}, overrides={**V3_COSINE, "loss": {"alpha": 0.25}}),
    # a long cosine from it, at the long cosine's peak rate: of every change tried on the boxes a frame on scenes
    # without road users, more steps moved them most (pointpillars_neg 3.9 after 2,000 steps, pointpillars_long
    # 3.0 after 6,000 more; the sparse rules and alpha 0.25 after 3,000: 2.35-2.9), and val mAP still rose at the
    # end of every cosine (pointpillars_bg 0.373 -> 0.383 over its second half): at batch 2 these detectors have
    # seen 40,000 samples, a few percent of a usual PointPillars schedule
    Variant("pointpillars_bg_long", "pointpillars", "PointPillars, long cosine from pointpillars_bg (alpha 0.25)", (),
            PP_BG_LONG_STEPS, 240, init="pointpillars_bg", world={**NEG_WORLD, "num_frames": 8000},
            data={"sparse_boxes": "background"},
            overrides={"optim": PP_MORE_OPTIM, "eval": {"every": 2000, "frames": 60}, "loss": {"alpha": 0.25},
                       "schedule": {"type": "cosine", "warmup_steps": 200, "min_lr_ratio": 0.01},
                       "checkpoint": {"every": 250, "keep_last": 3}}),
    # MF PointPillars again, from the negatives cosine and on its world, twice the main MF's steps: the main one
    # (3,000 steps) ended at test mAP 0.259, far below the PointPillars it starts from (its encoder's first layer
    # starts afresh), and drew 6 unsupported boxes on an Ouster frame
    Variant("mf_pointpillars_neg", "mf_pointpillars", "MF PointPillars, from the negatives cosine", (), 2 * MF_STEPS,
            180, init="pointpillars_neg", world=NEG_WORLD, data={"sparse_boxes": "background"},
            overrides={"optim": PP_MORE_OPTIM, "eval": {"every": 3000, "frames": 60},
                       "checkpoint": {"every": 500, "keep_last": 3}}),
    # MF PointPillars from PointPillars v3 with its encoder's first layer widened by a zero column at the time
    # lag's place (transfer.widen encoder.linear@4): step 0 is PointPillars v3 run on the three aggregated scans,
    # where the MF runs before restarted that layer (and the MF v2 weights drew 6 unsupported boxes on an Ouster
    # frame, PointPillars v3 at most 5). Half the peak rate of the cosines before: a continuation
    Variant("mf_pointpillars_pp3", "mf_pointpillars", "MF PointPillars, from PointPillars v3 (time lag widened in)",
            (), MF_PP3_STEPS, 150, init_weights="pointpillars-lite-120m-synth-v3", world=NEG_WORLD,
            widen=("encoder.linear@4",), data={"sparse_boxes": "background"},
            overrides={"optim": {**PP_MORE_OPTIM, "lr": 0.0005}, "eval": {"every": 2000, "frames": 60},
                       "schedule": {"type": "cosine", "warmup_steps": 100, "min_lr_ratio": 0.01},
                       "checkpoint": {"every": 250, "keep_last": 3}}),
    # the same widened start from `pointpillars_bg` (v3 continued with focal alpha 0.25), with its alpha: on the
    # Ouster drive PointPillars went from 1, 3, 5 unsupported boxes (v3) to 1, 3, 1 with it, and the MF weights
    # shipped (v2) are the one model over the 5 (4, 6, 4); mf_pointpillars_pp3 was lost twice unfinished
    Variant("mf_pointpillars_bg", "mf_pointpillars", "MF PointPillars, from pointpillars_bg (time lag widened in)",
            (), MF_PP3_STEPS, 150, init="pointpillars_bg", world=NEG_WORLD,
            widen=("encoder.linear@4",), data={"sparse_boxes": "background"},
            overrides={"optim": {**PP_MORE_OPTIM, "lr": 0.0005}, "eval": {"every": 2000, "frames": 60},
                       "schedule": {"type": "cosine", "warmup_steps": 100, "min_lr_ratio": 0.01},
                       "checkpoint": {"every": 250, "keep_last": 3}, "loss": {"alpha": 0.25}}),
    # TimePillars on the long PointPillars' frozen encoder and backbone: one cosine of 2,500 steps (what a session
    # had left beside the MF run) at the shipped config's peak rate with cold starts in the cycle (k in [0, 10]);
    # the main TimePillars took two cosines (6,000 steps) on the older PointPillars
    Variant("timepillars_pplong", "timepillars", "TimePillars on the long PointPillars", (), 2500, 240,
            init="pointpillars_long", overrides={"cycle": TP_MAIN_CYCLE}),
    # the head reads the backbone's 96 channels beside the 16-channel hidden state (head_skip): every TimePillars
    # before squeezed the backbone's output through a 1x1 conv to 16 channels and fitted a fresh head on them,
    # and ended below the PointPillars it froze the features of (0.290-0.316 against 0.324-0.366). Its head
    # starts as PointPillars v3's, widened with zeros for the memory's channels, so the first step computes
    # exactly what PointPillars v3 computes and the memory can only add to it
    Variant("timepillars_skip", "timepillars", "TimePillars, head on backbone + memory (from PointPillars v3)", (),
            SKIP_STEPS, 240, init_weights="pointpillars-lite-120m-synth-v3", head_skip=True,
            overrides={"optim": PP_MORE_OPTIM, "cycle": TP_MAIN_CYCLE, "eval": {"every": 1000, "frames": 60,
                                                                                  "past_scans": SCANS - 1}}),
    # head_skip with a memory of 8 channels instead of 16: TimePillars' graphs at 1.30-1.32x PointPillars' at
    # lite-120m against 1.45-1.48x (docs/benchmarks.md, "TimePillars with a narrower memory"); the same recipe and
    # start as timepillars_skip, so their val curves compare step for step (issue 24: adopted only within 0.01
    # test mAP of the shipped TimePillars)
    Variant("timepillars_skip_m8", "timepillars", "TimePillars, head on backbone + an 8-channel memory", (),
            SKIP_STEPS, 240, init_weights="pointpillars-lite-120m-synth-v3", head_skip=True, memory=8,
            overrides={"optim": PP_MORE_OPTIM, "cycle": TP_MAIN_CYCLE, "eval": {"every": 1000, "frames": 60,
                                                                                  "past_scans": SCANS - 1}}),
    # head_skip with the memory trained to write (cycle.grad_steps 3: the keyframe's loss reaches the GRU through
    # the two scans before it): with grad_steps 1 the warm-up runs under no_grad and the GRU only learns the update
    # that is best for the one scan it is trained on, and with head_skip the current scan needs no memory at all,
    # so nothing asks the memory to keep what a later scan would use (timepillars_skip: val mAP 0.352 at step 3,000
    # against PointPillars v3's 0.358)
    Variant("timepillars_skip_bptt", "timepillars", "TimePillars, head on backbone + memory, 3 scans backpropagated",
            (), 4000, 240, init_weights="pointpillars-lite-120m-synth-v3", head_skip=True,
            overrides={"optim": PP_MORE_OPTIM, "cycle": {**TP_MAIN_CYCLE, "grad_steps": 3},
                       "eval": {"every": 1000, "frames": 60, "past_scans": SCANS - 1}}),
    # the same with the whole backbone frozen (its upsampling too) at half the peak rate: the first one's val mAP
    # fell from PointPillars v3's 0.358 at its step 0 (the same maps) to 0.311 at step 1,000, with the head and the
    # upsampling the PointPillars features come from trained at 0.001 on the 1,000 scenes of TimePillars' cache
    Variant("timepillars_skip_frozen", "timepillars", "TimePillars, head on backbone + memory, backbone frozen", (),
            SKIP_STEPS, 240, init_weights="pointpillars-lite-120m-synth-v3", head_skip=True,
            freeze=("encoder", "dense.backbone"),
            overrides={"optim": TP_C3_OPTIM, "cycle": TP_MAIN_CYCLE, "eval": {"every": 1000, "frames": 60,
                                                                                "past_scans": SCANS - 1}}),
    # head_skip with the backbone's blocks trained too (only the encoder frozen) at half the peak rate, 2 scans
    # backpropagated: with the blocks frozen, the memory can only keep what one scan's PointPillars features
    # say, and it added less than 0.01 mAP (timepillars_skip: 0.348 / 0.352 / 0.352 after 0 / 2 / 10 past scans
    # on 60 val frames), while MF PointPillars' aggregate lifts Pedestrian AP at 50-100 m from 0.07 to 0.16
    Variant("timepillars_skip_open", "timepillars", "TimePillars, head on backbone + memory, backbone trained", (),
            3000, 240, init_weights="pointpillars-lite-120m-synth-v3", head_skip=True, freeze=("encoder",),
            overrides={"optim": TP_C3_OPTIM, "cycle": {**TP_MAIN_CYCLE, "grad_steps": 2},
                       "eval": {"every": 1000, "frames": 60, "past_scans": SCANS - 1}}),
    # ablations at one shorter budget, in the order they run: Table 2 (aux task), Table 1 (GRU placement),
    # the motion rows of Table 3b, then Table 2's no-warp starts (their time cap is 40 minutes: other work shared
    # the 2 cores while they trained; the step budget is the same 1,200 as every ablation's)
    Variant("abl_conv", "timepillars", "TimePillars conv, aux, analytic start", ("1", "2", "3b"),
            ABLATION_STEPS, 25),
    Variant("abl_conv_noaux", "timepillars", "TimePillars conv, no aux, analytic start", ("2",),
            ABLATION_STEPS, 25, aux=False),
    Variant("abl_before_backbone", "timepillars", "TimePillars conv, GRU before the backbone", ("1",),
            ABLATION_STEPS, 35, placement="before_backbone"),
    Variant("abl_interpolation", "timepillars", "TimePillars, interpolation", ("3b",),
            ABLATION_STEPS, 25, motion="interpolation"),
    Variant("abl_preprocessing", "timepillars", "TimePillars, preprocessing", ("3b",),
            ABLATION_STEPS, 25, motion="preprocessing"),
    Variant("abl_conv_nowarp", "timepillars", "TimePillars conv, aux, no-warp start", ("2",),
            ABLATION_STEPS, 40, start="nowarp"),
    Variant("abl_conv_nowarp_noaux", "timepillars", "TimePillars conv, no aux, no-warp start", ("2",),
            ABLATION_STEPS, 40, aux=False, start="nowarp"),
)
BY_NAME = {v.name: v for v in VARIANTS}


def base_config(model: str) -> dict[str, Any]:
    from tp_plugin.train.config import resolve_config_path

    return json.loads(resolve_config_path(f"{model}-lite-120m").read_text())


def timepillars_model(v: Variant) -> dict[str, Any]:
    """The variant's model config: the lite-120m preset itself for the main conv model."""
    from tp_plugin.models.detectors.timepillars_config import variant_config
    from tp_plugin.registries import MODELS, load_builtins

    load_builtins()
    if (v.motion, v.placement) == ("conv", "after_backbone"):
        cfg = MODELS.preset_config("timepillars", model_preset(v))
    elif v.head_skip:
        raise ValueError(f"{v.name}: head_skip is only studied with the conv motion after the backbone")
    else:
        cfg = variant_config("lite-120m", v.motion, v.placement)
    if v.motion == "conv":
        cfg["motion"]["aux_head"] = v.aux
        if v.start == "nowarp":
            cfg["motion"]["init_cell_size"] = None
    if v.memory is not None:  # a narrower (or wider) state: the memory, the warp it moves and the head's columns
        if not (v.head_skip and v.motion == "conv"):
            raise ValueError(f"{v.name}: memory widths are studied with head_skip and the conv motion")
        cfg["head"]["in_channels"] += v.memory - cfg["memory"]["hidden_channels"]
        cfg["memory"]["hidden_channels"] = cfg["motion"]["channels"] = v.memory
    return {"type": "timepillars", **cfg}


def model_preset(v: Variant) -> str:
    """The model preset a variant trains (and its shipped weights are built from): `lite-120m`, or
    `lite-120m-skip` with head_skip."""
    return "lite-120m-skip" if v.head_skip else "lite-120m"


def lineage(name: str) -> list[str]:
    """The variants `name` starts from (its `init`, or the variant its `init_weights` were shipped from;
    TimePillars: the main PointPillars), in training order, then `name` itself."""
    v = BY_NAME[name]
    first = v.init or (SHIPPED[v.init_weights][0] if v.init_weights else None) or (
        "pointpillars" if v.model == "timepillars" else None)
    return [*(lineage(first) if first else []), name]


def start_weights(v: Variant, seed: int, root: Path) -> Path | None:
    """The weights file a variant starts from: its `init_weights`, else the best weights (same seed) of the
    variant before it in its lineage (its `init`; TimePillars: the main PointPillars), else None."""
    if v.init_weights is not None:
        from tp_plugin.pretrained_index import get_weights

        return get_weights(v.init_weights).path
    starts = lineage(v.name)[:-1]
    return root / BY_NAME[starts[-1]].run_name(seed) / "best.safetensors" if starts else None


def train_config(v: Variant, seed: int, root: Path) -> dict[str, Any]:
    """The full `tp train` config of one variant and seed."""
    cfg = base_config(v.model)
    # one torch thread: alone, a step is faster with 2 (docs/benchmarks.md, "Training step: the first world
    # against the second"), but a run shares these 2 cores with its own DataLoader worker (about 0.1 s of a
    # core per sample), which preempts torch's threads: the PointPillars v2 run went from 1.6-1.8 s a step
    # with 2 threads to 0.9 s with 1 (the worker's point transforms also moved off the BLAS threads)
    cfg.update(steps=v.steps, max_minutes=v.max_minutes, seed=seed, threads=STUDY_THREADS)
    if v.data:
        cfg["data"] = {**cfg.get("data", {}), **v.data}
    if v.world:
        cfg["train_data"] = {**cfg["train_data"], **v.world}
    start = start_weights(v, seed, root)
    if start is not None:  # TimePillars keeps the modules of its start frozen, the others train them all
        cfg["transfer"] = {"init_from": str(start), "freeze": list(v.freeze) if v.model == "timepillars" else []}
        # head_skip: the PointPillars head fills the backbone's input channels, the memory's start at zero
        widen = [*(["dense.head"] if v.head_skip else []), *v.widen]
        if widen:
            cfg["transfer"]["widen"] = widen
    if v.model == "timepillars":
        cfg["model"] = timepillars_model(v)
        # the shipped cycle (k in [1, 10] past scans warm the memory, then the annotated keyframe); the val
        # and test keyframes are streamed over SCANS - 1 past scans, as the paper's Table 3 compares
        cfg["eval"] = {**cfg.get("eval", {}), "past_scans": SCANS - 1}
        cfg["schedule"] = {"type": "cosine", "warmup_steps": 100, "min_lr_ratio": 0.01}
        cfg["eval"]["every"] = max(v.steps // 2, 1)
        cfg["checkpoint"] = {"every": 200, "keep_last": 3}
    return json.loads(json.dumps(copy.deepcopy(cfg) | v.overrides))


# ---------------------------------------------------------------------------------------------
# run
# ---------------------------------------------------------------------------------------------
@contextmanager
def run_lock(root: Path, name: str) -> Iterator[None]:
    """An exclusive lock on one variant's run, so two study processes never train or wipe the same run."""
    import fcntl

    root.mkdir(parents=True, exist_ok=True)
    with open(root / f".{name}.lock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SystemExit(f"[study] {name}: another study process holds {root / f'.{name}.lock'}") from None
        yield


def finished(run_dir: Path) -> dict[str, Any] | None:
    """A finished run's test result (its test.json, written last and atomically), or None."""
    test_file = run_dir / "test.json"
    if not test_file.is_file():
        return None
    print(f"[study] {run_dir.name}: done ({test_file})", flush=True)
    return json.loads(test_file.read_text())


def run_variant(v: Variant, seed: int, root: Path, progress: bool) -> dict[str, Any]:
    # a finished run is read without its lock: under it, a second process stopped on a finished parent that the
    # first one was only checking
    done = finished(root / v.run_name(seed))
    if done is not None:
        return done
    with run_lock(root, v.run_name(seed)):
        return _run_variant(v, seed, root, progress)


def _run_variant(v: Variant, seed: int, root: Path, progress: bool) -> dict[str, Any]:
    from tp_plugin.train import train

    run_dir = root / v.run_name(seed)
    test_file = run_dir / "test.json"
    done = finished(run_dir)  # finished by another process since run_variant looked
    if done is not None:
        return done
    cfg = train_config(v, seed, root)
    if not trained(run_dir, v.steps):
        start = cfg.get("transfer", {}).get("init_from")
        if start and not Path(start).is_file():
            raise SystemExit(f"[study] {v.run_name(seed)} needs {start}: run the {lineage(v.name)[-2]} variant of "
                             "that seed first")
        resume = (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").iterdir())
        if not resume and run_dir.is_dir() and any(run_dir.iterdir()):
            # stopped before its first checkpoint: nothing to resume, start the variant over
            print(f"[study] {v.run_name(seed)}: no checkpoint in {run_dir}; starting it over", flush=True)
            shutil.rmtree(run_dir)
        print(f"[study] {v.run_name(seed)}: {'resuming' if resume else 'training'} ({v.steps} steps, "
              f"at most {v.max_minutes:g} min this time)", flush=True)
        (run_dir / CALIBRATED).unlink(missing_ok=True)  # weights of a run that stopped short are not the run's
        train(None if resume else cfg, run_dir, resume=resume, progress=progress)
        if not trained(run_dir, v.steps):
            raise SystemExit(f"[study] {v.run_name(seed)}: stopped at step {training_record(run_dir)['steps']} of "
                             f"{v.steps} (max_minutes); run it again to continue")
    if not (run_dir / CALIBRATED).is_file():
        calibrate_run(run_dir)
    result = evaluate_test(run_dir)
    result["variant"] = {"name": v.name, "seed": seed, "label": v.label, "tables": list(v.tables),
                         "steps_planned": v.steps, "max_minutes": v.max_minutes}
    write_text_atomic(test_file, json.dumps(result, indent=2) + "\n")
    print(f"[study] {v.run_name(seed)}: test NDS {result['NDS']:.3f} mAP {result['mAP']:.3f} (record: "
          f"{archive_run(run_dir, root)})", flush=True)
    return result


def split_configs(val_data: dict[str, Any], train_data: dict[str, Any] | None = None) -> dict[str, dict[str, Any]]:
    """The dataset config of each evaluation split, from the run's val data config (the world of its val and
    test; a variant's `world` changes only what it trains on): "test" (that world's test scenes),
    "heldout_sensor" (the same scenes seen by HELDOUT_SENSOR only, a preset no training config may name) and
    "v1_world" (the first world's test split)."""
    from tp_plugin.registries import DATASETS, load_builtins

    load_builtins()
    for data in (val_data, train_data or {}):
        if HELDOUT_SENSOR in [c.get("preset") for c in data.get("sensors", [])]:
            raise SystemExit(f"[study] the training or val data includes {HELDOUT_SENSOR!r}: no sensor is held out")
    test = {**val_data, "split": "test", "num_frames": TEST_FRAMES}
    v1 = {**DATASETS.preset_config("synthetic", "v1"), "type": "synthetic", "split": "test",
          "num_frames": TEST_FRAMES, "seed": val_data.get("seed", 0)}
    return {"test": test, "heldout_sensor": {**test, "sensors": [{"preset": HELDOUT_SENSOR}]}, "v1_world": v1}


# CALIBRATED: the run's best-val weights with their class scores calibrated on the val split, what is tested
# and shipped (tp_plugin.train.calibrate, imported with write_text_atomic above).
CALIBRATION_FRAMES = 60


def calibrate_run(run_dir: Path) -> dict[str, Any]:
    """Calibrate the run's best-val weights on its val split (`tp calibrate RUN_DIR`'s function) into
    CALIBRATED and calibration.json; the report names the weights relative to the study folder."""
    from tp_plugin.train.calibrate import calibrate_run as calibrate_run_dir

    report, _ = calibrate_run_dir(
        run_dir, frames=CALIBRATION_FRAMES, workers=2, source=f"{run_dir.name}/best.safetensors",
        progress=lambda line: print(f"[study] {run_dir.name} calibration {line}", flush=True))
    return report


def evaluate_test(run_dir: Path) -> dict[str, Any]:
    """The run's calibrated weights (CALIBRATED) on the test split (tp eval's JSON plus the training record),
    and under "splits" the same on every split of `split_configs` (test included)."""
    from tp_plugin.models.weights import load_weights
    from tp_plugin.registries import DATASETS, MODELS, load_builtins
    from tp_plugin.train.config import train_config_dict, validate_train_config
    from tp_plugin.train.evaluate import evaluate_model
    from tp_plugin.train.render_cache import RenderCache
    from tp_plugin.train.trainer import default_cache_dir

    load_builtins()
    cfg = validate_train_config(json.loads((run_dir / "config.json").read_text()))
    resolved = train_config_dict(cfg)
    model = MODELS.build(resolved["model"])
    load_weights(model, run_dir / CALIBRATED)
    model.eval()
    splits: dict[str, Any] = {}
    for name, data in split_configs(resolved["val_data"], resolved["train_data"]).items():
        dataset = DATASETS.build(data)
        cache = RenderCache(dataset, Path(cfg.data.cache_dir or default_cache_dir()), cfg.data.cache_margin)
        t0 = time.perf_counter()
        cache.warm(range(TEST_FRAMES), 1 + dataset.settings.num_past, workers=2)
        t1 = time.perf_counter()
        result = evaluate_model(model, cache, TEST_FRAMES, cfg.eval.score_floor, cfg.eval.past_scans,
                                cfg.eval.batch_size, "cpu")
        result["test"] = {"frames": TEST_FRAMES, "split": "test", "world_seed": dataset.settings.seed,
                          "past_scans": cfg.eval.past_scans, "score_floor": cfg.eval.score_floor,
                          "render_s": round(t1 - t0, 1), "eval_s": round(time.perf_counter() - t1, 1),
                          "data": data}
        splits[name] = result
        print(f"[study] {run_dir.name} on {name}: NDS {result['NDS']:.3f} mAP {result['mAP']:.3f}", flush=True)
    result = {**splits["test"], "splits": splits, "weights": CALIBRATED}
    result["training"] = training_record(run_dir)
    return result


def trained(run_dir: Path, steps: int) -> bool:
    """Whether the run has trained all its `steps`: its last.safetensors is written at the end of every `tp train`,
    also one that max_minutes stopped short, so the step count decides (and such a run is resumed, not tested)."""
    if not (run_dir / "last.safetensors").is_file() or not (run_dir / "metrics.jsonl").is_file():
        return False
    done = training_record(run_dir)["steps"]
    return isinstance(done, int) and done >= steps


def run_seconds(train_rows: list[dict[str, Any]]) -> float:
    """The run's training time from its train records' elapsed_s. Runs trained before tp train carried elapsed_s
    over a resume restart it at 0 in the resumed process: each such segment adds its last value."""
    total = previous = 0.0
    for row in train_rows:
        if "elapsed_s" not in row:
            continue
        if row["elapsed_s"] < previous:  # a resume of the old kind: a new process's clock
            total += previous
        previous = row["elapsed_s"]
    return total + previous


def training_record(run_dir: Path) -> dict[str, Any]:
    """Steps, wall time and the best val step, from the run's metrics.jsonl and best.json."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    train_rows = [r for r in rows if r.get("kind") == "train"]
    best = json.loads((run_dir / "best.json").read_text()) if (run_dir / "best.json").is_file() else {}
    last = train_rows[-1] if train_rows else {}
    return {"steps": last.get("step"), "elapsed_min": round(run_seconds(train_rows) / 60, 1),
            "step_s_median": statistics.median(steps) if (steps := [r["step_s"] for r in train_rows if "step_s" in r])
            else None, "best": best}


# ---------------------------------------------------------------------------------------------
# ship
# ---------------------------------------------------------------------------------------------
SHIPPED = {  # weights name -> (variant, model, summary)
    "pointpillars-lite-120m-synth-v4": ("pointpillars_bg_long", "pointpillars",
                                        "PointPillars lite-120m, one scan, second synthetic world: v3 trained "
                                        "11,000 more steps with focal alpha 0.25 and the sparse-box rule after "
                                        "point thinning"),
    "pointpillars-lite-120m-synth-v3": ("pointpillars_long", "pointpillars",
                                        "PointPillars lite-120m, one scan, second synthetic world: the v2 weights "
                                        "trained 8,000 more steps with more clutter and empty scenes"),
    "pointpillars-lite-120m-synth-v2": ("pointpillars", "pointpillars",
                                        "PointPillars lite-120m, one scan, second synthetic world (scene kinds, "
                                        "real sensor presets, augmentation)"),
    "mf_pointpillars-lite-120m-synth-v2": ("mf_pointpillars", "mf_pointpillars",
                                           "MF PointPillars lite-120m, 3 motion-compensated scans, second "
                                           "synthetic world"),
    "timepillars-lite-120m-skip-synth-v3": ("timepillars_skip", "timepillars",
                                            "TimePillars lite-120m, the head reading the backbone beside the "
                                            "memory (preset lite-120m-skip), from PointPillars v3, second "
                                            "synthetic world"),
    "timepillars-lite-120m-synth-v2": ("timepillars_conv", "timepillars",
                                       "TimePillars lite-120m, conv motion + aux task, warm-ups of 1-10 scans, from "
                                       "the PointPillars weights, second synthetic world"),
}
MAX_SHIPPED_BYTES = 10 * 1024 * 1024


def ship(root: Path, directory: Path) -> int:
    """Copy the main variants' best weights (seed 0) into the package with their index entries.

    Every file is copied and checked under a temporary name first; the files then replace the old
    ones and index.json is written last, so a failure leaves the shipped set as it was.
    """
    from tp_plugin.pretrained_index import entry_for_file, read_index, write_index

    directory.mkdir(parents=True, exist_ok=True)
    kept = {e.name: e for e in read_index(directory)}
    staged: list[tuple[Path, Path]] = []
    fresh = {}
    try:
        for name, (variant, model, summary) in SHIPPED.items():
            run_dir = root / variant
            if not (run_dir / "test.json").is_file():
                print(f"[ship] {name}: {variant} has no test.json yet; skipped")
                continue
            src = run_dir / CALIBRATED
            if test_weights(run_dir) != CALIBRATED:
                raise SystemExit(f"[ship] {name}: {run_dir / 'test.json'} tests uncalibrated weights: "
                                 f"run `study.py calibrate --only {variant}` first")
            if not src.is_file():
                raise SystemExit(f"[ship] {name}: {run_dir / 'test.json'} tested {CALIBRATED}, which is missing: "
                                 f"delete test.json, run `study.py run --only {variant}` to calibrate and test again")
            if src.stat().st_size > MAX_SHIPPED_BYTES:
                raise SystemExit(f"[ship] {src} is {src.stat().st_size / 1e6:.1f} MB, over the 10 MB limit")
            dst = directory / f"{name}.safetensors"
            tmp = directory / f"staged-{name}.safetensors"
            shutil.copyfile(src, tmp)
            staged.append((tmp, dst))
            fresh[name] = shipped_entry(name, variant, model, summary, root, tmp, entry_for_file)
            through_the_gate(fresh[name])
        for tmp, dst in staged:
            tmp.replace(dst)
        staged.clear()
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
    for name, entry in fresh.items():
        kept[name] = entry.model_copy(update={"file": f"{name}.safetensors"})
        print(f"[ship] {name}: {directory / kept[name].file} ({entry.bytes / 1e6:.2f} MB), test NDS "
              f"{entry.metrics['NDS']:.3f} mAP {entry.metrics['mAP']:.3f}")
    order = [*SHIPPED, *(n for n in kept if n not in SHIPPED)]
    write_index(directory, [kept[n] for n in order if n in kept])
    print(f"[ship] wrote {directory / 'index.json'} ({len(kept)} entries)")
    return 0


def through_the_gate(entry: Any) -> None:
    """SystemExit unless the (staged) weights export through the ship gate for the default target, as `tp run
    --weights` exports them: lint, the FP32 and FP16 checks. A file the export refuses is not shipped."""
    from constraints.errors import LintError
    from tp_plugin.export import ExportFailure, export

    with tempfile.TemporaryDirectory() as tmp:
        try:
            export(entry.build(), Path(tmp) / "export", preset=entry.preset, checkpoint=entry.path,
                   weights=entry.name)
        except (ExportFailure, LintError) as exc:
            raise SystemExit(f"[ship] {entry.name}: the export refuses these weights, not shipped: {exc}") from None


def test_weights(run_dir: Path) -> str:
    """The weights file a finished run's test.json evaluated (best.safetensors before calibration existed)."""
    return str(json.loads((run_dir / "test.json").read_text()).get("weights", "best.safetensors"))


def calibrate_variants(names: list[str], seeds: list[int] | None, root: Path) -> int:
    """Calibrate finished variants whose test.json predates calibration, and test them again."""
    for name in names:
        v = BY_NAME[name]
        for seed in seeds or v.seeds:
            run_dir = root / v.run_name(seed)
            test_file = run_dir / "test.json"
            if not test_file.is_file():
                print(f"[study] {run_dir.name}: not finished (no test.json); `run` calibrates it when it is")
                continue
            with run_lock(root, run_dir.name):
                if test_weights(run_dir) == CALIBRATED:  # read under the lock: another process may have done it
                    print(f"[study] {run_dir.name}: calibrated and tested already")
                    continue
                calibrate_run(run_dir)
                old = json.loads(test_file.read_text())
                result = evaluate_test(run_dir)
                result["variant"] = old["variant"]
                result["uncalibrated"] = {k: old[k] for k in ("NDS", "mAP", "mATE", "mASE", "mAOE")}
                write_text_atomic(test_file, json.dumps(result, indent=2) + "\n")
                archive_run(run_dir, root)
                print(f"[study] {run_dir.name}: calibrated, test NDS {result['NDS']:.3f} mAP {result['mAP']:.3f} "
                      f"(uncalibrated {old['NDS']:.3f} / {old['mAP']:.3f})", flush=True)
    return 0


def shipped_entry(name: str, variant: str, model: str, summary: str, root: Path, path: Path, make: Any) -> Any:
    """The index entry of a variant's weights at `path`: its test metrics and how to remake them."""
    result = json.loads((root / variant / "test.json").read_text())
    cfg = json.loads((root / variant / "config.json").read_text())
    init = cfg.get("transfer", {}).get("init_from")
    if init:  # the training machine's path, as the study's layout names it
        cfg["transfer"]["init_from"] = str(Path(init).relative_to(root.parent.parent)) \
            if Path(init).is_relative_to(root.parent.parent) else init
    preset = model_preset(BY_NAME[variant])
    from tp_plugin.registries import MODELS, load_builtins

    load_builtins()
    if MODELS.validate(cfg["model"]) != MODELS.validate({"type": model, **MODELS.preset_config(model, preset)}):
        raise SystemExit(f"[ship] {name}: {variant}'s model is not the {model} {preset} preset it would be built from")
    order = lineage(variant)
    command = "python benchmarks/study.py run --only " + " ".join(order)
    test = result["test"]
    metrics = {k: result[k] for k in ("NDS", "mAP", "mATE", "mASE", "mAOE", "classes", "bins")}
    return make(name, model, preset, path, summary=summary, command=command, train_config=cfg,
                metrics=metrics,
                evaluation={"split": "test", "frames": test["frames"], "past_scans": test["past_scans"],
                            "score_floor": test["score_floor"], "world_seed": test["world_seed"],
                            "command": f"{command} (writes runs/{root.name}/{variant}/test.json)",
                            "training": result["training"]})


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_run = sub.add_parser("run", help="train and test-evaluate the variants (skips what is done)")
    p_run.add_argument("--only", nargs="+", choices=sorted(BY_NAME), help="just these variants, in this order")
    p_run.add_argument("--seeds", nargs="+", type=int, default=None,
                       help="seeds for the three main variants (default: each variant's own, seed 0)")
    p_run.add_argument("--no-progress", action="store_true")
    p_rep = sub.add_parser("report", help="the tables and plots from the finished variants")
    p_rep.add_argument("--write-docs", type=Path, default=None)
    p_rep.add_argument("--hz", action="store_true", help="also time onnxruntime frames for the Hz column")
    sub.add_parser("list", help="the variants and their budgets")
    p_cal = sub.add_parser("calibrate", help="calibrate finished variants tested before calibration, test again")
    p_cal.add_argument("--only", nargs="+", choices=sorted(BY_NAME), required=True)
    p_cal.add_argument("--seeds", nargs="+", type=int, default=None)
    p_ship = sub.add_parser("ship", help="copy the main variants' best weights into tp_plugin/pretrained/")
    p_ship.add_argument("--to", type=Path, default=ROOT / "tp_plugin" / "pretrained")
    for p in (p_run, p_rep, p_cal, p_ship):
        p.add_argument("--root", type=Path, default=ROOT / "runs" / "study-v2")
    args = parser.parse_args(argv)
    if args.command == "list":
        for v in VARIANTS:
            print(f"{v.name:24s} {v.model:16s} steps {v.steps:5d}  max {v.max_minutes:g} min  tables "
                  f"{','.join(v.tables)}  {v.label}")
        return 0
    if args.command == "ship":
        return ship(args.root, args.to)
    if args.command == "calibrate":
        return calibrate_variants(args.only, args.seeds, args.root)
    if args.command == "run":
        names = args.only or [v.name for v in VARIANTS]
        for name in names:
            v = BY_NAME[name]
            seeds = args.seeds if (args.seeds and v.tables[:1] == ("3",) and not name.startswith("abl")) else v.seeds
            for seed in seeds:
                run_variant(v, seed, args.root, progress=not args.no_progress)
        return 0
    from study_report import write_report  # benchmarks/study_report.py

    return write_report(args.root, VARIANTS, args.write_docs, hz=args.hz, heldout=HELDOUT_SENSOR, lineage=lineage)


if __name__ == "__main__":
    raise SystemExit(main())
