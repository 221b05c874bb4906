"""The export directory's manifest.json: one pydantic model, written by the ship gate, read by the runtime.

A shipped directory holds ``encoder.onnx``, ``dense.onnx`` and ``manifest.json``. `ExportManifest` is
the contract between `tp export` and every reader (`StreamingDetector`, `tp run`, the export cache of
`tp weights`, the demo, parity): unknown keys, missing keys and wrong types are refused
(``extra="forbid"``, strict types), the grids are `BevGrid` s (`BevGrid.to_json` / `from_json`), and
the file carries a ``checksum`` of its own, the sha256 of its canonical JSON without that key, so an
edit of the manifest is caught at load just as an edit of a graph is caught by its sha256.

Folders of an older format are refused with a message to export again (a re-export is one command):
``format_version`` 1 (before the checksum: its runtime section was never validated) and 2 (before the
host gates: TimePillars' dense.onnx computed its motion gates from ``ego_map`` itself; from 3 it takes
``motion_gates``, computed by the runtime from ``runtime.motion_gates``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Final, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeInt,
    PlainSerializer,
    PlainValidator,
    PositiveInt,
    SerializerFunctionWrapHandler,
    ValidationError,
    model_serializer,
    model_validator,
)

from tp_plugin.data.types import BevGrid
from tp_plugin.models.host_gates import HostGates
from tp_plugin.models.sampling import SubsampleMode

MANIFEST_NAME = "manifest.json"
FORMAT: Final = "tp-plugin-export"
FORMAT_VERSION: Final = 3
"""3: a recurrent dense.onnx with the `conv` motion takes its gate maps (``motion_gates``) from the host,
described by ``runtime.motion_gates``; 2: it took ``ego_map``; 1: the manifest had no checksum."""
OLDER_FORMATS: Final = {
    1: "exported before manifests carried a checksum",
    2: "exported before TimePillars' motion gates moved to the host",
}
GRAPH_FILES = ("encoder.onnx", "dense.onnx")
RANGES_FILE = "dense.ranges.json"
"""INT8 exports only: the per-tensor dynamic ranges of dense.onnx (tensor name -> absolute range)."""
CHECKSUM_KEY = "checksum"


class ManifestError(ValueError):
    """An export directory that cannot be used: missing files, a bad manifest or a checksum mismatch."""


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def canonical_sha256(data: Mapping[str, Any]) -> str:
    """sha256 of the canonical JSON of `data` without its checksum key (sorted keys, no whitespace)."""
    body = {k: v for k, v in data.items() if k != CHECKSUM_KEY}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def write_json_atomic(path: Path, data: Mapping[str, Any]) -> None:
    """Write JSON through a temp file in the same folder and os.replace (tp_plugin.atomic)."""
    from tp_plugin.atomic import write_text_atomic

    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


# --- the model ------------------------------------------------------------------------------------

def _grid(value: object) -> BevGrid:
    return value if isinstance(value, BevGrid) else BevGrid.from_json(value)


Grid = Annotated[BevGrid, PlainValidator(_grid), PlainSerializer(BevGrid.to_json)]
"""A BevGrid in the manifest, as {"x_range", "y_range", "z_range", "cell_size"}."""
Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
StateMode = Literal["none", "hidden", "window"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class CheckpointRef(_Strict):
    """The weights file loaded into the model before export: its name and sha256."""

    file: str
    sha256: Sha256


class FileEntry(_Strict):
    """One shipped graph file: sha256 and size."""

    sha256: Sha256
    bytes: NonNegativeInt


class TensorIO(_Strict):
    """Name, static shape and dtype of one graph input or output."""

    name: str
    shape: list[PositiveInt]
    dtype: Literal["float32", "bool"]


class GraphIO(_Strict):
    """The I/O of one graph, in the graph's order."""

    inputs: list[TensorIO]
    outputs: list[TensorIO]


class FindingRecord(_Strict):
    """One lint finding as the manifest records it."""

    rule: str
    severity: Literal["error", "warning", "info"]
    node: str
    op_type: str
    message: str


class LintRecord(_Strict):
    """One lint run: target, verdict, counts per severity, the linter's summary and every finding."""

    target: str
    verdict: Literal["pass", "fail"]
    counts: dict[str, NonNegativeInt]
    summary: dict[str, Any]
    table_version: str
    findings: list[FindingRecord]


class ParityRecord(_Strict):
    """One precision check of the export: what ran against what, the worst errors, the tolerances, the verdict.

    `precision` "fp32": onnxruntime against torch eager; "fp16": the FP16 copy of dense.onnx against
    the FP32 graph; "int8": the Q/DQ dense.onnx against the FP32 graph. `worst_relative` is max |diff| /
    max |reference| over every output and case, `worst_score` the largest class-score change, and
    `worst_state_drift` the largest relative L2 difference of a carried hidden state (recurrent models).
    `passed` is the verdict against the tolerances; `enforced` whether a fail refuses the export.
    """

    precision: Literal["fp32", "fp16", "int8"]
    against: Literal["torch", "fp32-onnx"]
    steps: NonNegativeInt
    outputs_compared: NonNegativeInt
    worst_relative: float
    worst_at: str
    tolerance: float | None
    worst_score: float | None = None
    score_tolerance: float | None = None
    worst_state_drift: float | None = None
    state_drift_tolerance: float | None = None
    passed: bool
    enforced: bool = True
    """False where a fail is recorded but does not refuse (FP16 on a GPU target, or untrained weights)."""


class CalibrationRecord(_Strict):
    """How an INT8 dense.onnx was calibrated, and what the Q/DQ graph holds."""

    source: str
    frames: PositiveInt
    method: Literal["entropy", "percentile", "minmax"]
    seed: int
    state: Literal["int8", "fp16"] | None
    fp16_modules: list[str] = Field(default_factory=list)
    fp16_tensors: NonNegativeInt = 0
    sequence_length: PositiveInt | None = None
    split: str | None = None
    data_preset: str | None = None
    percentile: float | None = None
    qdq_pairs: NonNegativeInt
    aligned_groups: NonNegativeInt
    ranges_file: Literal["dense.ranges.json"] = "dense.ranges.json"


class Versions(_Strict):
    """The versions that made the export."""

    tp_plugin: str = Field(alias="tp-plugin")
    torch: str
    onnx: str
    onnxruntime: str


class RuntimeSpec(_Strict):
    """What the streaming runtime needs besides the graphs.

    `state`: "none" (single pass), "hidden" (h_new is fed back as h_prev with the next scan's ego
    map) or "window" (the last `window` clouds run through the graphs from a zero state every
    frame). `state_shape` and `memory_grid` exist for recurrent models only, `window` for "window";
    absent keys are not written. `input_scans` scans are aggregated into one encoder input.
    """

    grid: Grid
    head_grid: Grid
    n_points: PositiveInt
    point_dims: PositiveInt
    input_scans: PositiveInt
    time_lag: bool
    recurrent: bool
    state: StateMode
    state_shape: list[PositiveInt] | None = None
    memory_grid: Grid | None = None
    window: PositiveInt | None = None
    motion_gates: HostGates | None = None
    """Present when dense.onnx takes ``motion_gates``: what the host computes them from (host_gates.py)."""
    subsample: SubsampleMode = "random"
    """How a cloud above N_t is thinned, as the model evaluates (`prepare_points`' mode); written only when not
    "random". The runtime reads it through `Manifest.subsample`, which falls back to the model config's for
    folders written before the key existed. In `window` mode the runtime thins each scan when it arrives, in its
    own frame, and moves the kept points later (the model moves the raw past scans, then thins): the past clouds
    of a `range_aware` window model are thinned about their own origin."""

    @model_validator(mode="after")
    def _state_fields(self) -> RuntimeSpec:
        if self.recurrent != (self.state != "none"):
            raise ValueError(f"recurrent {self.recurrent} does not fit state {self.state!r}")
        stateful = self.state_shape is not None and self.memory_grid is not None
        if self.recurrent != stateful or (self.state_shape is None) != (self.memory_grid is None):
            raise ValueError(f"state {self.state!r} needs state_shape and memory_grid exactly when recurrent")
        if (self.window is not None) != (self.state == "window"):
            raise ValueError(f"state {self.state!r}: window is given exactly for state 'window'")
        if self.motion_gates is not None and not self.recurrent:
            raise ValueError(f"state {self.state!r}: motion_gates belong to recurrent models only")
        return self

    @model_serializer(mode="wrap")
    def _drop_absent(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data: dict[str, Any] = handler(self)
        # absent keys are not written, nor the default subsample: a folder reads back as it is on disk
        return {k: v for k, v in data.items()
                if not ((v is None and k in ("state_shape", "memory_grid", "window", "motion_gates"))
                        or (k, v) == ("subsample", "random"))}


class ExportManifest(_Strict):
    """manifest.json of an export directory (docs/export.md lists the keys); `to_json` adds the checksum."""

    format: Literal["tp-plugin-export"] = FORMAT
    format_version: Literal[3] = FORMAT_VERSION
    model: str
    preset: str | None
    config: dict[str, Any] | None
    checkpoint: CheckpointRef | None
    weights: str | None
    untrained: bool
    init_seed: int | None
    opset: PositiveInt
    target: str
    allow_gpu_fallback: bool
    lint: LintRecord
    encoder_lint: LintRecord
    files: dict[str, FileEntry]
    graphs: dict[str, GraphIO]
    runtime: RuntimeSpec
    package_version: str
    versions: Versions
    created: str
    precision: Literal["fp32", "int8"] = "fp32"
    calibration: CalibrationRecord | None = None
    parity: list[ParityRecord] | None = None

    @model_validator(mode="after")
    def _consistent(self) -> ExportManifest:
        files = self.shipped_files
        for key, entries, expected in (("files", self.files, files), ("graphs", self.graphs, GRAPH_FILES)):
            if sorted(entries) != sorted(expected):
                raise ValueError(f"{key} must list exactly {', '.join(expected)}, got {sorted(entries)}")
        if (self.precision == "int8") != (self.calibration is not None):
            raise ValueError(f"precision {self.precision!r} needs a calibration record exactly when int8")
        if self.untrained != (self.init_seed is not None):
            raise ValueError(f"untrained {self.untrained} needs init_seed exactly when true, got {self.init_seed}")
        if self.untrained and (self.checkpoint is not None or self.weights is not None):
            raise ValueError("untrained weights cannot come with a checkpoint or weights")
        return self

    @property
    def subsample(self) -> SubsampleMode:
        """How the runtime thins a cloud above N_t: `runtime.subsample`, or where a folder written before that key
        says nothing, the model config's `subsample` (those folders were run with the even stride whatever the
        model's mode; "export again" is not needed for this key)."""
        if self.runtime.subsample != "random":
            return self.runtime.subsample
        mode = (self.config or {}).get("subsample", "random")
        return "range_aware" if mode == "range_aware" else "random"

    @property
    def shipped_files(self) -> tuple[str, ...]:
        """The files the folder ships besides manifest.json (`shipped_files` of its precision)."""
        return shipped_files(self.precision == "int8")

    @model_serializer(mode="wrap")
    def _drop_absent(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data: dict[str, Any] = handler(self)
        # absent keys are not written (an FP32 export without checks reads as before these keys existed)
        return {k: v for k, v in data.items()
                if not ((v is None and k in ("calibration", "parity")) or (k, v) == ("precision", "fp32"))}

    @property
    def checksum(self) -> str:
        """The checksum `to_json` writes: sha256 of the canonical JSON without the checksum key."""
        return canonical_sha256(self.model_dump(mode="json", by_alias=True))

    def to_json(self) -> dict[str, Any]:
        """The JSON object written to manifest.json, its checksum last."""
        data = self.model_dump(mode="json", by_alias=True)
        data[CHECKSUM_KEY] = canonical_sha256(data)
        return data

    @classmethod
    def from_json(cls, data: object, where: str | os.PathLike[str] = MANIFEST_NAME) -> ExportManifest:
        """Validate a parsed manifest.json; ManifestError (one line, starting with `where`) if it is not one."""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ManifestError(f"{where}: not a {FORMAT} manifest")
        version = data.get("format_version")
        if isinstance(version, int) and version in OLDER_FORMATS:
            raise ManifestError(f"{where}: format_version {version} ({OLDER_FORMATS[version]}) is no longer read; "
                                f"export the model again with `tp export`")
        if version != FORMAT_VERSION:
            raise ManifestError(f"{where}: format_version {version!r} is not supported "
                                f"(this tp-plugin reads {FORMAT_VERSION})")
        try:
            manifest = cls.model_validate({k: v for k, v in data.items() if k != CHECKSUM_KEY})
        except ValidationError as exc:
            raise ManifestError(f"{where}: {validation_problems(exc)}") from None
        if CHECKSUM_KEY not in data:
            raise ManifestError(f"{where}: {CHECKSUM_KEY}: missing key")
        if data[CHECKSUM_KEY] != canonical_sha256(data):
            raise ManifestError(f"{where}: the manifest was edited after export (its checksum does not match "
                                f"its content); export the model again")
        return manifest

    def write(self, folder: str | os.PathLike[str]) -> Path:
        """Write FOLDER/manifest.json atomically; returns its path."""
        path = Path(folder) / MANIFEST_NAME
        write_json_atomic(path, self.to_json())
        return path


def validation_problems(exc: ValidationError, limit: int = 3) -> str:
    """A pydantic ValidationError on one line: 'dotted.key: problem; ...' (unknown and missing keys named)."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        text = {"extra_forbidden": "unknown key", "missing": "missing key"}.get(
            err["type"], str(err["msg"]).removeprefix("Value error, "))
        parts.append((f"{loc}: {text}" if loc else text).replace("\n", " "))
    more = f" (and {len(parts) - limit} more)" if len(parts) > limit else ""
    return "; ".join(parts[:limit]) + more


def shipped_files(int8: bool) -> tuple[str, ...]:
    """The files an export ships besides manifest.json: the graphs, and the range file of an INT8 export."""
    return GRAPH_FILES + ((RANGES_FILE,) if int8 else ())


def file_entries(folder: Path, names: tuple[str, ...] = GRAPH_FILES) -> dict[str, FileEntry]:
    """{name: FileEntry(sha256, bytes)} for the named files of a folder."""
    return {name: FileEntry(sha256=sha256_file(folder / name), bytes=(folder / name).stat().st_size)
            for name in names}


def load_manifest(folder: str | os.PathLike[str], verify: bool = True) -> ExportManifest:
    """The validated manifest of an export directory: schema, checksum, graph files present and (verify) sha256."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ManifestError(f"{folder}: not a directory (expected the output of `tp export`)")
    path = folder / MANIFEST_NAME
    if not path.is_file():
        raise ManifestError(f"{folder}: no {MANIFEST_NAME} (not a `tp export` directory)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ManifestError(f"{path}: not valid JSON ({exc})") from None
    manifest = ExportManifest.from_json(data, path)
    for name in manifest.shipped_files:
        file = folder / name
        if not file.is_file():
            raise ManifestError(f"{folder}: {name} is missing")
        if verify and sha256_file(file) != manifest.files[name].sha256:
            raise ManifestError(f"{file}: sha256 does not match the manifest (file changed after export)")
    return manifest


def read_manifest(folder: str | os.PathLike[str], verify: bool = True) -> dict[str, Any]:
    """`load_manifest` as the JSON object on disk (checksum included), for scripts that read keys."""
    return load_manifest(folder, verify).to_json()
