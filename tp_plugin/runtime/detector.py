"""`StreamingDetector`: an exported model on onnxruntime, fed one scan at a time.

Per scan: check for a sequence break (time gap, pose jump; see breaks.py) and reset if needed;
build the encoder inputs on the host (range filter, N_t matching; multi-frame models aggregate
their past scans into the current ego frame first); run encoder.onnx and dense.onnx; decode and
NMS the head maps. The state depends on the model (the manifest's ``runtime.state``):

- ``none``: single-pass models; only the past-scan window of multi-frame models is kept.
- ``hidden``: TimePillars. The relative transform T(t-1 -> t) = inv(T_t) @ T_(t-1) is computed
  from the two poses and turned into the motion input: the gate maps of the shift warp
  (``motion_gates``, from the manifest's ``runtime.motion_gates``) or the ego map; dense.onnx gets
  the carried h_prev (zeros after a reset) and returns h_new, which is kept for the next scan.
- ``window``: TimePillars with `preprocessing` motion. The prepared clouds of the last scans are
  kept, moved into the current frame by the 2-D transform, and the graphs run over the window
  (oldest first) from a zero state, with identity ego maps, as `TimePillars.step` does.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tp_plugin.data.transforms import reduce_to_2d, relative_transform
from tp_plugin.data.types import BevGrid, Boxes, Frame, Scan
from tp_plugin.export.graphs import DENSE_FILE, ENCODER_FILE
from tp_plugin.export.manifest import ManifestError, load_manifest

from .breaks import BreakPolicy, pose_problem, sequence_break


def move_points_2d(points: np.ndarray, transform6: np.ndarray) -> np.ndarray:
    """(1, N, D) float32 points moved by (r11, r12, r21, r22, tx, ty): x, y rotated and shifted, rest kept."""
    t = transform6.astype(np.float32)
    out = points.copy()
    x, y = points[..., 0], points[..., 1]
    out[..., 0] = t[0] * x + t[1] * y + t[4]
    out[..., 1] = t[2] * x + t[3] * y + t[5]
    return out


@dataclass
class StepInfo:
    """What happened in the last step: reset or carried state, point counts, per-stage latency (ms)."""

    index: int
    reset: bool
    reason: str | None
    num_points: int
    num_valid: int
    num_boxes: int
    latency_ms: dict[str, float] = field(default_factory=dict)


class StreamingDetector:
    """Streams Scans through an export directory (`tp export` output) on onnxruntime.

    Scans must be in the ego frame (x forward, y left, z up, ground near z = 0) with poses
    world <- ego. `step(scan)` returns the decoded, NMS-filtered Boxes of that scan; `last` holds
    its StepInfo. `state` is the hidden state carried to the next scan (None before the first scan
    and after a reset; always None for single-pass models).
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        *,
        breaks: BreakPolicy | None = None,
        postprocess: Any = None,
        threads: int | None = None,
        verify: bool = True,
    ) -> None:
        from tp_plugin.postprocess import PostprocessConfig
        from tp_plugin.runtime.session import GraphSession

        self.directory = Path(directory)
        self.manifest = load_manifest(self.directory, verify=verify)  # validated: schema, checksum, sha256
        spec = self.spec = self.manifest.runtime
        self.grid: BevGrid = spec.grid
        self.head_grid: BevGrid = spec.head_grid
        self.n_points, self.point_dims, self.input_scans = spec.n_points, spec.point_dims, spec.input_scans
        self.time_lag = spec.time_lag
        self.mode = spec.state
        self.memory_grid: BevGrid | None = spec.memory_grid
        self.window = spec.window or 0
        self.breaks = breaks or BreakPolicy()
        self.postprocess = postprocess or PostprocessConfig()
        try:
            graphs = self.manifest.graphs
            self.encoder = GraphSession(self.directory / ENCODER_FILE, graphs[ENCODER_FILE], threads)
            self.dense = GraphSession(self.directory / DENSE_FILE, graphs[DENSE_FILE], threads)
            if self.encoder.input_shape("points") != (1, self.n_points, self.point_dims):
                raise ValueError(f"encoder.onnx takes points {self.encoder.input_shape('points')}, the runtime "
                                 f"section says N_t = {self.n_points} and {self.point_dims} columns")
            maps = {o.name: tuple(o.shape[-2:]) for s in (self.encoder, self.dense) for o in s.session.get_outputs()}
            for name, g in (("bev", self.grid), ("cls_logits", self.head_grid)):
                if maps[name] != (g.nx, g.ny):
                    raise ValueError(f"{name} is {maps[name]} cells, the runtime grid gives {(g.nx, g.ny)}")
        except (KeyError, TypeError, ValueError) as exc:  # the manifest's graph I/O does not fit the files
            raise ManifestError(f"{self.directory}: manifest graphs section does not fit the files ({exc})") from None
        self._past: deque[Scan] = deque(maxlen=max(self.input_scans - 1, 1))
        self._clouds: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=max(self.window - 1, 1))
        self._prev: Scan | None = None
        self._state: np.ndarray | None = None
        self._count = 0
        self.last: StepInfo | None = None

    @property
    def recurrent(self) -> bool:
        return self.mode != "none"

    @property
    def state(self) -> np.ndarray | None:
        """The hidden state carried to the next scan (`hidden` models), else None."""
        return self._state

    def reset(self) -> None:
        """Forget the hidden state and the past scans: the next scan starts a new sequence."""
        self._past.clear()
        self._clouds.clear()
        self._prev = None
        self._state = None

    # ----------------------------------------------------------------------------------------
    def encoder_inputs(self, scan: Scan) -> tuple[np.ndarray, np.ndarray]:
        """(points (1, N_t, D), mask (1, N_t)) of the scan (with the kept past scans for multi-frame models)."""
        from tp_plugin.models.inputs import aggregate_in_range, frame_points
        from tp_plugin.models.pillars import prepare_points

        if self.input_scans == 1 and not self.time_lag:
            cloud, in_range = frame_points(Frame(key=scan), 1, False), False
        else:  # filtered while aggregating: only the past points that can land in the grid are moved
            past = list(self._past)[: self.input_scans - 1]
            cloud, in_range = aggregate_in_range(scan, past, self.input_scans, self.time_lag, self.grid), True
        points, mask = prepare_points(cloud, self.grid, self.n_points, self.point_dims, training=False,
                                      mode=self.manifest.subsample, in_range=in_range)
        return points[None], mask[None]

    def motion_input(self, relative: np.ndarray) -> tuple[str, np.ndarray]:
        """dense.onnx's motion input for T(t-1 -> t): the gate maps (``motion_gates``) or the ego map."""
        from tp_plugin.models.host_gates import GATES_INPUT
        from tp_plugin.runtime.egomotion import ego_map, motion_gates

        assert self.memory_grid is not None
        if self.spec.motion_gates is not None:
            return GATES_INPUT, motion_gates(self.spec.motion_gates, self.memory_grid, relative,
                                             self.dense.input_shape(GATES_INPUT))
        return "ego_map", ego_map(self.memory_grid, relative, self.dense.input_shape("ego_map"))

    def _dense(self, bev: np.ndarray, h_prev: np.ndarray | None, relative: np.ndarray) -> dict[str, np.ndarray]:
        if self.mode == "none":
            return {"bev": bev, **self.dense.run(bev=bev)}
        if h_prev is None:
            h_prev = np.zeros(self.dense.input_shape("h_prev"), dtype=np.float32)
        name, motion = self.motion_input(relative)
        feeds = {"bev": bev, "h_prev": h_prev, name: motion}
        return {**feeds, **self.dense.run(**feeds)}

    def infer(self, scan: Scan, force_reset: str | None = None) -> dict[str, np.ndarray]:
        """Run both graphs on one scan (no decode): the feeds and outputs by name.

        Besides the graph tensors it holds "points"/"mask" (this scan's encoder input), and for
        recurrent models "transform6", the (6,) relative transform T(t-1 -> t) used (identity on a
        reset). Carries the state unless the sequence broke or `force_reset` names a reason to drop
        it (e.g. a skipped file); updates `last` (without post-processing, which `step` adds).
        """
        t0 = time.perf_counter()
        reason = sequence_break(self._prev, scan, self.breaks)
        if force_reset is not None and self._prev is not None:
            reason = reason or force_reset
        if reason is not None:
            self.reset()
        points, mask = self.encoder_inputs(scan)
        relative = np.eye(4) if self._prev is None else relative_transform(scan.pose, self._prev.pose)
        t1 = time.perf_counter()
        if self.mode == "window":
            out, t_enc = self._run_window(points, mask, reduce_to_2d(relative))
        else:
            out = {"bev": self.encoder.run(points=points, mask=mask)["bev"]}
            t_enc = time.perf_counter() - t1
            out = self._dense(out["bev"], self._state, relative)
        t2 = time.perf_counter()
        if self.mode == "hidden":
            self._state = out["h_new"]
        if pose_problem(scan.pose) is not None:  # an unusable pose: the next scan starts afresh
            self.reset()
        else:
            self._prev = scan
            if self.input_scans > 1:
                self._past.appendleft(scan)
        ms = 1000.0
        self.last = StepInfo(
            index=self._count, reset=reason is not None, reason=reason, num_points=len(scan.points),
            num_valid=int(mask.sum()), num_boxes=0,
            latency_ms={"prepare": (t1 - t0) * ms, "encoder": t_enc * ms, "dense": (t2 - t1 - t_enc) * ms},
        )
        self._count += 1
        extra = {"transform6": reduce_to_2d(relative)} if self.recurrent else {}
        return {"points": points, "mask": mask, **out, **extra}

    def _run_window(self, points: np.ndarray, mask: np.ndarray,
                    transform6: np.ndarray) -> tuple[dict[str, np.ndarray], float]:
        """`window` mode: the kept clouds moved into this frame, then all passes from a zero state."""
        moved = [(move_points_2d(p, transform6), m) for p, m in self._clouds]
        window = [*moved, (points, mask)][-self.window:]
        h, out, t_enc = None, {}, 0.0
        for p, m in window:
            t = time.perf_counter()
            bev = self.encoder.run(points=p, mask=m)["bev"]
            t_enc += time.perf_counter() - t
            out = self._dense(bev, h, np.eye(4))
            h = out["h_new"]
        self._clouds.clear()
        self._clouds.extend(window[1:] if len(window) == self.window else window)
        return out, t_enc

    def step(self, scan: Scan, force_reset: str | None = None) -> Boxes:
        """Detect in one scan: infer(), then decode and rotated NMS into scored Boxes (ego frame)."""
        from tp_plugin.postprocess import postprocess

        t0 = time.perf_counter()
        out = self.infer(scan, force_reset)
        t1 = time.perf_counter()
        boxes = postprocess(out["cls_logits"], out["box"], self.head_grid, self.postprocess)[0]
        t2 = time.perf_counter()
        info = self.last
        assert info is not None
        info.num_boxes = len(boxes)
        info.latency_ms["postprocess"] = (t2 - t1) * 1000.0
        info.latency_ms["total"] = (t2 - t0) * 1000.0
        return boxes

    def run(self, scans: Iterable[Scan]) -> Iterator[Boxes]:
        """step() over a stream of scans, lazily."""
        for scan in scans:
            yield self.step(scan)
