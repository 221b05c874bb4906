"""`tp run` as a library: scans through a StreamingDetector, each frame with its detections' support.

`run_stream(detector, items)` yields a FrameResult per scan: the boxes of the model's own output (decode
and NMS, at the detector's score threshold), the step's StepInfo, and the BoxSupport of those boxes
(how many points of that frame's own scan, in the ego frame the model saw, lie inside each; boxes
with fewer than SUPPORT_MIN_POINTS are "unsupported"). Support is measured, never used to filter.
`RunSummary.of(detector, results)` is the end-of-run line's numbers. The items come from
`drive_items(RecordedDrive)` (`tp run --scans`) or `synthetic_items(Sequence)` (`tp run --data synthetic`).
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, NamedTuple

from tp_plugin.data.types import Boxes, Scan, Sequence
from tp_plugin.eval.support import SUPPORT_MIN_POINTS, BoxSupport, box_support

if TYPE_CHECKING:
    from tp_plugin.data.drive import DriveIssue, RecordedDrive

    from .detector import StepInfo, StreamingDetector

GAP_RESET = "after a gap in the recording"
"""The reset reason of a scan that follows a skipped file or a time gap in a recording."""


class StreamItem(NamedTuple):
    """One scan to detect in: its frame id, the scan (ego frame), ground truth if known, and whether a
    gap in the recording comes just before it (the state is then reset)."""

    frame_id: str
    scan: Scan
    truth: Boxes | None = None
    after_gap: bool = False


class FrameResult(NamedTuple):
    """What the detector gave for one scan."""

    frame_id: str
    boxes: Boxes  # the model's detections (decode + NMS), ego frame
    info: StepInfo  # reset or carried state, point counts, per-stage latency
    support: BoxSupport  # points of this scan inside each box; unsupported / empty counts
    truth: Boxes | None  # the item's ground truth, if any


class RunSummary(NamedTuple):
    """A run over a stream: the numbers of `tp run`'s summary line."""

    model: str
    recurrent: bool
    frames: int
    latency_median_ms: float
    steady_median_ms: float  # after the first frame (which pays onnxruntime's warm-up)
    steady_max_ms: float
    resets: int
    boxes: int
    unsupported: int  # boxes with fewer than min_points points of their scan inside, over all frames
    empty: int  # boxes with no point inside, over all frames
    min_points: int

    @classmethod
    def of(cls, detector: StreamingDetector, results: Iterable[FrameResult]) -> RunSummary:
        rows = list(results)
        if not rows:
            raise ValueError("no frames: nothing to summarise")
        totals = [r.info.latency_ms["total"] for r in rows]
        steady = totals[1:] or totals
        return cls(detector.manifest.model, detector.recurrent, len(rows), statistics.median(totals),
                   statistics.median(steady), max(steady), sum(r.info.reset for r in rows),
                   sum(r.support.boxes for r in rows), sum(r.support.unsupported for r in rows),
                   sum(r.support.empty for r in rows), rows[0].support.min_points)


def run_stream(detector: StreamingDetector, items: Iterable[StreamItem], *,
           min_points: int = SUPPORT_MIN_POINTS) -> Iterator[FrameResult]:
    """Detect in every item's scan in order (the state carried, reset after a gap), lazily."""
    for item in items:
        boxes = detector.step(item.scan, force_reset=GAP_RESET if item.after_gap else None)
        info = detector.last
        assert info is not None  # set by every step
        yield FrameResult(item.frame_id, boxes, info, box_support(item.scan.points, boxes, min_points), item.truth)


def drive_items(drive: RecordedDrive, on_issue: Callable[[DriveIssue], None] | None = None, *,
                prefetch: bool = True) -> Iterator[StreamItem]:
    """The scans of a recorded drive (in the ego frame when the drive has an extrinsic), frame id = file stem.

    With `prefetch` the next scan file is read in a worker thread while the caller works on the current one
    (the graphs release the GIL: a lite-120m frame no longer waits 2-3 ms for its file). The items and the
    issues are the same, in the same order: issues met while reading a scan reach on_issue on the caller's
    thread just before that scan's item, as without prefetch.
    """
    if not prefetch:
        for scan in drive.scans(on_issue=on_issue):
            yield StreamItem(scan.frame_id, scan.scan, None, scan.after_gap)
        return
    from concurrent.futures import ThreadPoolExecutor

    pending: list[DriveIssue] = []  # written by the worker only while the caller waits on it
    scans = drive.scans(on_issue=pending.append)
    with ThreadPoolExecutor(1, thread_name_prefix="tp-scan-read") as pool:
        ahead = pool.submit(next, scans, None)
        while True:
            got = ahead.result()  # the worker is idle from here until the next submit
            issues, pending[:] = list(pending), []
            for issue in issues:
                if on_issue is not None:
                    on_issue(issue)
            if got is None:
                return
            ahead = pool.submit(next, scans, None)
            yield StreamItem(got.frame_id, got.scan, None, got.after_gap)


def synthetic_frame_id(keyframe_id: str, back: int) -> str:
    """The frame id of the scan `back` scans before a synthetic keyframe: the keyframe's own dataset id
    (what `tp viz --data synthetic` and `tp eval` call it), `<id>-pastNN` before it, as `tp data` names files."""
    return keyframe_id if back == 0 else f"{keyframe_id}-past{back:02d}"


def synthetic_items(seq: Sequence) -> Iterator[StreamItem]:
    """The scans of a synthetic sequence with their boxes, the last one named as its keyframe."""
    last = len(seq.scans) - 1
    for k, (scan, boxes) in enumerate(zip(seq.scans, seq.boxes, strict=True)):
        yield StreamItem(synthetic_frame_id(seq.sequence_id, last - k), scan, boxes)
