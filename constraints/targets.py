"""Support tables: load, validate and look up one target (a JSON file in constraints/tables/).

A table is data: which ONNX ops the target's TensorRT parser imports, which of them run on the
target device, and the attribute/shape limits of each, every one with citation tags (D1, H@10.7,
SW, ...) defined in the table's `sources`: NVIDIA's DLA developer guide, the TensorRT headers,
the DLA-SW op matrix, the onnx-tensorrt operator matrix, with title and URL. Loading validates
everything a table names (constraints/schema.py): a typo is a load error, never a weaker gate.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from typing import Any, Literal, TypeGuard

from constraints.errors import TargetError
from constraints.schema import CHECKS, META_KEYS, known_op, limit_problems
from registry.errors import suggest

Status = Literal["native", "unverified", "gpu", "unsupported", "folded", "passthrough"]
STATUSES: tuple[str, ...] = ("native", "unverified", "gpu", "unsupported", "folded", "passthrough")
Device = Literal["dla", "gpu"]
DEVICES: tuple[Device, ...] = ("dla", "gpu")
FAMILIES = ("attention", "recurrent", "scatter", "sparse", "control-flow")
__all__ = ["CHECKS", "DEFAULT_TARGET", "Limit", "OpSupport", "Target", "list_targets", "load_target", "parse_table"]

_OP_KEYS = {"layer", "status", "family", "reason", "hint", "sources", "limits", "note"}
_TOP_KEYS = {
    "schema", "target", "table_version", "title", "device", "trt_versions", "notes", "sources",
    "opset", "limits", "parser", "default", "ops",
}
# target-wide limit -> the key of its value ("" for none) and what the value must be
_TARGET_LIMITS: dict[str, tuple[str, str]] = {
    "static_shapes": ("", ""), "max_batch": ("value", "positive"), "max_dim": ("value", "positive"),
    "dtypes": ("values", "dtypes"), "max_loadables": ("value", "positive"),
}
DTYPES = ("FLOAT", "FLOAT16", "BFLOAT16", "INT8", "UINT8", "INT16", "INT32", "INT64", "BOOL", "DOUBLE")

TABLE_PACKAGE = "constraints.tables"
DEFAULT_TARGET = "orin-dla-trt10"


@dataclass(frozen=True)
class Limit:
    """One checkable limit of an op: the `check` evaluator with its parameters."""

    rule: str
    check: str
    params: dict[str, Any]
    sources: tuple[str, ...]
    hint: str = ""
    soft: bool = False  # a failing soft limit is a warning and keeps the op on the device
    note: str = ""
    parser: bool = False  # a failing parser-scope limit breaks the import: an error even with GPU fallback


@dataclass(frozen=True)
class OpSupport:
    """What the target does with one ONNX op type."""

    op_type: str
    layer: str
    status: Status
    sources: tuple[str, ...]
    family: str = ""
    reason: str = ""
    hint: str = ""
    limits: tuple[Limit, ...] = ()


@dataclass(frozen=True)
class Target:
    """A validated support table. Use `op(op_type)` for the support entry of any op type."""

    name: str
    title: str
    device: Device
    table_version: str
    trt_versions: str
    opset_min: int
    opset_max: int
    opset_sources: tuple[str, ...]
    limits: dict[str, dict[str, Any]]
    sources: dict[str, dict[str, str]]
    parser_ops: frozenset[str]
    parser_sources: tuple[str, ...]
    default: OpSupport
    ops: dict[str, OpSupport] = field(repr=False)
    path: str = ""

    @property
    def is_dla(self) -> bool:
        return self.device == "dla"

    def op(self, op_type: str) -> OpSupport:
        """Support entry for a default-domain op type; ops the parser lacks are `unsupported`."""
        entry = self.ops.get(op_type)
        if entry is not None:
            return entry
        if op_type not in self.parser_ops:
            return OpSupport(
                op_type, "", "unsupported", self.parser_sources,
                reason=f"not in the TensorRT {self.trt_versions} ONNX parser's operator list",
            )
        return OpSupport(op_type, self.default.layer, self.default.status, self.default.sources,
                         reason=self.default.reason, hint=self.default.hint)

    def limit_value(self, key: str, default: Any = None) -> Any:
        entry = self.limits.get(key)
        return default if entry is None else entry.get("value", entry.get("values", default))

    def limit_sources(self, key: str) -> tuple[str, ...]:
        return tuple(self.limits.get(key, {}).get("sources", ()))


def list_targets() -> list[str]:
    """Names of the bundled targets (the table files shipped with the package)."""
    folder = resources.files(TABLE_PACKAGE)
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json"))


def load_target(target: str | os.PathLike[str] | Target = DEFAULT_TARGET) -> Target:
    """A bundled target by name ("orin-dla-trt10"), or a table file by path; validated."""
    if isinstance(target, Target):
        return target
    text = os.fspath(target)
    if text.endswith(".json") or os.sep in text:
        return _load_path(os.path.abspath(text))
    return _load_bundled(text)


@lru_cache(maxsize=16)
def _load_bundled(name: str) -> Target:
    resource = resources.files(TABLE_PACKAGE).joinpath(f"{name}.json")
    if not resource.is_file():
        raise TargetError(f"unknown target {name!r}; available: {', '.join(list_targets())}")
    return parse_table(json.loads(resource.read_text(encoding="utf-8")), path=f"{name}.json")


def _load_path(path: str) -> Target:
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise TargetError(f"target table not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TargetError(f"cannot read target table {path}: {exc}") from None
    return parse_table(data, path=path)


def parse_table(data: Any, path: str = "<table>") -> Target:
    """Validate a decoded table and build the `Target`; every problem is listed in one TargetError."""
    problems: list[str] = []
    if not isinstance(data, dict):
        raise TargetError(f"{path}: a table must be a JSON object")
    _unknown_keys(data, _TOP_KEYS, "", problems)
    if data.get("schema") != 1:
        problems.append("schema: must be 1")
    sources = data.get("sources") or {}
    if not isinstance(sources, dict) or not sources:
        problems.append("sources: must be a non-empty object of citation tags")
        sources = {}
    device: Device = "dla"
    raw_device = data.get("device")
    if _is_device(raw_device):
        device = raw_device
    else:
        problems.append(f"device: {raw_device!r} must be one of {', '.join(DEVICES)}"
                        f"{suggest(str(raw_device), DEVICES)}")

    def tags(value: Any, where: str, required: bool = True) -> tuple[str, ...]:
        if value is None and not required:
            return ()
        if not isinstance(value, list) or (required and not value):
            problems.append(f"{where}.sources: must be a non-empty list of citation tags")
            return ()
        for tag in value:
            if tag not in sources:
                problems.append(f"{where}.sources: unknown citation tag {tag!r}{suggest(str(tag), sources)}")
        return tuple(value)

    opset = _object(data.get("opset"), "opset", problems)
    _unknown_keys(opset, {"min", "max", "sources", "note"}, "opset", problems)
    opset_min, opset_max = opset.get("min"), opset.get("max")
    if not (isinstance(opset_min, int) and isinstance(opset_max, int) and 1 <= opset_min <= opset_max):
        problems.append("opset: needs integer min <= max")
        opset_min, opset_max = 1, 0
    opset_sources = tags(opset.get("sources"), "opset")
    limits = _object(data.get("limits"), "limits", problems)
    for key, entry in limits.items():
        _target_limit(key, entry, tags, problems)
    parser = _object(data.get("parser"), "parser", problems)
    _unknown_keys(parser, {"ops", "sources", "note"}, "parser", problems)
    parser_ops = parser.get("ops")
    if not isinstance(parser_ops, list) or not all(isinstance(o, str) for o in parser_ops):
        problems.append("parser.ops: must be a list of op type names")
        parser_ops = []
    for op in parser_ops:
        if known_op(op):
            problems.append(f"parser.ops: {known_op(op)}")
    parser_sources = tags(parser.get("sources"), "parser")
    default = _parse_op("", _object(data.get("default"), "default", problems), "default", tags, problems)
    ops = {name: _parse_op(name, entry, f"ops.{name}", tags, problems)
           for name, entry in _object(data.get("ops"), "ops", problems).items()}
    for name, entry in ops.items():
        if known_op(name):
            problems.append(f"ops.{name}: {known_op(name)}")
        if entry.status != "unsupported" and name not in parser_ops:
            problems.append(f"ops.{name}: status {entry.status!r} but the op is not in parser.ops")
    if problems:
        raise TargetError(f"{path}: invalid support table: " + "; ".join(problems))
    return Target(
        name=str(data.get("target", "")), title=str(data.get("title", "")), device=device,
        table_version=str(data.get("table_version", "")), trt_versions=str(data.get("trt_versions", "")),
        opset_min=opset_min, opset_max=opset_max, opset_sources=opset_sources, limits=dict(limits),
        sources=dict(sources), parser_ops=frozenset(parser_ops), parser_sources=parser_sources,
        default=default, ops=ops, path=path,
    )


def _object(value: Any, where: str, problems: list[str]) -> dict[str, Any]:
    """`value` when it is a JSON object (or absent: {}); otherwise a problem and {}."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        problems.append(f"{where}: must be an object")
        return {}
    return value


def _target_limit(key: str, entry: Any, tags: Any, problems: list[str]) -> None:
    where = f"limits.{key}"
    if key not in _TARGET_LIMITS:
        problems.append(f"{where}: unknown limit{suggest(key, _TARGET_LIMITS)} (known: {', '.join(_TARGET_LIMITS)})")
        return
    if not isinstance(entry, dict):
        problems.append(f"{where}: must be an object")
        return
    value_key, kind = _TARGET_LIMITS[key]
    _unknown_keys(entry, {"sources", "note"} | ({value_key} if value_key else set()), where, problems)
    tags(entry.get("sources"), where)
    if not value_key:
        return
    value = entry.get(value_key)
    if kind == "positive" and not (isinstance(value, int) and not isinstance(value, bool) and value > 0):
        problems.append(f"{where}.{value_key}: must be a positive integer, not {value!r}")
    if kind == "dtypes":
        if not isinstance(value, list) or not value:
            problems.append(f"{where}.{value_key}: must be a non-empty list of type names")
        else:
            for name in value:
                if name not in DTYPES:
                    problems.append(f"{where}.{value_key}: unknown type {name!r}{suggest(str(name), DTYPES)}")


def _is_status(value: Any) -> TypeGuard[Status]:
    return value in STATUSES


def _is_device(value: Any) -> TypeGuard[Device]:
    return value in DEVICES


def _parse_op(name: str, entry: Any, where: str, tags: Any, problems: list[str]) -> OpSupport:
    """One op entry (`name` '' for the table's default entry, which applies to unlisted ops)."""
    if not isinstance(entry, dict):
        problems.append(f"{where}: must be an object")
        return OpSupport(name, "", "unsupported", ())
    _unknown_keys(entry, _OP_KEYS, where, problems)
    status: Status = "unsupported"
    raw_status = entry.get("status")
    if _is_status(raw_status):
        status = raw_status
    else:
        problems.append(f"{where}.status: {raw_status!r} must be one of {', '.join(STATUSES)}"
                        f"{suggest(str(raw_status), STATUSES)}")
    family = entry.get("family", "")
    if family and family not in FAMILIES:
        problems.append(f"{where}.family: {family!r} must be one of {', '.join(FAMILIES)}"
                        f"{suggest(str(family), FAMILIES)}")
    if status not in ("native", "folded") and not entry.get("reason"):
        problems.append(f"{where}.reason: an op that is not native needs a reason")
    raw_limits = entry.get("limits") or []
    if not isinstance(raw_limits, list):
        problems.append(f"{where}.limits: must be a list")
        raw_limits = []
    if raw_limits and not name:
        problems.append(f"{where}.limits: the default entry cannot carry limits (they would never be checked)")
        raw_limits = []
    limits = []
    for i, raw in enumerate(raw_limits):
        limit = _parse_limit(raw, name, f"{where}.limits[{i}]", tags, problems)
        if limit is None:
            continue
        if status in ("unsupported", "folded", "passthrough") or (status == "gpu" and not limit.parser):
            problems.append(f"{where}.limits[{i}] ({limit.rule}): never checked, a {status!r} op runs "
                            + ("only parser-scope limits" if status == "gpu" else "no limits"))
        limits.append(limit)
    return OpSupport(
        op_type=name, layer=str(entry.get("layer", "")), status=status,
        sources=tags(entry.get("sources"), where), family=family, reason=str(entry.get("reason", "")),
        hint=str(entry.get("hint", "")), limits=tuple(limits),
    )


def _parse_limit(raw: Any, op: str, where: str, tags: Any, problems: list[str]) -> Limit | None:
    if not isinstance(raw, dict):
        problems.append(f"{where}: must be an object")
        return None
    rule, check = raw.get("rule"), raw.get("check")
    label = f"{where} ({rule})" if isinstance(rule, str) else where
    problems.extend(limit_problems(raw, op, label))
    params = {k: v for k, v in raw.items() if k not in META_KEYS}
    return Limit(
        rule=str(rule), check=str(check), params=params, sources=tags(raw.get("sources"), label),
        hint=str(raw.get("hint", "")), soft=raw.get("severity") == "warning", note=str(raw.get("note", "")),
        parser=raw.get("scope") == "parser",
    )


def _unknown_keys(obj: dict[str, Any], allowed: set[str], where: str, problems: list[str]) -> None:
    for key in obj:
        if key not in allowed:
            problems.append(f"{where + '.' if where else ''}{key}: unknown key{suggest(str(key), allowed)}")
