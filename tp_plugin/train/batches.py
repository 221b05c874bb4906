"""Training batches: cached frames -> augmented frames -> model inputs + head-grid targets, in the workers.

`TrainFrames` is the map-style dataset the DataLoader indexes with `SampleRequest`s from
`TrainBatchSampler`: each request names a frame, the number of past scans the model reads for it
and a per-sample seed, so augmentation and point subsampling do not depend on the number of workers.
`Collator` turns the frames into the model's own inputs (`model.prepare(..., training=True)`)
and the targets (`assign_targets` on the head grid). Both run in DataLoader workers.

Positives. The cache marks a box `ignore` when none of the scans it returns shows a point of it; the
frame holds exactly the scans the model reads (the keyframe for PointPillars, 3 scans for MF
PointPillars, the k warm-up scans and the keyframe for TimePillars), so an object counts as a positive
when any scan the model reads shows it, and is masked out of both losses otherwise.

Sparse boxes. With `data.min_points` above 1, a box with fewer points than that in the scans the model
reads (the source's per-scan counts; the keyframe's points where the source does not count) is ignored
like an unseen one: a detector is not taught to claim an object from one or two returns, which on a real
scan are as often a pole, a leaf or noise. The rule holds after augmentation too: a box that beam
subsampling or point dropout thinned below min_points is ignored, or background with
`sparse_boxes: background` (tp_plugin.train.point_augment.thinned_boxes); before that rule, a 32-beam
view of a 3-point pedestrian stayed a positive on its last one or two points.

Boxes. A sample is read with the boxes of its whole crop (`boxes="crop"`), so that after a rotation or a
shift every object in the grid has its box; after augmentation only the boxes whose centre lies in the
pillar grid are kept, the rule the dataset annotates and the evaluation scores by.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any, NamedTuple

import numpy as np
import torch

from tp_plugin.data.types import Boxes, Frame, centred_in
from tp_plugin.eval.support import box_support
from tp_plugin.models.protocol import ModelInputs

from .augment import AugmentConfig, augment_frame
from .frames import FrameSource
from .gt_sampling import ObjectBank
from .sampling import SampleRequest
from .targets import HeadTargets, assign_targets


class TrainSample(NamedTuple):
    """One augmented frame with exactly the scans the model reads, and the seed of its own RNG."""

    frame: Any  # tp_plugin.data.types.Frame
    seed: int
    skipped: tuple[str, ...] = ()  # unreadable frames this sample replaced


class TrainBatch(NamedTuple):
    """A collated step: the model's inputs, the targets on its head grid, and bookkeeping."""

    inputs: ModelInputs
    targets: HeadTargets
    num_scans: int
    frame_ids: tuple[str, ...]
    skipped: tuple[str, ...] = ()  # unreadable frames replaced in this batch


def scans_read(model: Any, num_past: int) -> int:
    """How many scans (keyframe included) the model reads for a sample warmed up on `num_past` past scans."""
    if model.state_kind == "hidden":
        return 1 + num_past
    return int(model.num_scans)


class TrainFrames(torch.utils.data.Dataset[TrainSample]):
    """Map-style dataset over a frame source, indexed by SampleRequest (see the module docstring)."""

    def __init__(self, cache: FrameSource, model: Any, augment: AugmentConfig, bank: ObjectBank | None = None,
                 min_points: int = 1, sparse_boxes: str = "ignore") -> None:
        if isinstance(min_points, bool) or not isinstance(min_points, int) or min_points < 1:
            raise ValueError(f"min_points must be an integer >= 1, got {min_points!r}")
        if sparse_boxes not in ("ignore", "background"):
            raise ValueError(f"sparse_boxes must be 'ignore' or 'background', got {sparse_boxes!r}")
        self.sparse_boxes = sparse_boxes
        self._sparse = sparse_boxes_dropped if sparse_boxes == "background" else sparse_boxes_ignored
        self.cache = cache
        self.model = model
        self.augment = augment
        self.min_points = min_points
        self.bank = bank  # ground-truth sampling's objects (augment.gt_sampling), pasted inside the pillar grid
        self.region = (tuple(model.grid.x_range), tuple(model.grid.y_range))

    def __len__(self) -> int:
        return len(self.cache.dataset)

    def __getitem__(self, request: SampleRequest) -> TrainSample:
        num_scans = scans_read(self.model, request.num_past)
        cached = self.cache.frame(request.index, num_scans, boxes="crop")
        frame = self._sparse(cached.frame, cached.point_counts, self.min_points)
        rng = np.random.default_rng(request.seed)
        if self.augment.enabled:
            frame = augment_frame(frame, self.augment, rng, self.bank, self.region, self.min_points,
                                  self.sparse_boxes == "background")
        return TrainSample(in_region(frame, self.region), request.seed, cached.skipped)


def sparse_boxes_ignored(frame: Frame, counts: np.ndarray | None, min_points: int) -> Frame:
    """`frame` with its boxes of fewer than `min_points` points ignored: `counts` (M, scans) per box and scan
    read, summed; None counts the keyframe's points inside each box. The same Frame when none changes."""
    if min_points <= 1 or not len(frame.boxes):
        return frame
    b = frame.boxes
    ignore = b.ignore | (_points_per_box(frame, counts) < min_points)
    if (ignore == b.ignore).all():
        return frame
    return replace(frame, boxes=Boxes(b.center, b.size, b.yaw, b.label, ignore, b.track_id, b.score))


def sparse_boxes_dropped(frame: Frame, counts: np.ndarray | None, min_points: int) -> Frame:
    """`frame` without its boxes of fewer than `min_points` points (summed over the scans read, as in
    `sparse_boxes_ignored`; at least 1, so a box with none always goes): their cells become background."""
    if not len(frame.boxes):
        return frame
    keep = _points_per_box(frame, counts) >= max(min_points, 1)
    return frame if keep.all() else replace(frame, boxes=frame.boxes.select(keep))


def _points_per_box(frame: Frame, counts: np.ndarray | None) -> np.ndarray:
    """(M,) points of each box over the scans read: `counts` (M, scans) summed, or None: the keyframe's."""
    return box_support(frame.key.points, frame.boxes).counts if counts is None else np.asarray(counts).sum(axis=1)


def in_region(frame: Frame, region: tuple[tuple[float, float], tuple[float, float]]) -> Frame:
    """`frame` with only the boxes whose centre lies in x_range x y_range (half-open, like the dataset's
    annotated region); the same Frame when all of them do."""
    keep = centred_in(frame.boxes.center, *region)
    return frame if keep.all() else replace(frame, boxes=frame.boxes.select(keep))


class Collator:
    """collate_fn: TrainSamples -> TrainBatch with the model's `prepare` and `assign_targets`."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def __call__(self, samples: Sequence[TrainSample]) -> TrainBatch:
        frames = [s.frame for s in samples]
        num_scans = 1 + min(len(f.past) for f in frames)
        rng = np.random.default_rng([s.seed for s in samples])
        # the frames hold exactly the scans the model reads (TrainFrames), so this is its own count
        inputs = self.model.prepare(frames, training=True, rng=rng, num_scans=num_scans)
        targets = assign_targets([f.boxes for f in frames], self.model.head_grid)
        return TrainBatch(inputs, targets, num_scans, tuple(f.frame_id for f in frames),
                          tuple(fid for s in samples for fid in s.skipped))


def inputs_to(inputs: ModelInputs, device: torch.device) -> ModelInputs:
    """The model inputs moved to a device (a no-op on CPU)."""
    if device.type == "cpu":
        return inputs
    return type(inputs)._make([tuple(t.to(device, non_blocking=True) for t in v) if isinstance(v, tuple)
                               else v.to(device, non_blocking=True) for v in inputs])


def targets_to(targets: HeadTargets, device: torch.device) -> HeadTargets:
    """The targets moved to a device."""
    if device.type == "cpu":
        return targets
    return HeadTargets(*[t.to(device, non_blocking=True) for t in targets])
