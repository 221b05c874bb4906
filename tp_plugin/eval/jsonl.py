"""Detections and ground truth as JSON Lines: one box per line, grouped into frames on reading.

A line is ``{"frame": str, "class": one of CLASS_NAMES, "x", "y", "z", "length", "width",
"height", "yaw", "score"}`` in the ego frame (x forward, y left, z up; metres; yaw in radians).
``score`` (in [0, 1]) is required in predictions and not allowed in ground truth; ground truth may
carry ``"ignore": true``. A line holding only ``{"frame": str}`` lists a frame without boxes: the
frame is annotated (or was run) and has none, so it reads as an empty Boxes, merged with any box
lines of the same frame; the writer emits such a line for every frame with zero boxes. Blank lines
are skipped. A box line that repeats an earlier one (the same frame and values) is refused: a box
listed twice would count twice. Any other problem raises JsonlError naming the file and line.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np

from tp_plugin.atomic import write_text_atomic
from tp_plugin.data.types import CLASS_NAMES, Boxes

Kind = Literal["gt", "pred"]
NUMBER_KEYS = ("x", "y", "z", "length", "width", "height", "yaw")
SIZE_KEYS = ("length", "width", "height")


class JsonlError(ValueError):
    """A malformed box file; the message names the file and the line."""


def read_boxes_jsonl(path: str | os.PathLike[str], kind: Kind) -> dict[str, Boxes]:
    """Boxes per frame id, frames in order of first appearance, boxes in file order."""
    if kind not in ("gt", "pred"):
        raise ValueError(f"kind must be 'gt' or 'pred', got {kind!r}")
    path = Path(path)
    try:
        handle = path.open("r", encoding="utf-8")
    except OSError as exc:
        raise JsonlError(f"{path}: cannot read ({exc.strerror or exc})") from None
    rows: dict[str, list[tuple[Any, ...]]] = {}
    first_seen: dict[tuple[str, tuple[Any, ...]], int] = {}  # (frame, box) -> its line number
    with handle:
        try:
            for number, line in enumerate(handle, start=1):
                if not line.strip():
                    continue
                frame, row = _parse_line(line, kind, f"{path}:{number}")
                boxes = rows.setdefault(frame, [])
                if row is None:
                    continue
                earlier = first_seen.setdefault((frame, row), number)
                if earlier != number:
                    raise JsonlError(f"{path}:{number}: repeats line {earlier} (the same box of frame {frame!r}); "
                                     "a box listed twice counts twice: remove the repeated lines")
                boxes.append(row)
        except UnicodeDecodeError as exc:
            raise JsonlError(f"{path}: not UTF-8 text ({exc.reason})") from None
    return {frame: _to_boxes(r, kind) for frame, r in rows.items()}


def write_boxes_jsonl(path: str | os.PathLike[str], frames: Mapping[str, Boxes]) -> int:
    """Write boxes atomically (temp file + rename); predictions are the Boxes with scores.

    A frame with zero boxes is written as a frame-only line, so it reads back as an empty frame.
    Returns the number of boxes written (frame-only lines are not counted).
    """
    lines: list[str] = []
    count = 0
    for frame, boxes in frames.items():
        records = frame_records(str(frame), boxes) or [{"frame": str(frame)}]
        lines.extend(json.dumps(record) for record in records)
        count += len(boxes)
    write_text_atomic(path, "".join(line + "\n" for line in lines))
    return count


def frame_records(frame: str, boxes: Boxes) -> list[dict[str, Any]]:
    """The JSON objects of a frame's boxes, in order."""
    labels = boxes.label.tolist()
    bad = [v for v in labels if not 0 <= v < len(CLASS_NAMES)]
    if bad:
        raise ValueError(f"frame {frame!r}: label {bad[0]} is not a class id (0..{len(CLASS_NAMES) - 1})")
    values = np.column_stack([boxes.center, boxes.size, boxes.yaw]).astype(np.float64).tolist()
    scores = None if boxes.score is None else boxes.score.astype(np.float64).tolist()
    ignore = boxes.ignore.tolist() if boxes.ignore is not None else [False] * len(labels)
    records = []
    for k, label in enumerate(labels):
        record: dict[str, Any] = {"frame": frame, "class": CLASS_NAMES[label]}
        record.update(zip(NUMBER_KEYS, values[k], strict=True))
        if scores is not None:
            record["score"] = scores[k]
        elif ignore[k]:
            record["ignore"] = True
        records.append(record)
    return records


def _parse_line(line: str, kind: Kind, where: str) -> tuple[str, tuple[Any, ...] | None]:
    """(frame id, box row), or (frame id, None) for a frame-only line."""
    try:
        obj = json.loads(line, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as exc:
        raise JsonlError(f"{where}: not valid JSON ({exc.msg} at column {exc.colno})") from None
    except _DuplicateKey as exc:
        raise JsonlError(f"{where}: key {exc.args[0]!r} appears twice") from None
    if not isinstance(obj, dict):
        raise JsonlError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    if set(obj) == {"frame"}:
        return _frame_id(obj["frame"], where), None
    allowed = {"frame", "class", *NUMBER_KEYS, "score" if kind == "pred" else "ignore"}
    required = {"frame", "class", *NUMBER_KEYS} | ({"score"} if kind == "pred" else set())
    missing = [k for k in ("frame", "class", *NUMBER_KEYS, "score") if k in required and k not in obj]
    if missing:
        raise JsonlError(f"{where}: missing key(s) {', '.join(missing)}")
    unknown = sorted(set(obj) - allowed)
    if unknown:
        hint = " (score is for predictions only)" if "score" in unknown else (
            " (ignore is for ground truth only)" if "ignore" in unknown else "")
        raise JsonlError(f"{where}: unknown key(s) {', '.join(unknown)}{hint}; "
                         f"allowed: {', '.join(sorted(allowed))}")
    frame = _frame_id(obj["frame"], where)
    name = obj["class"]
    if name not in CLASS_NAMES:
        raise JsonlError(f"{where}: unknown class {name!r}; valid classes: {', '.join(CLASS_NAMES)}")
    numbers = [_number(obj, key, where) for key in NUMBER_KEYS]
    for key in SIZE_KEYS:
        if obj[key] <= 0:
            raise JsonlError(f"{where}: '{key}' must be > 0, got {obj[key]!r}")
    if kind == "pred":
        score = _number(obj, "score", where)
        if not 0.0 <= score <= 1.0:
            raise JsonlError(f"{where}: 'score' must be in [0, 1], got {score!r}")
        extra: Any = score
    else:
        extra = obj.get("ignore", False)
        if not isinstance(extra, bool):
            raise JsonlError(f"{where}: 'ignore' must be true or false, got {extra!r}")
    return frame, (CLASS_NAMES.index(name), *numbers, extra)


def _frame_id(frame: Any, where: str) -> str:
    if not isinstance(frame, str) or not frame:
        raise JsonlError(f"{where}: 'frame' must be a non-empty string, got {frame!r}")
    return frame


class _DuplicateKey(Exception):
    """A JSON object with a key twice (json.loads would keep the last one silently)."""


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _number(obj: dict[str, Any], key: str, where: str) -> float:
    value = obj[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise JsonlError(f"{where}: '{key}' must be a finite number, got {value!r}")
    return float(value)


def _to_boxes(rows: list[tuple[Any, ...]], kind: Kind) -> Boxes:
    arr = np.array([r[1:8] for r in rows], dtype=np.float64).reshape(-1, 7)
    labels = np.array([r[0] for r in rows], dtype=np.int64)
    extra = [r[8] for r in rows]
    if kind == "pred":
        return Boxes(arr[:, 0:3], arr[:, 3:6], arr[:, 6], labels, score=np.array(extra, dtype=np.float64))
    return Boxes(arr[:, 0:3], arr[:, 3:6], arr[:, 6], labels, ignore=np.array(extra, dtype=bool))
