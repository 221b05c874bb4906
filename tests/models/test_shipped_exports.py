"""Every shipped weights file exports through the ship gate for the default target, as `tp run --weights NAME`
exports it (lint, the FP32 check against torch, the FP16 check against FP32): weights the export would refuse
must not ship. `benchmarks/study.py ship` runs the same gate before it writes the index."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tp_plugin.export import DEFAULT_TARGET, export
from tp_plugin.pretrained_index import read_index

SHIPPED = read_index()


@pytest.mark.parametrize("entry", SHIPPED, ids=[e.name for e in SHIPPED])
def test_every_shipped_file_passes_the_ship_gate(entry, tmp_path: Path) -> None:
    folder = tmp_path / "export"
    export(entry.build(), folder, preset=entry.preset, checkpoint=entry.path, weights=entry.name)
    manifest = json.loads((folder / "manifest.json").read_text())
    records = {r["precision"]: r for r in manifest["parity"]}
    assert manifest["target"] == DEFAULT_TARGET and manifest["weights"] == entry.name
    assert set(records) == {"fp32", "fp16"} and all(r["passed"] and r["enforced"] for r in records.values())
